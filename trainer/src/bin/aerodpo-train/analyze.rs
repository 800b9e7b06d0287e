//! `aerodpo-train analyze`: diagnostics of what a pilot does when it crashes or stops
//! far from the target, and which hints a demonstration set's stops come with.

use super::common::*;

/// The flights an `analyze` diagnostic looks at.
#[derive(clap::Args)]
pub struct FlightArgs {
    /// Model directory (model.gguf, mmproj.gguf, optional config.toml).
    #[arg(long, required_unless_present = "baseline")]
    pub model: Option<PathBuf>,
    /// A non-learning baseline instead: greedy-direction, expert or reactive.
    #[arg(long, conflicts_with = "model")]
    pub baseline: Option<String>,
    /// Split: seen, unseen-object, unseen-map (or train).
    #[arg(long, default_value = "seen")]
    pub split: String,
    /// Number of routes (from --start).
    #[arg(long, default_value_t = 30)]
    pub episodes: u32,
    /// First route.
    #[arg(long, default_value_t = 0)]
    pub start: u32,
    /// Side of one camera view in px (default: the model's config.toml, else 96).
    #[arg(long)]
    pub view_size: Option<u32>,
    /// llama.cpp threads.
    #[arg(long, default_value_t = 1)]
    pub threads: u32,
    /// The teacher's look-ahead, m (0 = off; as `demos --lookahead`, for the
    /// teacher a model's data was labelled by).
    #[arg(long, default_value_t = 0.0)]
    pub lookahead: f32,
    /// The teacher lands only within this many metres, over the target (0 = off).
    #[arg(long, default_value_t = 0.0)]
    pub overhead_landing: f32,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Subcommand)]
pub enum AnalyzeCmd {
    /// Every crash: the last decision, the teacher's at the state before it
    /// (restored bit for bit) and whether the teacher's move would have been free.
    Collisions(FlightArgs),
    /// Every stop asked for farther than the success radius from the target.
    Stops(FlightArgs),
    /// Per direction hint: stops and moves of demonstration directories.
    Hints {
        /// Demonstration directories.
        #[arg(long, num_args = 1.., required = true)]
        data: Vec<PathBuf>,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

/// Runs one diagnostic.
pub fn run(what: AnalyzeCmd) -> Result<ExitCode> {
    use aerodpo_trainer::analyze;
    let (f, collisions) = match what {
        AnalyzeCmd::Hints { data, json } => {
            for d in &data {
                let r = analyze::hint_stops(d)?;
                if json {
                    println!("{}", serde_json::json!({ "data": d, "report": r }));
                } else {
                    print!("{}: {}", d.display(), r.text());
                }
            }
            return Ok(ExitCode::SUCCESS);
        }
        AnalyzeCmd::Collisions(f) => (f, true),
        AnalyzeCmd::Stops(f) => (f, false),
    };
    let split: Split = f.split.parse()?;
    if f.episodes == 0 || f.start >= split.len() {
        anyhow::bail!(
            "--start {} and --episodes {} leave no route of {split} ({} routes)",
            f.start,
            f.episodes,
            split.len()
        );
    }
    let routes = f.start..f.start + f.episodes.min(split.len() - f.start);
    let mut teacher = aerodpo_sim::ReactiveExpert::with_lookahead(f.lookahead)
        .and_then(|e| e.with_overhead_landing(f.overhead_landing))
        .map_err(|e| anyhow::anyhow!("teacher: {e}"))?;
    let mut chosen =
        aerodpo_trainer::eval::AnyPilot::choose(f.model.as_deref(), f.baseline.as_deref(), f.view_size, f.threads)?;
    let (text, json) = if collisions {
        let r = analyze::collisions(chosen.pilot(), &mut teacher, split, routes)?;
        (r.text(), serde_json::to_string(&r)?)
    } else {
        let r = analyze::far_stops(chosen.pilot(), &mut teacher, split, routes)?;
        (r.text(), serde_json::to_string(&r)?)
    };
    if f.json {
        println!("{json}");
    } else {
        print!("{text}");
    }
    Ok(ExitCode::SUCCESS)
}
