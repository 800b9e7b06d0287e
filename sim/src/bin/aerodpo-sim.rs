//! `aerodpo-sim`: the embedded deterministic world from the command line — list
//! splits, render a route's cameras and map, fly the expert or the greedy baseline
//! over a split with TravelUAV metrics, trace an episode's observation hashes, and
//! benchmark rendering, stepping and rollback.

use aerodpo_core::{Decision, FrameLayout};
use aerodpo_sim::plot::{save_png, TopDown};
use aerodpo_sim::{
    evaluate_parallel, Catalog, Difficulty, Episode, EpisodeResult, Expert, GreedyDirection, Pilot, ReactiveExpert,
    Split,
};
use anyhow::{anyhow, bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

/// The embedded deterministic world of AeroDPO: procedural city maps, multirotor
/// dynamics, ray-cast RGB + depth cameras, collision, rollback, routes, metrics and
/// the privileged expert.
#[derive(Parser, Debug)]
#[command(name = "aerodpo-sim", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Route counts per split, with Easy/Hard (plans every route: a few seconds for all splits).
    Splits {
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Only these splits (default: all four).
        #[arg(long, value_delimiter = ',')]
        split: Vec<String>,
    },
    /// Render one route's start: mosaic.png (front over down), depth.png, map.png.
    Render {
        /// Split name: train, seen, unseen-object or unseen-map.
        #[arg(long)]
        split: String,
        /// Route index within the split.
        #[arg(long)]
        route: u32,
        /// View size in pixels (each camera is size × size; 1..=2048).
        #[arg(long, default_value_t = 384)]
        size: u32,
        /// Output directory (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Fly this many expert steps before rendering (0 = the start pose).
        #[arg(long, default_value_t = 0)]
        steps: u32,
    },
    /// Fly a policy over the first N routes of a split and print TravelUAV metrics.
    Fly {
        /// Which pilot flies.
        #[arg(long, value_enum)]
        policy: PolicyName,
        /// Split name: train, seen, unseen-object or unseen-map.
        #[arg(long)]
        split: String,
        /// Number of routes (from route 0); capped at the split's size.
        #[arg(long)]
        episodes: u32,
        /// Print the report as JSON on stdout.
        #[arg(long)]
        json: bool,
        /// Write a top-down trajectory PNG per episode into this directory.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// The reactive expert's options (only with `--policy reactive`).
        #[command(flatten)]
        reactive: ReactiveOpts,
    },
    /// Fly one route and print each step's decision, pose and observation hash.
    Trace {
        /// Split name.
        #[arg(long)]
        split: String,
        /// Route index.
        #[arg(long)]
        route: u32,
        /// Which pilot flies.
        #[arg(long, value_enum, default_value_t = PolicyName::Expert)]
        policy: PolicyName,
        /// At most this many steps.
        #[arg(long, default_value_t = 30)]
        steps: u32,
        /// View size of the hashed observations.
        #[arg(long, default_value_t = 96)]
        size: u32,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Measure rendering, stepping and snapshot/restore speed.
    Bench {
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Seconds spent per measurement.
        #[arg(long, default_value_t = 1.5)]
        seconds: f64,
    },
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
enum PolicyName {
    /// The privileged planner (A* with clearance, smoothed).
    Expert,
    /// Turn to the fuzzy direction, fly forward, land within 20 m.
    GreedyDirection,
    /// The privileged reactive expert: hint turns, a local field over the exact geometry.
    Reactive,
}

/// The reactive expert's options, m.
#[derive(clap::Args, Debug, Clone, Copy)]
struct ReactiveOpts {
    /// The reactive expert lands within this 3-D distance of the target, m
    /// (below the 20 m success radius; only with `--policy reactive`).
    #[arg(long, default_value_t = aerodpo_sim::pilot::EXPERT_LAND_RADIUS_M)]
    land_radius: f32,
    /// The reactive expert's look-ahead, m (0: off; only with `--policy reactive`).
    #[arg(long, default_value_t = 0.0)]
    lookahead: f32,
    /// Half-width of the reactive expert's look-ahead corridor, m (0: the path's
    /// line alone; only with `--policy reactive`).
    #[arg(long, default_value_t = 0.0)]
    lookahead_width: f32,
    /// The reactive expert lands only within this horizontal distance of the
    /// target, over it, m (0: off; only with `--policy reactive`).
    #[arg(long, default_value_t = 0.0)]
    overhead_landing: f32,
    /// The reactive expert tracks the goal's altitude within this horizontal
    /// distance of it, m (more than the map: always; only with `--policy reactive`).
    #[arg(long, default_value_t = aerodpo_sim::REACTIVE_APPROACH_RANGE_M)]
    approach_range: f32,
    /// The reactive expert climbs to this altitude while beyond the approach
    /// range, m (0: off; only with `--policy reactive`).
    #[arg(long, default_value_t = 0.0)]
    cruise_altitude: f32,
}

impl ReactiveOpts {
    /// The reactive expert these options describe.
    fn expert(&self) -> Result<ReactiveExpert> {
        let e = ReactiveExpert::with_lookahead(self.lookahead).map_err(|e| anyhow!("--lookahead: {e}"))?;
        let e = e.with_lookahead_width(self.lookahead_width).map_err(|e| anyhow!("--lookahead-width: {e}"))?;
        let e = e.with_land_radius(self.land_radius).map_err(|e| anyhow!("--land-radius: {e}"))?;
        let e = e.with_overhead_landing(self.overhead_landing).map_err(|e| anyhow!("--overhead-landing: {e}"))?;
        let e = e.with_approach_range(self.approach_range).map_err(|e| anyhow!("--approach-range: {e}"))?;
        e.with_cruise_altitude(self.cruise_altitude).map_err(|e| anyhow!("--cruise-altitude: {e}"))
    }
}

/// The pilot `p`; `reactive` is what flies for [`PolicyName::Reactive`].
fn make_pilot(p: PolicyName, reactive: ReactiveExpert) -> Box<dyn Pilot + Send> {
    match p {
        PolicyName::Expert => Box::new(Expert::new()),
        PolicyName::GreedyDirection => Box::new(GreedyDirection),
        PolicyName::Reactive => Box::new(reactive),
    }
}

struct Boxed(Box<dyn Pilot + Send>);
impl Pilot for Boxed {
    fn name(&self) -> &str {
        self.0.name()
    }
    fn reset(&mut self, e: &Episode) {
        self.0.reset(e)
    }
    fn decide(&mut self, e: &Episode) -> Result<Decision> {
        self.0.decide(e)
    }
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("aerodpo-sim: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn parse_split(s: &str) -> Result<Split> {
    s.parse::<Split>().map_err(anyhow::Error::from)
}

fn bar(n: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(n);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Splits { json, split } => splits(json, &split),
        Cmd::Render { split, route, size, out, steps } => render(parse_split(&split)?, route, size, &out, steps),
        Cmd::Fly { policy, split, episodes, json, plot, reactive } => {
            fly(policy, parse_split(&split)?, episodes, json, plot, reactive)
        }
        Cmd::Trace { split, route, policy, steps, size, json } => {
            trace(parse_split(&split)?, route, policy, steps, size, json)
        }
        Cmd::Bench { json, seconds } => bench(json, seconds),
    }
}

fn splits(json: bool, only: &[String]) -> Result<()> {
    let chosen: Vec<Split> = if only.is_empty() {
        Split::ALL.to_vec()
    } else {
        only.iter().map(|s| parse_split(s)).collect::<Result<_>>()?
    };
    let cat = Catalog::new();
    let total: u64 = chosen.iter().map(|s| s.len() as u64).sum();
    let pb = bar(total, "planning routes");
    let mut out = serde_json::Map::new();
    for s in &chosen {
        let routes: Vec<_> = (0..s.len())
            .into_par_iter()
            .map(|i| {
                let r = cat.route(*s, i);
                pb.inc(1);
                r
            })
            .collect::<Result<_, _>>()?;
        let easy = routes.iter().filter(|r| r.difficulty == Difficulty::Easy).count();
        let mean_len = routes.iter().map(|r| r.reference_length_m as f64).sum::<f64>() / routes.len().max(1) as f64;
        let max_len = routes.iter().map(|r| r.reference_length_m).fold(0.0f32, f32::max);
        let ev: Vec<_> = routes.iter().map(|r| r.evasions(&cat.world(r.map))).collect();
        let frac = |f: &dyn Fn(&aerodpo_sim::routes::Evasions) -> bool| {
            ev.iter().filter(|e| f(e)).count() as f64 / ev.len().max(1) as f64
        };
        let evasions = serde_json::json!({
            "climb": frac(&|e| e.climb), "turn": frac(&|e| e.turn), "under": frac(&|e| e.under),
        });
        let maps = s.maps();
        let mut families: Vec<String> = maps.iter().map(|m| m.family.to_string()).collect();
        families.dedup();
        out.insert(
            s.name().to_string(),
            serde_json::json!({
                "routes": routes.len(),
                "easy": easy,
                "hard": routes.len() - easy,
                "maps": maps.len(),
                "families": families,
                "categories": s.categories().len(),
                "seed": format!("{:#x}", s.seed()),
                "mean_reference_m": mean_len,
                "max_reference_m": max_len,
                "evasions": evasions,
            }),
        );
    }
    pb.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        for (k, v) in &out {
            println!(
                "{k:14} routes {:5}  easy {:5}  hard {:5}  maps {:3}",
                v["routes"], v["easy"], v["hard"], v["maps"]
            );
        }
    }
    Ok(())
}

fn check_size(size: u32) -> Result<()> {
    if size == 0 || size > 2048 {
        bail!(
            "--size {size} is out of range: use 1..=2048 pixels per view (96 for the tiny model, 384 for the real one)"
        );
    }
    Ok(())
}

fn ensure_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create output directory {}", dir.display()))?;
    let probe = dir.join(".aerodpo-sim-write-test");
    std::fs::write(&probe, b"").with_context(|| format!("output directory {} is not writable", dir.display()))?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}

