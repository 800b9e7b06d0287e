//! `aerodpo-train demos`: expert demonstrations as Parquet shards.

use super::common::*;
use aerodpo_trainer::demos::{self, DemoOptions};

#[derive(clap::Args)]
pub struct Args {
    /// Output directory (demos-NNNNN.parquet, options.json, manifest.json).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub opts: DemoOptions,
    /// Model directory (model.gguf + mmproj.gguf) of the learner for --flight learner,
    /// flown through the runtime's LlamaPolicy as `eval` does.
    #[arg(long)]
    pub learner: Option<PathBuf>,
    /// llama.cpp threads of the learner.
    #[arg(long, default_value_t = 1)]
    pub learner_threads: u32,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// FNV-1a over a model directory's two GGUF files: pins a learner recording to the
/// exact learner it was made with.
fn model_digest(dir: &Path) -> Result<u64> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for f in [gguf::MODEL_FILE, gguf::MMPROJ_FILE] {
        let p = dir.join(f);
        let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
        for b in bytes {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    Ok(h)
}

pub fn run(a: Args) -> Result<ExitCode> {
    let Args { out, opts, learner, learner_threads, json } = a;
    let (flight, view_size, routes) = (opts.flight, opts.view_size, opts.routes);
    let mut pilot = match (&learner, flight) {
        (Some(dir), demos::Flight::Learner) => {
            Some(aerodpo_trainer::eval::load_pilot(dir, view_size, learner_threads)?)
        }
        (None, demos::Flight::Learner) => anyhow::bail!("--flight learner needs --learner DIR"),
        (Some(_), _) => anyhow::bail!("--learner is only used with --flight learner"),
        (None, _) => None,
    };
    let learner_id = match &learner {
        Some(dir) => Some(format!("{} {:016x}", dir.display(), model_digest(dir)?)),
        None => None,
    };
    let opts = DemoOptions { learner: learner_id, ..opts };
    let bar = progress(routes as u64, "demos");
    let l = pilot.as_mut().map(|p| p as &mut dyn Pilot);
    let s = demos::record_with(&out, &opts, l, |d| bar.set_position(d as u64))?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        println!(
            "{} shards ({} written now), {} samples ({} relabelled states, {} stops) in {}",
            s.shards,
            s.written,
            s.samples,
            s.perturbed,
            s.stops,
            out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}
