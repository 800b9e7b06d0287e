//! `aerodpo-train bench`: time image + prompt steps of an exported model through llama.cpp
//! (mtmd).

use super::common::*;

#[derive(clap::Args)]
pub struct Args {
    /// Directory holding model.gguf and mmproj.gguf.
    #[arg(long)]
    pub model_dir: PathBuf,
    /// llama.cpp threads (n_threads and n_threads_batch).
    #[arg(long, default_value_t = llama::DEFAULT_THREADS)]
    pub threads: i32,
    /// Timed steps (after one warm-up step).
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    /// llama.cpp flash attention: auto, on or off.
    #[arg(long, default_value = "auto")]
    pub flash_attn: llama::FlashAttention,
    /// Print JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let Args { model_dir, threads, steps, flash_attn, json } = a;
    let cfg = ModelConfig::from_file(&model_dir.join(CONFIG_FILE))?;
    let runner = llama::Gguf::load(&model_dir.join(gguf::MODEL_FILE), &model_dir.join(gguf::MMPROJ_FILE), threads)?;
    let opts = llama::Numerics { flash_attn, ..Default::default() };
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
    Ok(ExitCode::SUCCESS)
}