fn render(split: Split, route: u32, size: u32, out: &Path, steps: u32) -> Result<()> {
    check_size(size)?;
    let cat = Catalog::new();
    let r = cat.route(split, route)?;
    ensure_dir(out)?;
    let world = cat.world(r.map);
    let mut ep = Episode::new(world.clone(), r.clone());
    if steps > 0 {
        let mut ex = Expert::new();
        ex.reset(&ep);
        for _ in 0..steps {
            if ep.is_done() {
                break;
            }
            let d = ex.decide(&ep)?;
            ep.step(&d);
        }
    }
    let layout = FrameLayout::mosaic(size, true)?;
    let mut rgb = vec![0u8; layout.rgb_len()];
    let mut depth = vec![0f32; layout.pixels()];
    ep.render(size, &mut rgb, Some(&mut depth))?;
    let (w, h) = (layout.width(), layout.height());
    let img = image::RgbImage::from_raw(w, h, rgb).context("mosaic buffer size")?;
    save_png(&out.join("mosaic.png"), |p| img.save_with_format(p, image::ImageFormat::Png))?;
    // Depth as 8-bit: near is bright, 100 m and beyond black.
    let dimg = image::GrayImage::from_fn(w, h, |x, y| {
        let d = depth[(y * w + x) as usize];
        image::Luma([(255.0 * (1.0 - (d / 100.0).min(1.0))) as u8])
    });
    save_png(&out.join("depth.png"), |p| dimg.save_with_format(p, image::ImageFormat::Png))?;
    let mut map = TopDown::new(&world, &r.objects, 800)?;
    map.route(&r);
    map.trajectory(ep.trajectory(), [255, 40, 40]);
    map.save(&out.join("map.png"))?;
    println!(
        "{}",
        serde_json::json!({
            "split": split, "route": route, "map": r.map.to_string(), "description": r.description,
            "hint": ep.hint().text(), "reference_m": r.reference_length_m, "difficulty": r.difficulty,
            "out": out.display().to_string(), "files": ["mosaic.png", "depth.png", "map.png"],
        })
    );
    Ok(())
}

