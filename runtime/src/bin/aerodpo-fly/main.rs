//! `aerodpo-fly`: the onboard AeroDPO policy.
//!
//! * `run --config fly.toml` — fly a mission: camera frames from iceoryx2, the
//!   GGUF policy through llama.cpp, motion targets through the firmware bridge
//!   (MAVLink: connect, stream, OFFBOARD/GUIDED, arm, take-off, then one primitive
//!   per decision; exit status 3 when the vehicle ends the mission itself).
//! * `once --model DIR --image mosaic.png --object "..." --bearing-deg 30` — one
//!   decision with per-stage timings (the debugging tool, like `llama-mtmd-cli`).
//! * `bench --model DIR` — decision latency per stage, plain and fast paths, and
//!   the ratio to a bare llama-cpp-2 `mtmd` loop on the same prompt.
//!
//! One module per subcommand: [`run`], [`once`], [`bench`]; the model flags they share
//! are [`ModelArgs`] ([`model_args`]).

mod bench;
mod model_args;
mod once;
mod run;

use anyhow::Result;
use clap::{Parser, Subcommand};
use model_args::ModelArgs;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "aerodpo-fly",
    version,
    about = "The onboard AeroDPO policy: llama.cpp over GGUF, iceoryx2 camera frames, motion targets for the flight controller."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Fly the mission of a fly.toml (see configs/fly.example.toml).
    Run(run::RunArgs),
    /// Decide once on a mosaic PNG and print the decision with per-stage timings.
    Once {
        #[command(flatten)]
        model: ModelArgs,
        /// The mosaic: square views stacked top to bottom (front over down), RGB or RGBA PNG.
        #[arg(long)]
        image: PathBuf,
        /// Object description used in the prompt.
        #[arg(long)]
        object: String,
        /// Body-frame bearing to the target in degrees (positive = right); picks the fuzzy direction.
        #[arg(long, allow_hyphen_values = true)]
        bearing_deg: f64,
        /// Print JSON on stdout instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Measure decision latency (plain and fast paths) against a bare llama-cpp-2 mtmd loop.
    Bench {
        #[command(flatten)]
        model: ModelArgs,
        /// Observations measured (seeded synthetic mosaics, hints and descriptions).
        #[arg(long, default_value_t = 100)]
        n: usize,
        /// Observations run first and not measured.
        #[arg(long, default_value_t = 5)]
        warmup: usize,
        /// View size in px (the mosaic is VIEW × 2·VIEW); default: the model card's mosaic, else 96.
        #[arg(long)]
        view: Option<u32>,
        /// Seed of the synthetic observations.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print JSON on stdout instead of text.
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    // iceoryx2 reports a missing config file as a warning; only errors matter here
    // (override with IOX2_LOG_LEVEL).
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let cli = Cli::parse();
    match real_main(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("aerodpo-fly: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn real_main(cli: Cli) -> Result<ExitCode> {
    match cli.cmd {
        Cmd::Run(args) => run::run(args),
        Cmd::Once { model, image, object, bearing_deg, json } => once::once(model, image, object, bearing_deg, json),
        Cmd::Bench { model, n, warmup, view, seed, json } => bench::bench(model, n, warmup, view, seed, json),
    }
}
