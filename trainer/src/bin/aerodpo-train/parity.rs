//! `aerodpo-train parity`: check that a model's export runs in llama.cpp exactly as in
//! candle: logits at the action positions within 1e-2 relative and identical greedy action
//! texts on seeded synthetic observations. Exits 1 when parity fails.

use super::common::*;

#[derive(clap::Args)]
pub struct Args {
    /// Checkpoint directory (model.safetensors + config.toml) to check.
    #[arg(long, conflicts_with = "config")]
    pub checkpoint: Option<PathBuf>,
    /// Or: a model config, initialised with --seed.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed for --config.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Directory with model.gguf + mmproj.gguf to compare against; by default
    /// the model is exported (F32) to a temporary directory first.
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// Number of observations.
    #[arg(long, default_value_t = 200)]
    pub observations: usize,
    /// Seed of the observations.
    #[arg(long, default_value_t = 2024)]
    pub obs_seed: u64,
    /// llama.cpp threads (n_threads and n_threads_batch).
    #[arg(long, default_value_t = llama::DEFAULT_THREADS)]
    pub threads: i32,
    /// llama.cpp KV-cache precision: f16 (its default, as the runtime runs) or f32.
    #[arg(long, default_value = "f16")]
    pub kv: llama::CacheType,
    /// llama.cpp flash attention for the text decoder: off (f32 attention, the
    /// parity configuration), auto (llama.cpp's default: f16 attention on CPU,
    /// up to ~2e-2 relative logit deviation on trained weights) or on.
    #[arg(long, default_value = "off")]
    pub flash_attn: llama::FlashAttention,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let Args { checkpoint, config, seed, model_dir, observations, obs_seed, threads, kv, flash_attn, json } = a;
    let dev = Device::Cpu;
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
    let runner = llama::Gguf::load(&dir.join(gguf::MODEL_FILE), &dir.join(gguf::MMPROJ_FILE), threads)?;
    let mut session = runner.session_with(cfg.text.context_length as u32, llama::Numerics { kv, flash_attn })?;
    let obs = obs::observations(obs_seed, observations, cfg.mosaic.view_size);
    let bar = indicatif::ProgressBar::new(observations as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("parity {bar:40} {pos}/{len} [{elapsed_precise}<{eta_precise}]")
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
    Ok(ExitCode::SUCCESS)
}
