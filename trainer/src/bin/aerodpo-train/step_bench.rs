//! `aerodpo-train step-bench`: time the candle training step (forward + backward + AdamW
//! with clipping, as `sft` runs it) on a batch of seeded synthetic observations; the torch
//! peer `trainer/peer/torch_step.py` times the same architecture and batch.

use super::common::*;
use aerodpo_trainer::sft::{self, SftOptions};

#[derive(clap::Args)]
pub struct Args {
    /// Model config (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Samples per step.
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// Timed steps (after two warm-up steps).
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Use candle's plain op compositions instead of the fused one-node ops (dense,
    /// norms, RoPE, SwiGLU, attention, softmax, row-broadcasts: the "before" of the
    /// speed-up; same values and gradients).
    #[arg(long)]
    pub unfused: bool,
    /// Print JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let Args { config, batch_size, steps, unfused, json } = a;
    let dev = Device::Cpu;
    aerodpo_trainer::model::ops::set_fused(!unfused);
    let cfg = ModelConfig::from_file(&config)?;
    let vm = init::init(&cfg, 0, &dev)?;
    let tok = llama::Tokenizer::for_config(&cfg)?;
    let o = obs::observations(1, batch_size, cfg.mosaic.view_size);
    let actions: Vec<String> =
        (0..batch_size).map(|i| format!("{:02} 49 {:02}", (i * 10) % 100, 98 - (i * 10) % 99)).collect();
    let batch = aerodpo_trainer::train::ActionBatch::new(&vm.model, &tok, &o, &actions, &dev)?;
    let opts = SftOptions::default();
    let mut opt = sft::AdamW::new(&vm.varmap)?;
    let mut times = Vec::with_capacity(steps);
    for i in 0..steps + 2 {
        let t = std::time::Instant::now();
        let loss = aerodpo_trainer::train::action_loss(&vm.model, &batch)?;
        let grads = loss.backward()?;
        opt.step(&grads, &opts, 1e-4, i as u64 + 1)?;
        if i >= 2 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    times.sort_by(|a, b| a.total_cmp(b));
    let median = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
    let (text, vision) = init::parameter_counts(&vm.varmap);
    let out = serde_json::json!({
        "impl": "candle", "fused": !unfused, "config": config, "params": text + vision, "batch_size": batch_size,
        "steps": steps, "step_s_median": median, "step_s_min": times.first(),
        "samples_per_s": batch_size as f64 / median,
        "prefix_len": batch.prefix.dim(1)?, "suffix_len": batch.suffix.dim(1)?,
        "image_tokens": cfg.image_tokens(), "action_rows": batch.targets.dim(0)?,
        "threads": candle_core::utils::get_num_threads(),
    });
    if json {
        println!("{out}");
    } else {
        println!(
            "candle train step, batch {batch_size}: median {median:.3} s ({:.1} samples/s)",
            batch_size as f64 / median
        );
    }
    Ok(ExitCode::SUCCESS)
}
