//! `aerodpo-train score`: offline agreement of an exported model with the labels of a
//! demonstration directory (every sample through the runtime's LlamaPolicy): exact actions
//! and the stop decision's precision and recall.

use super::common::*;
use aerodpo_trainer::demos;

#[derive(clap::Args)]
pub struct Args {
    /// Model directory (model.gguf + mmproj.gguf).
    #[arg(long)]
    pub model: PathBuf,
    /// Demonstration directory (from `demos`).
    #[arg(long)]
    pub data: PathBuf,
    /// At most this many samples (in shard order).
    #[arg(long, default_value_t = usize::MAX)]
    pub max: usize,
    /// llama.cpp threads.
    #[arg(long, default_value_t = 1)]
    pub threads: u32,
    /// Print JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let Args { model, data, max, threads, json } = a;
    let samples = demos::read_dir(&data)?;
    let n = samples.len().min(max);
    let view = samples.first().map_or(96, |s| s.decode_rgb().map_or(96, |(_, w, _)| w as u32));
    let mut pilot = aerodpo_trainer::eval::load_pilot(&model, view, threads)?;
    let mut agg = aerodpo_trainer::eval::Agreement::default();
    let bar = progress(n as u64, "score");
    for s in &samples[..n] {
        let label: aerodpo_core::Decision = s.action.parse().context("label")?;
        let got = aerodpo_trainer::eval::decide_sample(&mut pilot, s)?;
        agg.add(&label, &got);
        tracing::debug!(route = s.route, step = s.step, label = %label, policy = %got, "score");
        bar.inc(1);
    }
    bar.finish_and_clear();
    let ratio = |a: usize, b: usize| if b == 0 { f64::NAN } else { a as f64 / b as f64 };
    let out = serde_json::json!({
        "model": model, "data": data, "agreement": agg,
        "exact_rate": ratio(agg.exact, agg.samples),
        "stop_precision": ratio(agg.both_stop, agg.policy_stops),
        "stop_recall": ratio(agg.both_stop, agg.label_stops),
    });
    if json {
        println!("{out}");
    } else {
        println!("{out:#}");
    }
    Ok(ExitCode::SUCCESS)
}