fn fly(
    policy: PolicyName,
    split: Split,
    episodes: u32,
    json: bool,
    plot: Option<PathBuf>,
    reactive_opts: ReactiveOpts,
) -> Result<()> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let expert = reactive_opts.expert()?;
    if !expert.is_plain() && policy != PolicyName::Reactive {
        bail!(
            "--land-radius, --lookahead, --lookahead-width, --overhead-landing, --approach-range and --cruise-altitude are the reactive expert's: give them with --policy reactive"
        );
    }
    if let Some(d) = &plot {
        ensure_dir(d)?;
    }
    let n = episodes.min(split.len());
    let cat = Catalog::new();
    let pb = bar(n as u64, &format!("{} on {}", make_pilot(policy, expert).name(), split));
    let plot_errors = Mutex::new(Vec::<String>::new());
    let (report, results) = evaluate_parallel(
        &cat,
        split,
        n,
        || Boxed(make_pilot(policy, expert)),
        |ep, res| {
            pb.inc(1);
            if let Some(dir) = &plot {
                if let Err(e) = plot_episode(ep, res, dir) {
                    plot_errors.lock().unwrap_or_else(|e| e.into_inner()).push(e.to_string());
                }
            }
        },
    )?;
    pb.finish_and_clear();
    if let Some(e) = plot_errors.into_inner().unwrap_or_else(|e| e.into_inner()).first() {
        bail!("writing trajectory plots failed: {e}");
    }
    tracing::info!(episodes = results.len(), "evaluation done");
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} on {} ({} episodes): {}",
            make_pilot(policy, expert).name(),
            split,
            report.episodes,
            report.summary_line()
        );
        println!("  easy: {:?}\n  hard: {:?}\n  ncf: {:?}", report.easy, report.hard, report.ncf_breakdown);
    }
    Ok(())
}

fn plot_episode(ep: &Episode, res: &EpisodeResult, dir: &Path) -> Result<()> {
    aerodpo_sim::plot::plot_episode(ep.world(), ep.route(), ep.trajectory(), res, dir)?;
    Ok(())
}

