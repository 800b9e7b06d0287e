//! `aerodpo-train`: the offline trainer of the AeroDPO policy.
//!
//! Built: `init` (random-init model as GGUF + mmproj), `export` (checkpoint → GGUF),
//! `info` (parameter counts and file sizes), `bench` (one image step through
//! llama.cpp). Planned and not built yet: `demos`, `sft`, `eval` (they say so and
//! exit with status 2).

use aerodpo_trainer::checkpoint::{self, CONFIG_FILE};
use aerodpo_trainer::gguf::{self, ExportDType};
use aerodpo_trainer::{init, llama, obs, ModelConfig};
use anyhow::{Context, Result};
use candle_core::Device;
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "aerodpo-train",
    version,
    about = "Offline trainer of the AeroDPO tiny VLA (candle → GGUF for llama.cpp)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Write a random-init model: model.gguf + mmproj.gguf + config.toml in --out
    /// (and, with --checkpoint, model.safetensors to train from).
    Init {
        /// Model config (TOML), e.g. configs/tiny.toml.
        #[arg(long)]
        config: PathBuf,
        /// Seed of the initialisation (same seed, same bytes).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output directory (created if missing; files are replaced atomically).
        #[arg(long)]
        out: PathBuf,
        /// Storage of the GGUF matrices: f32 or f16 (norms and biases stay f32).
        #[arg(long, default_value = "f32")]
        dtype: ExportDType,
        /// Also write the checkpoint (model.safetensors) into --out.
        #[arg(long)]
        checkpoint: bool,
        /// Print a JSON summary on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Export a checkpoint (directory with model.safetensors + config.toml) to
    /// model.gguf + mmproj.gguf + config.toml in --out.
    Export {
        /// Checkpoint directory, or its model.safetensors.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Storage of the GGUF matrices: f32 or f16.
        #[arg(long, default_value = "f32")]
        dtype: ExportDType,
        /// Print a JSON summary on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Time image + prompt steps of an exported model through llama.cpp (mtmd).
    Bench {
        /// Directory holding model.gguf and mmproj.gguf.
        #[arg(long)]
        model_dir: PathBuf,
        /// llama.cpp threads (n_threads and n_threads_batch).
        #[arg(long, default_value_t = llama::DEFAULT_THREADS)]
        threads: i32,
        /// Timed steps (after one warm-up step).
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// llama.cpp flash attention: auto, on or off.
        #[arg(long, default_value = "auto")]
        flash_attn: llama::FlashAttn,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Check that a model's export runs in llama.cpp exactly as in candle: logits at
    /// the action positions within 1e-2 relative and identical greedy action texts
    /// on seeded synthetic observations. Exits 1 when parity fails.
    Parity {
        /// Checkpoint directory (model.safetensors + config.toml) to check.
        #[arg(long, conflicts_with = "config")]
        checkpoint: Option<PathBuf>,
        /// Or: a model config, initialised with --seed.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seed for --config.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Directory with model.gguf + mmproj.gguf to compare against; by default
        /// the model is exported (F32) to a temporary directory first.
        #[arg(long)]
        model_dir: Option<PathBuf>,
        /// Number of observations.
        #[arg(long, default_value_t = 200)]
        observations: usize,
        /// Seed of the observations.
        #[arg(long, default_value_t = 2024)]
        obs_seed: u64,
        /// llama.cpp threads (n_threads and n_threads_batch).
        #[arg(long, default_value_t = llama::DEFAULT_THREADS)]
        threads: i32,
        /// llama.cpp KV-cache precision: f16 (its default, as the runtime runs) or f32.
        #[arg(long, default_value = "f16")]
        kv: llama::KvPrecision,
        /// llama.cpp flash attention for the text decoder: off (f32 attention, the
        /// parity configuration), auto (llama.cpp's default: f16 attention on CPU,
        /// up to ~2e-2 relative logit deviation on trained weights) or on.
        #[arg(long, default_value = "off")]
        flash_attn: llama::FlashAttn,
        /// Print the report as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Not built yet: record expert demonstrations in the world.
    Demos {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
        rest: Vec<String>,
    },
    /// Not built yet: supervised fine-tuning on demonstrations.
    Sft {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
        rest: Vec<String>,
    },
    /// Not built yet: closed-loop evaluation in the world.
    Eval {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
        rest: Vec<String>,
    },
}

fn file_size(p: &Path) -> u64 {
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

fn write_config(out: &Path, cfg: &ModelConfig) -> Result<()> {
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

fn run(cli: Cli) -> Result<ExitCode> {
    let dev = Device::Cpu;
    match cli.cmd {
        Cmd::Init { config, seed, out, dtype, checkpoint, json } => {
            let cfg = ModelConfig::from_file(&config)?;
            let vm = init::init(&cfg, seed, &dev).context("initialising the model")?;
            let (m, p) = gguf::export(&cfg, &gguf::weights_of(&vm.varmap), &out, dtype)?;
            write_config(&out, &cfg)?;
            if checkpoint {
                checkpoint::save(&out, &cfg, &vm.varmap)?;
            }
            summary(&cfg, &vm.varmap, &m, &p, json);
        }
        Cmd::Export { checkpoint, out, dtype, json } => {
            let (cfg, vm) = checkpoint::load(&checkpoint, &dev)?;
            let (m, p) = gguf::export(&cfg, &gguf::weights_of(&vm.varmap), &out, dtype)?;
            write_config(&out, &cfg)?;
            summary(&cfg, &vm.varmap, &m, &p, json);
        }
        Cmd::Bench { model_dir, threads, steps, flash_attn, json } => {
            let cfg = ModelConfig::from_file(&model_dir.join(CONFIG_FILE))?;
            let runner =
                llama::Runner::load(&model_dir.join(gguf::MODEL_FILE), &model_dir.join(gguf::MMPROJ_FILE), threads)?;
            let opts = llama::SessionOptions { flash_attn, ..Default::default() };
            let mut session = runner.session_with(cfg.text.context_length as u32, opts)?;
            let observations = obs::observations(7, steps + 1, cfg.mosaic.view_size);
            session.prompt_logits(&observations[0])?;
            let mut times = Vec::with_capacity(steps);
            for o in &observations[1..] {
                let t = std::time::Instant::now();
                session.prompt_logits(o)?;
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            times.sort_by(|a, b| a.total_cmp(b));
            let median = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
            let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
            if json {
                println!(
                    "{}",
                    serde_json::json!({"model_dir": model_dir, "threads": threads, "steps": steps,
                        "image_step_ms_median": median, "image_step_ms_mean": mean,
                        "image_step_ms_min": times.first(), "image_tokens": cfg.image_tokens(),
                        "flash_attn": format!("{flash_attn:?}").to_lowercase()})
                );
            } else {
                println!("image + prompt step through llama.cpp: median {median:.3} ms, mean {mean:.3} ms ({steps} steps, {threads} threads)");
            }
        }
        Cmd::Parity { checkpoint, config, seed, model_dir, observations, obs_seed, threads, kv, flash_attn, json } => {
            let (cfg, vm) = match (checkpoint, config) {
                (Some(c), _) => checkpoint::load(&c, &dev)?,
                (None, Some(c)) => {
                    let cfg = ModelConfig::from_file(&c)?;
                    let vm = init::init(&cfg, seed, &dev)?;
                    (cfg, vm)
                }
                (None, None) => anyhow::bail!("give --checkpoint or --config"),
            };
            let tmp;
            let dir = match model_dir {
                Some(d) => d,
                None => {
                    tmp = std::env::temp_dir().join(format!("aerodpo-parity-{}", std::process::id()));
                    gguf::export(&cfg, &gguf::weights_of(&vm.varmap), &tmp, ExportDType::F32)?;
                    tmp.clone()
                }
            };
            let tok = llama::Tokenizer::from_gguf(&dir.join(gguf::MODEL_FILE))?;
            let runner = llama::Runner::load(&dir.join(gguf::MODEL_FILE), &dir.join(gguf::MMPROJ_FILE), threads)?;
            let mut session =
                runner.session_with(cfg.text.context_length as u32, llama::SessionOptions { kv, flash_attn })?;
            let obs = obs::observations(obs_seed, observations, cfg.mosaic.view_size);
            let bar = indicatif::ProgressBar::new(observations as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "parity {bar:40} {pos}/{len} [{elapsed_precise}<{eta_precise}]",
                )
                .expect("valid template"),
            );
            let report = aerodpo_trainer::parity::run(
                &vm.model,
                &tok,
                &mut session,
                &obs,
                aerodpo_trainer::MAX_ACTION_TOKENS,
                &dev,
                |i| bar.set_position(i as u64),
            )?;
            bar.finish_and_clear();
            if dir.starts_with(std::env::temp_dir()) {
                let _ = std::fs::remove_dir_all(&dir);
            }
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "parity over {} observations: worst relative logit error {:.2e} (mean {:.2e}, tolerance {:.0e}), \
                     identical actions {}/{}, {} distinct",
                    report.observations,
                    report.worst_relative_error,
                    report.mean_relative_error,
                    report.tolerance,
                    report.identical_actions,
                    report.observations,
                    report.distinct_actions
                );
            }
            if !report.passes() {
                return Ok(ExitCode::FAILURE);
            }
        }
        Cmd::Demos { .. } | Cmd::Sft { .. } | Cmd::Eval { .. } => {
            eprintln!("aerodpo-train: this subcommand is not built yet; it does nothing and exits with status 2.");
            return Ok(ExitCode::from(2));
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    match run(cli) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("aerodpo-train: {e:#}");
            ExitCode::FAILURE
        }
    }
}
