//! What several subcommands share: the imports they all use, progress bars, the
//! export-and-summary of a model directory.

pub use aerodpo_sim::{Pilot, Split};
pub use aerodpo_trainer::checkpoint::{self, CONFIG_FILE};
pub use aerodpo_trainer::gguf::{self, ExportDType};
pub use aerodpo_trainer::{init, llama, obs, ModelConfig};
pub use anyhow::{Context, Result};
pub use candle_core::Device;
pub use std::path::{Path, PathBuf};
pub use std::process::ExitCode;

/// A progress bar over `n` items, labelled `what` (hidden without a terminal).
pub fn progress(n: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(n);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} {{bar:40}} {{pos}}/{{len}} [{{elapsed_precise}}<{{eta_precise}}]"
        ))
        .expect("valid template"),
    );
    bar
}

/// The size of a file in bytes (0 if it cannot be read).
pub fn file_size(p: &Path) -> u64 {
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

/// Exports `varmap` into `out` (model.gguf, mmproj.gguf, config.toml) and prints its summary.
pub fn export_with_summary(
    cfg: &ModelConfig,
    varmap: &candle_nn::VarMap,
    out: &Path,
    dtype: ExportDType,
    json: bool,
) -> Result<()> {
    let (m, p) = gguf::export(cfg, &gguf::weights_of(varmap), out, dtype)?;
    write_config(out, cfg)?;
    summary(cfg, varmap, &m, &p, json);
    Ok(())
}

/// Writes the model config beside an export, atomically.
pub fn write_config(out: &Path, cfg: &ModelConfig) -> Result<()> {
    let p = out.join(CONFIG_FILE);
    let tmp = out.join(format!(".{CONFIG_FILE}.tmp"));
    std::fs::write(&tmp, cfg.to_toml_string()).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &p).with_context(|| format!("writing {}", p.display()))
}

fn summary(cfg: &ModelConfig, varmap: &candle_nn::VarMap, model: &Path, mmproj: &Path, json: bool) {
    let (text, vision) = init::parameter_counts(varmap);
    let (ms, ps) = (file_size(model), file_size(mmproj));
    if json {
        println!(
            "{}",
            serde_json::json!({
                "name": cfg.name, "text_params": text, "vision_params": vision, "total_params": text + vision,
                "model_gguf": model, "model_bytes": ms, "mmproj_gguf": mmproj, "mmproj_bytes": ps,
                "image_tokens": cfg.image_tokens(), "vocab": aerodpo_trainer::vocab::vocab_size(),
            })
        );
    } else {
        println!("{}: {} parameters (text {text}, vision {vision})", cfg.name, text + vision);
        println!("  {} ({ms} bytes)\n  {} ({ps} bytes)", model.display(), mmproj.display());
    }
}