fn fnv(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

fn trace(split: Split, route: u32, policy: PolicyName, steps: u32, size: u32, json: bool) -> Result<()> {
    check_size(size)?;
    let cat = Catalog::new();
    let r = cat.route(split, route)?;
    let mut ep = Episode::new(cat.world(r.map), r);
    let mut pilot = make_pilot(policy, ReactiveExpert::new());
    pilot.reset(&ep);
    let layout = FrameLayout::mosaic(size, true)?;
    let mut rgb = vec![0u8; layout.rgb_len()];
    let mut depth = vec![0f32; layout.pixels()];
    let mut rows = Vec::new();
    for _ in 0..steps {
        if ep.is_done() {
            break;
        }
        ep.render(size, &mut rgb, Some(&mut depth))?;
        let depth_bytes: Vec<u8> = depth.iter().flat_map(|d| d.to_le_bytes()).collect();
        let d = pilot.decide(&ep)?;
        let o = ep.step(&d);
        let p = o.pose;
        rows.push(serde_json::json!({
            "step": o.step, "decision": d.to_string(), "rgb_hash": format!("{:016x}", fnv(&rgb)),
            "depth_hash": format!("{:016x}", fnv(&depth_bytes)),
            "pose": [p.position.north, p.position.east, p.position.down, p.yaw_rad],
        }));
    }
    let out = serde_json::json!({ "split": split, "route": route, "steps": rows, "result": ep.result() });
    if json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}

fn bench(json: bool, seconds: f64) -> Result<()> {
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 60.0) {
        bail!("--seconds {seconds} is out of range: use (0, 60]");
    }
    let cat = Catalog::new();
    let r = cat.route(Split::Seen, 0)?;
    let world = cat.world(r.map);
    world.prepare_collision();
    let mut ep = Episode::new(world.clone(), r.clone());
    let mut ex = Expert::new();
    ex.reset(&ep);
    // Move a few steps in so the view is a typical one (street, buildings, ground).
    for _ in 0..3 {
        let d = ex.decide(&ep)?;
        ep.step(&d);
    }
    let time = |f: &mut dyn FnMut()| -> f64 {
        let t0 = Instant::now();
        let mut n = 0u64;
        while t0.elapsed().as_secs_f64() < seconds {
            f();
            n += 1;
        }
        n as f64 / t0.elapsed().as_secs_f64()
    };
    let render_rate = |size: u32, threads: usize| -> Result<f64> {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        let layout = FrameLayout::mosaic(size, true)?;
        let mut rgb = vec![0u8; layout.rgb_len()];
        let mut depth = vec![0f32; layout.pixels()];
        Ok(pool.install(|| time(&mut || ep.render(size, &mut rgb, Some(&mut depth)).expect("valid buffers"))))
    };
    let threads = rayon::current_num_threads();
    let tiny_1 = render_rate(96, 1)?;
    let tiny_n = render_rate(96, threads)?;
    let big_n = render_rate(384, threads)?;
    let px = FrameLayout::mosaic(96, false)?.pixels() as f64;
    // Steps: replay the expert's own decisions for this route from the start, so the
    // motions (turns, 5 m moves, climbs) are the ones a real episode executes.
    let start = ep.snapshot();
    let mut pattern: Vec<Decision> = Vec::new();
    while !ep.is_done() {
        let d = ex.decide(&ep)?;
        ep.step(&d);
        pattern.push(d);
    }
    ep.restore(&start)?;
    let mut k = 0usize;
    let steps_per_s = time(&mut || {
        if k == pattern.len() {
            ep.restore(&start).expect("same route");
            k = 0;
        }
        ep.step(&pattern[k]);
        k += 1;
    });
    ep.restore(&start)?;
    for d in pattern.iter().take(3) {
        ep.step(d);
    }
    let mid = ep.snapshot();
    let substeps_per_step = {
        ep.restore(&start)?;
        for d in &pattern {
            ep.step(d);
        }
        ep.substeps() as f64 / ep.steps().max(1) as f64
    };
    let t0 = Instant::now();
    let iters = 200_000u32;
    for _ in 0..iters {
        let s = std::hint::black_box(ep.snapshot());
        ep.restore(&s)?;
    }
    let snap_ns = t0.elapsed().as_nanos() as f64 / iters as f64;
    ep.restore(&mid)?;
    let out = serde_json::json!({
        "mosaic_px": [96, 192],
        "renders_per_s": tiny_n,
        "rays_per_s": tiny_n * px,
        "renders_per_s_one_thread": tiny_1,
        "rays_per_s_one_thread": tiny_1 * px,
        "renders_384_per_s": big_n,
        "rays_384_per_s": big_n * FrameLayout::mosaic(384, false)?.pixels() as f64,
        "steps_per_s": steps_per_s,
        "substeps_per_step": substeps_per_step,
        "snapshot_restore_ns": snap_ns,
        "threads": threads,
        "map": r.map.to_string(),
        "primitives": world.primitives().len(),
    });
    if json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}
