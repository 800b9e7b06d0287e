//! `aerodpo-train eval`: closed-loop evaluation of an exported model (model.gguf +
//! mmproj.gguf) in the world through the runtime's LlamaPolicy; prints TravelUAV metrics in
//! the JSON shape of `aerodpo-sim fly`.

use super::common::*;

fn plot_episode(ep: &aerodpo_sim::Episode, res: &aerodpo_sim::EpisodeResult, dir: &Path) -> Result<()> {
    aerodpo_sim::plot::plot_episode(ep.world(), ep.route(), ep.trajectory(), res, dir)?;
    Ok(())
}

#[derive(clap::Args)]
pub struct Args {
    /// Model directory (model.gguf, mmproj.gguf, optional config.toml).
    #[arg(long, required_unless_present = "baseline")]
    pub model: Option<PathBuf>,
    /// Fly a non-learning baseline instead of a model: greedy-direction, expert or reactive.
    #[arg(long, conflicts_with = "model")]
    pub baseline: Option<String>,
    /// Split: seen, unseen-object, unseen-map (or train).
    #[arg(long)]
    pub split: String,
    /// Number of routes (from --start); capped at the split's size.
    #[arg(long)]
    pub episodes: u32,
    /// First route (e.g. held-out train routes for model selection).
    #[arg(long, default_value_t = 0)]
    pub start: u32,
    /// Side of one camera view in px (default: the model's config.toml, else 96).
    #[arg(long)]
    pub view_size: Option<u32>,
    /// llama.cpp threads.
    #[arg(long, default_value_t = 1)]
    pub threads: u32,
    /// Write a top-down trajectory PNG per episode into this directory.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Diagnostic: replace the pilot's stop with a privileged one — land once
    /// closer to the target than this many metres (default 19.5, as
    /// greedy-direction does), never elsewhere (a stop asked for farther away
    /// becomes a hover). Splits the failures into the stop and the flight.
    #[arg(long, num_args = 0..=1, default_missing_value = "19.5", value_name = "RADIUS_M")]
    pub oracle_stop: Option<f32>,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let Args { model, baseline, split, episodes, start, view_size, threads, plot, oracle_stop, json } = a;
    let split: Split = split.parse()?;
    if episodes == 0 {
        anyhow::bail!("--episodes must be at least 1");
    }
    if start >= split.len() {
        anyhow::bail!("--start {start} is beyond split {split} ({} routes)", split.len());
    }
    if let Some(d) = &plot {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let mut chosen =
        aerodpo_trainer::eval::AnyPilot::choose(model.as_deref(), baseline.as_deref(), view_size, threads)?;
    let pilot = chosen.pilot();
    let mut oracle = None;
    let pilot: &mut dyn Pilot = match oracle_stop {
        Some(r) => {
            oracle.insert(aerodpo_sim::OracleStop::new(pilot, r).map_err(|e| anyhow::anyhow!("--oracle-stop: {e}"))?)
        }
        None => pilot,
    };
    let n = episodes.min(split.len() - start);
    let cat = aerodpo_sim::Catalog::new();
    let bar = progress(n as u64, "eval");
    let mut plot_err: Option<anyhow::Error> = None;
    let mut results = Vec::with_capacity(n as usize);
    for i in start..start + n {
        let route = cat.route(split, i)?;
        let mut ep = aerodpo_sim::Episode::new(cat.world(route.map), route);
        let r = aerodpo_sim::fly_episode(&mut ep, pilot)?;
        bar.inc(1);
        if let Some(d) = &plot {
            if let Err(e) = plot_episode(&ep, &r, d) {
                plot_err.get_or_insert(e);
            }
        }
        results.push(r);
    }
    let report = aerodpo_sim::EvalReport::from_results(split, &results);
    let name = pilot.name().to_string();
    let oracle_line = oracle.as_ref().map(|o| {
        format!(
            "\n  oracle stop: {} stops taken within {} m, {} stops asked for farther away replaced by a hover",
            o.taken,
            oracle_stop.unwrap_or_default(),
            o.suppressed
        )
    });
    drop(oracle);
    let decode_summary = chosen.model().map(|p| format!(" ({})", p.stats().summary())).unwrap_or_default();
    bar.finish_and_clear();
    if let Some(e) = plot_err {
        return Err(e.context("writing trajectory plots"));
    }
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} on {} routes {start}..{} ({} episodes): {}{decode_summary}",
            name,
            split,
            start + n,
            report.episodes,
            report.summary_line(),
        );
        println!("  easy: {:?}\n  hard: {:?}\n  ncf: {:?}", report.easy, report.hard, report.ncf_breakdown);
        if let Some(l) = oracle_line {
            println!("{}", &l[1..]);
        }
    }
    Ok(ExitCode::SUCCESS)
}
