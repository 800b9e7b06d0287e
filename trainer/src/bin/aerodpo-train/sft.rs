//! `aerodpo-train sft`: behaviour cloning on demonstrations, then the export.

use super::common::*;
use aerodpo_trainer::demos;
use aerodpo_trainer::sft::{self, SftOptions};

#[derive(clap::Args)]
pub struct Args {
    /// Directories of demonstration shards (from `demos`), one or more: their
    /// samples are concatenated in the order given.
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// Model config (TOML), e.g. configs/tiny.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Run directory (checkpoints, loss.png, metrics.json, model/).
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run in --out from its last checkpoint (same options and data required).
    #[arg(long)]
    pub resume: bool,
    /// Start from this checkpoint instead of a seeded random init (or from an
    /// exported model directory: model.gguf + mmproj.gguf + config.toml, read
    /// back to F32; training-only heads start afresh).
    #[arg(long)]
    pub init: Option<PathBuf>,
    #[command(flatten)]
    pub opts: SftOptions,
    /// Storage of the exported GGUF matrices: f32 or f16.
    #[arg(long, default_value = "f16")]
    pub dtype: ExportDType,
    /// Print the final report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let Args { data, config, out, resume, init, opts, dtype, json } = a;
    let (steps, batch_size) = (opts.steps, opts.batch_size);
    let dev = Device::Cpu;
    if opts.text_first {
        eprintln!(
            "warning: --text-first trains on instruction-first prompts; the exported model does not follow \
                 the runtime's image-first prompt"
        );
    }
    let cfg = ModelConfig::from_file(&config)?;
    let mut samples = Vec::new();
    for d in &data {
        samples.extend(demos::read_dir(d)?);
    }
    let n_samples = samples.len();
    let n_perturbed = samples.iter().filter(|s| s.perturbed).count();

    let bar = progress(steps, "sft");
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "sft {bar:30} {pos}/{len} loss {msg} [{elapsed_precise}<{eta_precise}]",
        )
        .expect("valid template"),
    );
    let mut ema: Option<f32> = None;
    let (report, vm) = sft::run(&cfg, samples, &out, &opts, init.as_deref(), resume, &dev, |s| {
        let e = ema.map_or(s.loss, |e| 0.95 * e + 0.05 * s.loss);
        ema = Some(e);
        bar.set_position(s.step);
        bar.set_message(format!(
            "{e:.4} lr {:.2e} |g| {:.2} {:.1} samples/s",
            s.lr,
            s.grad_norm,
            batch_size as f64 / s.seconds.max(1e-9)
        ));
        // Without a terminal the bar is hidden: log a line now and then for nohup logs.
        if bar.is_hidden() && (s.step % 50 == 0 || s.step == s.steps) {
            eprintln!(
                "sft step {}/{} loss {e:.4} lr {:.2e} |g| {:.2} {:.2} s/step",
                s.step, s.steps, s.lr, s.grad_norm, s.seconds
            );
        }
        true
    })?;
    bar.finish_and_clear();
    sft::plot_losses(&out.join("loss.png"), &report.state.losses, &report.state.val_losses)?;
    let mdir = out.join("model");
    let (m, p) = gguf::export(&cfg, &gguf::weights_of(&vm.varmap), &mdir, dtype)?;
    write_config(&mdir, &cfg)?;
    let (text, vision) = init::parameter_counts(&vm.varmap);
    let metrics = serde_json::json!({
        "config": config, "model": cfg.name, "params": text + vision,
        "data": data, "samples": n_samples, "perturbed_samples": n_perturbed,
        "train_samples": report.state.train_samples, "val_samples": report.val_samples,
        "options": report.state.options, "steps": report.state.step,
        "resumed_from": report.resumed_from,
        "final_train_loss": report.final_train_loss, "final_val_loss": report.final_val_loss,
        "val_losses": report.state.val_losses,
        "train_seconds_total": report.state.train_seconds,
        "step_seconds": report.step_seconds, "samples_per_second": report.samples_per_second,
        "model_gguf": m, "mmproj_gguf": p,
        "model_bytes": file_size(&m), "mmproj_bytes": file_size(&p),
        "threads": candle_core::utils::get_num_threads(),
    });
    let mpath = out.join("metrics.json");
    std::fs::write(&mpath, serde_json::to_string_pretty(&metrics)?)
        .with_context(|| format!("writing {}", mpath.display()))?;
    if json {
        println!("{metrics}");
    } else {
        println!(
            "{} steps, train loss {:.4}, val loss {:?}, {:.3} s/step ({:.1} samples/s); model in {}",
            report.state.step,
            report.final_train_loss,
            report.final_val_loss,
            report.step_seconds,
            report.samples_per_second,
            mdir.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}
