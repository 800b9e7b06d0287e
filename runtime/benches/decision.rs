//! Criterion benches of one policy decision (mosaic + prompt → action) for the
//! shipped model in each committed form — F16 (`models/aerodpo-tiny-sft`), Q8_0 and
//! Q4_K_M — on the fast path and the plain path, over a fixed set of observations
//! rendered by the world (`bench/observations/`: 96 × 192 mosaics with their hint
//! and target description). Each iteration decides the next observation in the set,
//! so the fast path's prompt-prefix reuse is what it is in flight.
//!
//! Each is measured twice: group `decision` in wall-clock time (the latency), and
//! group `decision_cpu` in CPU time of the process ([`common::CpuTime`]) — on a shared
//! machine the wall clock also counts the time spent waiting for a core, the CPU
//! time does not, so the same-run ratios the suite reports (fast / plain per form,
//! Q8_0 / F16 and Q4_K_M / F16 per path) are taken from `decision_cpu`.
//!
//! GPU variant: build with `--features cuda` and set `AERODPO_BENCH_GPU_LAYERS`
//! (e.g. 999) — the ids then end in `-gpu`. Without the feature, or without the
//! variable, every layer runs on the CPU.
//!
//! Threads: one by default (`AERODPO_BENCH_THREADS=N` for N, `0` for llama.cpp's
//! physical-core default). On a shared machine whose cores are all busy, llama.cpp's
//! worker threads wait for each other at every graph barrier and a 15 ms decision was
//! measured at 2.5 s with 2 threads; one thread keeps the figure a property of the code.

use aerodpo_core::{DirectionHint, UserTurn};
use aerodpo_runtime::{DecodeMode, LlamaConfig, LlamaPolicy, Observation, Policy};
// The CPU-time measurement lives with the firmware bridge's benches (below the runtime in
// the crate arrows); one file serves both crates.
#[path = "../../firmware-bridge/benches/common/mod.rs"]
mod common;

use common::CpuTime;
use criterion::measurement::Measurement;
use criterion::{BenchmarkId, Criterion};
use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The model forms measured: (id, directory under the workspace root).
const FORMS: [(&str, &str); 3] = [
    ("f16", "models/aerodpo-tiny-sft"),
    ("q8_0", "models/aerodpo-tiny-sft-q8_0"),
    ("q4_k_m", "models/aerodpo-tiny-sft-q4_k_m"),
];

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// One committed observation: mosaic pixels, hint and description.
struct Recorded {
    rgb: Vec<u8>,
    width: u32,
    height: u32,
    hint: DirectionHint,
    description: String,
}

fn observations() -> Vec<Recorded> {
    let dir = root().join("bench").join("observations");
    let index = dir.join("observations.json");
    let text = std::fs::read_to_string(&index).unwrap_or_else(|e| panic!("{}: {e}", index.display()));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", index.display()));
    let list = v["observations"].as_array().unwrap_or_else(|| panic!("{}: no observations", index.display()));
    list.iter()
        .map(|o| {
            let file = dir.join(o["file"].as_str().expect("file name"));
            let img = image::open(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display())).to_rgb8();
            let hint_text = o["hint"].as_str().expect("hint");
            let hint = DirectionHint::ALL
                .into_iter()
                .find(|h| h.text() == hint_text)
                .unwrap_or_else(|| panic!("{}: unknown hint {hint_text:?}", index.display()));
            Recorded {
                width: img.width(),
                height: img.height(),
                rgb: img.into_raw(),
                hint,
                description: o["description"].as_str().expect("description").to_string(),
            }
        })
        .collect()
}

fn env_u32(name: &str) -> Option<u32> {
    let v = std::env::var(name).ok()?;
    Some(v.parse().unwrap_or_else(|_| panic!("{name}={v:?} is not a number")))
}

fn decision<M: Measurement>(c: &mut Criterion<M>, group: &str) {
    let obs = observations();
    let turns: Vec<UserTurn<'_>> =
        obs.iter().map(|o| UserTurn::new(o.hint, &o.description).expect("a valid prompt")).collect();
    let gpu_layers = env_u32("AERODPO_BENCH_GPU_LAYERS").unwrap_or(0);
    // A `-gpu` id measured on the CPU would poison the comparison: refuse instead.
    assert!(
        gpu_layers == 0 || cfg!(feature = "cuda"),
        "AERODPO_BENCH_GPU_LAYERS={gpu_layers} needs a `--features cuda` build of aerodpo-runtime"
    );
    let threads = match env_u32("AERODPO_BENCH_THREADS").unwrap_or(1) {
        0 => None,
        n => Some(n),
    };
    let suffix = if gpu_layers > 0 { "-gpu" } else { "" };
    let mut g = c.benchmark_group(group);
    for (form, dir) in FORMS {
        let dir = root().join(dir);
        if !dir.join("model.gguf").exists() {
            eprintln!("{group}/{form}: {} is missing, skipped", dir.display());
            continue;
        }
        for (path, mode) in [("fast", DecodeMode::Fast), ("plain", DecodeMode::Plain)] {
            let cfg = LlamaConfig {
                mode,
                n_gpu_layers: gpu_layers,
                n_threads: threads,
                n_threads_batch: threads,
                ..LlamaConfig::default()
            };
            let mut policy = LlamaPolicy::load(&dir, &cfg).unwrap_or_else(|e| panic!("loading {}: {e}", dir.display()));
            let views: Vec<Observation<'_>> = obs
                .iter()
                .zip(&turns)
                .map(|(o, t)| Observation::new(&o.rgb, o.width, o.height, t).expect("a valid observation"))
                .collect();
            let mut k = 0usize;
            g.bench_function(BenchmarkId::new(format!("{form}{suffix}"), path), |b| {
                b.iter(|| {
                    let out = policy.decide(black_box(&views[k % views.len()])).expect("a decision");
                    k += 1;
                    black_box(out.decision)
                })
            });
        }
    }
    g.finish();
}

fn config<M: Measurement>(c: Criterion<M>) -> Criterion<M> {
    c.sample_size(30)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3))
        .configure_from_args()
}

fn main() {
    let mut wall = config(Criterion::default());
    decision(&mut wall, "decision");
    let mut cpu = config(Criterion::default().with_measurement(CpuTime));
    decision(&mut cpu, "decision_cpu");
    wall.final_summary();
}
