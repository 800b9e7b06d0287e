//! Decision latency of one model directory, per stage, as JSON — the measuring
//! step of the scale ladder (`scripts/ladder`), which generates the rungs with
//! `aerodpo-train init` and quantizes them with `aerodpo-quantize`.
//!
//! It is a bench target (not an `aerodpo-fly` subcommand) because the ladder's
//! rungs need a context larger than the flight default (2304 image tokens at
//! the real 384 × 768 mosaic) and a handful of repetitions, nothing more:
//!
//! ```text
//! cargo bench -p aerodpo-runtime --profile dev --bench ladder -- \
//!     --model target/ladder/r0-tiny-f16-q8_0 --view 384 --n 3 --warmup 1
//! ```
//!
//! Observations are the seeded synthetic mosaics of `aerodpo_runtime::bench`
//! (what `aerodpo-fly bench` uses), so every rung sees the same inputs.

use aerodpo_core::UserTurn;
use aerodpo_runtime::bench::{quantiles, synthetic_observations, Quantiles};
use aerodpo_runtime::{DecodeMode, LlamaConfig, LlamaPolicy, Observation, Policy, StageTimings};
use anyhow::{bail, Context, Result};
use clap::Parser;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// Decision latency of one model directory on seeded observations (JSON on stdout).
#[derive(Parser)]
struct Args {
    /// Model directory (model.gguf, mmproj.gguf). Required, except when run by `cargo test
    /// --benches` (no arguments), which only checks that the target starts.
    #[arg(long)]
    model: Option<PathBuf>,
    /// View size, px (the mosaic is VIEW × 2·VIEW).
    #[arg(long, default_value_t = 384)]
    view: u32,
    /// Decisions measured.
    #[arg(long, default_value_t = 3)]
    n: usize,
    /// Decisions run first and not measured.
    #[arg(long, default_value_t = 1)]
    warmup: usize,
    /// llama.cpp threads (decoder and batch; 0 = physical cores). One by default: on a
    /// shared machine with busy cores, more threads stall each other at graph barriers.
    #[arg(long, default_value_t = 1)]
    threads: u32,
    /// Layers offloaded to the GPU (needs a `--features cuda` build).
    #[arg(long, default_value_t = 0)]
    gpu_layers: u32,
    /// Context length to ask for (capped by the model's trained length).
    #[arg(long, default_value_t = 4096)]
    n_ctx: u32,
    /// Decoding path.
    #[arg(long, value_enum, default_value = "fast")]
    path: PathArg,
    /// Seed of the synthetic observations.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Passed by `cargo bench`; ignored.
    #[arg(long, hide = true)]
    bench: bool,
}

#[derive(Clone, Copy, clap::ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
enum PathArg {
    Fast,
    Plain,
}

#[derive(Serialize)]
struct Report {
    model: String,
    view: u32,
    mosaic: [u32; 2],
    path: PathArg,
    threads: [u32; 2],
    gpu_layers: u32,
    n: usize,
    warmup: usize,
    load_ms: f64,
    prompt_tokens: u32,
    tokenize_ms: Quantiles,
    encode_ms: Quantiles,
    prefill_ms: Quantiles,
    decode_ms: Quantiles,
    total_ms: Quantiles,
    /// CPU time of the process per decision (all threads), ms: with one thread, what
    /// the decision costs regardless of how long it waited for a core.
    cpu_ms: Quantiles,
    /// Time the process's threads waited in the run queue per decision, ms (load).
    runqueue_wait_ms: Quantiles,
    samples_total_ms: Vec<f64>,
}

/// CPU time and run-queue wait of every thread of this process, ns (Linux
/// `/proc/self/task/*/schedstat`; `None` elsewhere).
fn sched_ns() -> Option<(u64, u64)> {
    let mut run = 0u64;
    let mut wait = 0u64;
    for t in std::fs::read_dir("/proc/self/task").ok()? {
        let s = std::fs::read_to_string(t.ok()?.path().join("schedstat")).ok()?;
        let mut f = s.split_whitespace().map(|x| x.parse::<u64>().ok());
        run += f.next()??;
        wait += f.next()??;
    }
    Some((run, wait))
}

fn main() -> Result<()> {
    let a = Args::parse();
    let Some(model) = a.model.clone() else {
        if a.bench {
            bail!("--model is required");
        }
        eprintln!("ladder: nothing to measure without --model (see scripts/ladder)");
        return Ok(());
    };
    if a.n == 0 {
        bail!("--n must be at least 1");
    }
    let cfg = LlamaConfig {
        n_threads: (a.threads > 0).then_some(a.threads),
        n_threads_batch: (a.threads > 0).then_some(a.threads),
        n_gpu_layers: a.gpu_layers,
        n_ctx: a.n_ctx,
        mode: match a.path {
            PathArg::Fast => DecodeMode::Fast,
            PathArg::Plain => DecodeMode::Plain,
        },
        ..LlamaConfig::default()
    };
    let t = Instant::now();
    let mut policy = LlamaPolicy::load(&model, &cfg).with_context(|| format!("loading {}", model.display()))?;
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    policy.set_expected_size(None);
    let obs = synthetic_observations(a.seed, a.warmup + a.n, a.view);
    let mut timings: Vec<StageTimings> = Vec::with_capacity(a.n);
    let (mut cpu, mut wait) = (Vec::new(), Vec::new());
    let mut prompt_tokens = 0;
    for (i, o) in obs.iter().enumerate() {
        let turn = UserTurn::new(o.hint, o.description)?;
        let ob = Observation::new(&o.rgb, o.width, o.height, &turn)?;
        let s0 = sched_ns();
        let out = policy.decide(&ob).with_context(|| format!("decision {i} of {}", model.display()))?;
        let s1 = sched_ns();
        eprintln!("decision {}/{}: {:.1} ms", i + 1, obs.len(), out.timings.total_ms);
        prompt_tokens = out.prompt_tokens;
        if i >= a.warmup {
            timings.push(out.timings);
            if let (Some((r0, w0)), Some((r1, w1))) = (s0, s1) {
                cpu.push(r1.saturating_sub(r0) as f64 / 1e6);
                wait.push(w1.saturating_sub(w0) as f64 / 1e6);
            }
        }
    }
    let q = |f: fn(&StageTimings) -> f64| quantiles(&timings.iter().map(f).collect::<Vec<_>>());
    let (tn, tb) = policy.threads();
    let r = Report {
        model: model.display().to_string(),
        view: a.view,
        mosaic: [a.view, 2 * a.view],
        path: a.path,
        threads: [tn, tb],
        gpu_layers: a.gpu_layers,
        n: a.n,
        warmup: a.warmup,
        load_ms,
        prompt_tokens,
        tokenize_ms: q(|t| t.tokenize_ms),
        encode_ms: q(|t| t.encode_ms),
        prefill_ms: q(|t| t.prefill_ms),
        decode_ms: q(|t| t.decode_ms),
        total_ms: q(|t| t.total_ms),
        cpu_ms: quantiles(&cpu),
        runqueue_wait_ms: quantiles(&wait),
        samples_total_ms: timings.iter().map(|t| t.total_ms).collect(),
    };
    println!("{}", serde_json::to_string_pretty(&r)?);
    Ok(())
}
