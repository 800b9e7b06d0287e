//! `aerodpo-train`: the offline trainer of the AeroDPO policy, one module per subcommand.
//!
//! `init` (random-init model as GGUF + mmproj), `export` (checkpoint → GGUF), `average`
//! (a weight-space soup), `bench` (one image step through llama.cpp), `parity` (candle ==
//! llama.cpp), `step-bench` (the training step), `demos` (expert demonstrations as
//! Parquet), `sft` (behaviour cloning + export), `score` (offline agreement), `analyze`
//! (diagnostics) and `eval` (closed-loop metrics through the runtime). Any of them runs
//! from a recipe: `aerodpo-train <command> --recipe FILE`.

mod analyze;
mod average;
mod bench;
mod common;
mod demos;
mod eval;
mod export;
mod init;
mod parity;
mod score;
mod sft;
mod step_bench;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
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
    Init(init::Args),
    /// Export a checkpoint (directory with model.safetensors + config.toml) to
    /// model.gguf + mmproj.gguf + config.toml in --out.
    Export(export::Args),
    /// Average checkpoints of one architecture in weight space (a model soup of
    /// fine-tunes of one ancestor): writes the averaged checkpoint (model.safetensors
    /// and config.toml, usable by `export` and `sft --init`) and average.json into
    /// --out, and its export into OUT/model.
    Average(average::Args),
    /// Time image + prompt steps of an exported model through llama.cpp (mtmd).
    Bench(bench::Args),
    /// Check that a model's export runs in llama.cpp exactly as in candle: logits at
    /// the action positions within 1e-2 relative and identical greedy action texts
    /// on seeded synthetic observations. Exits 1 when parity fails.
    Parity(parity::Args),
    /// Time the candle training step (forward + backward + AdamW with clipping, as
    /// `sft` runs it) on a batch of seeded synthetic observations; the torch peer
    /// `trainer/peer/torch_step.py` times the same architecture and batch.
    StepBench(step_bench::Args),
    /// Record expert demonstrations (mosaic, prompt, action text) as Parquet shards,
    /// with expert-relabelled perturbed states for recoveries. Resumable: rerun the
    /// same command after a kill and only the missing shards are recorded.
    Demos(demos::Args),
    /// Supervised fine-tuning on demonstrations (loss on the action tokens only),
    /// AdamW with warmup + cosine, gradient clipping, checkpoints; then export
    /// model.gguf + mmproj.gguf into OUT/model, loss.png and metrics.json into OUT.
    Sft(sft::Args),
    /// Offline agreement of an exported model with the labels of a demonstration
    /// directory (every sample through the runtime's LlamaPolicy): exact actions and
    /// the stop decision's precision and recall.
    Score(score::Args),
    /// Diagnostics: what a pilot does when it crashes or stops far from the
    /// target, and which hints a demonstration set's stops come with.
    Analyze {
        #[command(subcommand)]
        what: analyze::AnalyzeCmd,
    },
    /// Closed-loop evaluation of an exported model (model.gguf + mmproj.gguf) in the
    /// world through the runtime's LlamaPolicy; prints TravelUAV metrics in the JSON
    /// shape of `aerodpo-sim fly`.
    Eval(eval::Args),
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.cmd {
        Cmd::Init(a) => init::run(a),
        Cmd::Export(a) => export::run(a),
        Cmd::Average(a) => average::run(a),
        Cmd::Bench(a) => bench::run(a),
        Cmd::Parity(a) => parity::run(a),
        Cmd::StepBench(a) => step_bench::run(a),
        Cmd::Demos(a) => demos::run(a),
        Cmd::Sft(a) => sft::run(a),
        Cmd::Score(a) => score::run(a),
        Cmd::Analyze { what } => analyze::run(what),
        Cmd::Eval(a) => eval::run(a),
    }
}

/// `aerodpo-train <command> --recipe FILE [--stage S | --from S] [--dry-run] [flags…]`:
/// the recipe's stages in order, each parsed as its own command line, the
/// given flags overriding the keys of the stages of `<command>`.
fn run_recipe(r: aerodpo_trainer::recipe::RecipeArgs) -> Result<ExitCode> {
    use clap::{CommandFactory, FromArgMatches};
    let recipe = aerodpo_trainer::recipe::Recipe::load(&r.recipe, &Cli::command())?;
    let stages = recipe.select(r.stage.as_deref(), r.from.as_deref())?;
    if let Some(n) = recipe.threads {
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            // Before any thread pool exists: the recipe's training threads.
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        }
    }
    let mut parsed = Vec::new();
    for s in stages {
        let mut argv = vec!["aerodpo-train".to_string(), s.command.clone()];
        argv.extend(s.args.iter().cloned());
        if s.command == r.command {
            argv.extend(r.overrides.iter().cloned());
        }
        let cmd = Cli::command().mut_subcommand(&s.command, |c| c.args_override_self(true));
        let m = cmd
            .try_get_matches_from(&argv)
            .map_err(|e| anyhow::anyhow!("recipe {} stage {}: {}", r.recipe.display(), s.name, e.render()))?;
        parsed.push((s, argv, Cli::from_arg_matches(&m)?));
    }
    for (s, argv, cli) in parsed {
        eprintln!("aerodpo-train: recipe {} stage {}: {}", recipe.name, s.name, argv[1..].join(" "));
        if r.dry_run {
            continue;
        }
        let code = run(cli).with_context(|| format!("recipe {} stage {}", r.recipe.display(), s.name))?;
        if code != ExitCode::SUCCESS {
            return Ok(code);
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Logs to stderr, `RUST_LOG` or warnings.
fn init_tracing() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let recipe = match aerodpo_trainer::recipe::RecipeArgs::take(&args) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("aerodpo-train: {e:#}");
            return ExitCode::FAILURE;
        }
    };
    if let Some(r) = recipe {
        init_tracing();
        return match run_recipe(r) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("aerodpo-train: {e:#}");
                ExitCode::FAILURE
            }
        };
    }
    let cli = Cli::parse();
    init_tracing();
    match run(cli) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("aerodpo-train: {e:#}");
            ExitCode::FAILURE
        }
    }
}
