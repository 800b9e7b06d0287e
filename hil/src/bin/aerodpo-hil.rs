//! `aerodpo-hil`: hardware-in-the-loop — the world behind MAVLink + iceoryx2, flown by `aerodpo-fly`.
//!
//! * `sitl --split S --route R --peer 127.0.0.1:PORT` — one route behind a PX4-like endpoint.
//! * `run --model DIR --split S --episodes N --speed max --json` — both processes per
//!   episode, TravelUAV metrics in the JSON shape of `aerodpo-sim fly`.

use aerodpo_hil::sitl::{Drive, Flavour, SitlConfig, Speed};
use aerodpo_hil::{run_episodes, Faults, RunConfig};
use aerodpo_sim::Split;
use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "aerodpo-hil",
    version,
    about = "Hardware-in-the-loop: the AeroDPO world behind MAVLink and iceoryx2, flown by the real runtime process."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Serve one route of the world as a MAVLink vehicle with a camera over iceoryx2.
    Sitl(SitlArgs),
    /// Fly a model through HIL over routes of a split: world and runtime as two processes
    /// (with `--arducopter`: a real ArduCopter SITL flies, the world is its camera).
    Run(RunArgs),
    /// Be the cameras of a real autopilot for one route: render and judge collisions at the
    /// pose it reports (joins its second MAVLink port as component 100).
    Camera(CameraArgs),
}

#[derive(Args)]
struct CameraArgs {
    /// Split: train, seen, unseen-object, unseen-map.
    #[arg(long)]
    split: String,
    /// Route index within the split.
    #[arg(long)]
    route: u32,
    /// The autopilot's second MAVLink port (ArduCopter SITL: SERIAL1, TCP 5762).
    #[arg(long, default_value = "tcpout:127.0.0.1:5762")]
    autopilot: String,
    /// Camera view size in px.
    #[arg(long, default_value_t = 96)]
    view: u32,
    /// iceoryx2 camera service.
    #[arg(long, default_value = "aerodpo/camera/mosaic")]
    service: String,
    /// Give up after this many wall seconds.
    #[arg(long, default_value_t = 900)]
    wall_limit_s: u64,
    /// Write the episode record as JSON here.
    #[arg(long)]
    result: Option<PathBuf>,
    /// Print one JSON line per finished step on stdout.
    #[arg(long)]
    progress: bool,
}

#[derive(Args)]
struct FaultArgs {
    /// Probability (0..1) that a camera frame is not published.
    #[arg(long, default_value_t = 0.0)]
    drop_frames: f64,
    /// Wall-clock delay before each camera frame is published, ms.
    #[arg(long, default_value_t = 0)]
    frame_delay_ms: u64,
    /// Probability (0..1) that a MAVLink message is lost, each way.
    #[arg(long, default_value_t = 0.0)]
    mavlink_loss: f64,
    /// Seed of the fault generators.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(Args)]
struct SitlArgs {
    /// Split: train, seen, unseen-object, unseen-map.
    #[arg(long)]
    split: String,
    /// Route index in the split.
    #[arg(long)]
    route: u32,
    /// Where the runtime's bridge listens (its `udpin:` address), HOST:PORT.
    #[arg(long)]
    peer: String,
    /// Time: `max` (lockstep: the world waits for each decision) or a factor of real time (1, 4, …).
    #[arg(long, default_value = "max")]
    speed: Speed,
    /// Autopilot semantics to imitate.
    #[arg(long, value_enum, default_value_t = Flavour::Px4)]
    autopilot: Flavour,
    /// What flies an announced action: the world's primitive tracker (exactly `Episode::step`)
    /// or the MAVLink setpoints received.
    #[arg(long, value_enum)]
    drive: Option<Drive>,
    /// Camera view size in px (the mosaic is VIEW × 2·VIEW).
    #[arg(long, default_value_t = 96)]
    view: u32,
    /// Publish the depth section too.
    #[arg(long)]
    depth: bool,
    /// iceoryx2 camera service name.
    #[arg(long, default_value = aerodpo_core::CAMERA_SERVICE)]
    service: String,
    /// Camera rate in simulated time when not in lockstep, Hz.
    #[arg(long, default_value_t = 10.0)]
    camera_hz: f64,
    /// In lockstep: wall seconds of runtime silence, or of a frame left unanswered, after which
    /// time runs at 1× until the runtime answers (every simulated-time timer then acts).
    #[arg(long, default_value_t = 5.0)]
    lockstep_timeout_s: f64,
    /// After an offboard-loss hold, land after this many simulated seconds.
    #[arg(long, default_value_t = 3.0)]
    loss_land_s: f64,
    /// Give up after this many wall seconds.
    #[arg(long, default_value_t = 900)]
    wall_limit_s: u64,
    /// ArduPilot flavour: the RC throttle stick, µs (1000 as SITL feeds it: LOITER sinks;
    /// 1500 centres it).
    #[arg(long, default_value_t = 1000.0)]
    rc_throttle_us: f32,
    /// Simulated seconds until the EKF has a position estimate; arming is refused before.
    #[arg(long, default_value_t = 0.0)]
    position_after_s: f64,
    /// Write the episode record (result, trajectory, events, measurements) as JSON here.
    #[arg(long)]
    result: Option<PathBuf>,
    /// Print one JSON line per finished step on stdout.
    #[arg(long)]
    progress: bool,
    /// Print the record as JSON on stdout at the end.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    faults: FaultArgs,
}

#[derive(Args)]
struct RunArgs {
    /// Model directory (model.gguf, mmproj.gguf, optional adapter*.gguf, model.toml).
    #[arg(long)]
    model: PathBuf,
    /// Split: train, seen, unseen-object, unseen-map.
    #[arg(long)]
    split: String,
    /// Episodes (routes FIRST..FIRST+N).
    #[arg(long, default_value_t = 5)]
    episodes: u32,
    /// First route.
    #[arg(long, default_value_t = 0)]
    first_route: u32,
    /// Time: `max` (lockstep) or a factor of real time (1, 4, …).
    #[arg(long, default_value = "max")]
    speed: Speed,
    /// Camera view size in px; default: the model card's mosaic width, else 96.
    #[arg(long)]
    view: Option<u32>,
    /// Autopilot semantics of the world's endpoint.
    #[arg(long, value_enum, default_value_t = Flavour::Px4)]
    autopilot: Flavour,
    /// What flies the actions (default: tracker in lockstep, setpoints otherwise).
    #[arg(long, value_enum)]
    drive: Option<Drive>,
    /// Decoder threads of the runtime (default: its own default).
    #[arg(long)]
    threads: Option<u32>,
    /// Per-episode logs (fly.toml, world and runtime logs and records).
    #[arg(long, default_value = "hil-out/logs")]
    logs: PathBuf,
    /// Write trajectory pictures (one PNG per episode) into this folder.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// The aerodpo-fly binary (default: next to this one).
    #[arg(long)]
    fly_bin: Option<PathBuf>,
    /// Stall the runtime's policy for this many ms of wall time on decision `--stall-at-step`
    /// (its bridge, setpoint stream and deadline watchdog keep running): past the simulated
    /// decision deadline the vehicle holds, past the stall landing it lands.
    #[arg(long)]
    stall_policy_ms: Option<u64>,
    /// Freeze the whole runtime process for this many ms of wall time (SIGSTOP/SIGCONT) once,
    /// after step `--stall-at-step`: its setpoint stream stops too (PX4 offboard loss).
    #[arg(long)]
    freeze_runtime_ms: Option<u64>,
    /// The decision (0-based) that `--stall-policy-ms` stalls; the step after which
    /// `--freeze-runtime-ms` applies.
    #[arg(long, default_value_t = 2)]
    stall_at_step: u32,
    /// The runtime's decision deadline, ms of simulated time (past it the vehicle holds).
    #[arg(long, default_value_t = 2000)]
    decision_timeout_ms: u64,
    /// A decision still running this long after its deadline makes the runtime land, ms of
    /// simulated time (0: hold for as long as it takes).
    #[arg(long, default_value_t = 5000)]
    stall_land_ms: u64,
    /// Kill the runtime process after this many steps.
    #[arg(long)]
    kill_runtime_at_step: Option<u32>,
    /// Wall-clock limit per episode, s.
    #[arg(long, default_value_t = 900)]
    episode_timeout_s: u64,
    /// In lockstep: wall seconds of runtime silence, or of a frame left unanswered, after
    /// which the world's time runs at 1× until the runtime answers (so a dead or stuck
    /// runtime meets its own simulated-time deadlines and the vehicle's failsafes).
    #[arg(long, default_value_t = 5.0)]
    lockstep_timeout_s: f64,
    /// Fly a real ArduCopter SITL (this binary, built from ArduPilot's source) instead of the
    /// world's own flight controller; the world renders and judges at the pose it reports.
    #[arg(long)]
    arducopter: Option<PathBuf>,
    /// ArduCopter's default parameters (default: Tools/autotest/default_params/copter.parm of
    /// the source tree the binary was built in).
    #[arg(long)]
    arducopter_defaults: Option<PathBuf>,
    /// SITL's speed-up with `--arducopter` (simulated seconds per wall second).
    #[arg(long, default_value_t = 4.0)]
    arducopter_speedup: f64,
    /// Print the full report as JSON on stdout (metrics under "report", as `aerodpo-sim fly --json`).
    #[arg(long)]
    json: bool,
    /// Also write the full JSON report to this file (atomically), whatever `--json` says.
    #[arg(long)]
    report: Option<PathBuf>,
    #[command(flatten)]
    faults: FaultArgs,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Sitl(a) => sitl(a),
        Cmd::Run(a) => run(a),
        Cmd::Camera(a) => camera(a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("aerodpo-hil: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn parse_split(s: &str) -> Result<Split> {
    s.parse::<Split>().map_err(|e| anyhow::anyhow!("{e}"))
}

fn check_prob(name: &str, p: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&p) {
        bail!("{name} {p} is not a probability in 0..=1");
    }
    Ok(())
}

fn check_faults(f: &FaultArgs) -> Result<()> {
    check_prob("--drop-frames", f.drop_frames)?;
    check_prob("--mavlink-loss", f.mavlink_loss)
}

fn default_drive(speed: Speed) -> Drive {
    match speed {
        Speed::Lockstep => Drive::Tracker,
        Speed::Factor(_) => Drive::Setpoints,
    }
}

fn sitl(a: SitlArgs) -> Result<()> {
    check_faults(&a.faults)?;
    if a.view == 0 || a.view > aerodpo_core::frame::MAX_VIEW_SIZE {
        bail!("--view {} is outside 1..={}", a.view, aerodpo_core::frame::MAX_VIEW_SIZE);
    }
    if !(a.lockstep_timeout_s > 0.0 && a.lockstep_timeout_s.is_finite()) {
        bail!("--lockstep-timeout-s must be positive");
    }
    if !(800.0..=2200.0).contains(&a.rc_throttle_us) {
        bail!("--rc-throttle-us {} is outside 800..=2200 µs", a.rc_throttle_us);
    }
    if !(a.position_after_s >= 0.0 && a.position_after_s.is_finite()) {
        bail!("--position-after-s must be a finite number of seconds >= 0");
    }
    let cfg = SitlConfig {
        split: parse_split(&a.split)?,
        route: a.route,
        peer: a.peer,
        flavour: a.autopilot,
        speed: a.speed,
        drive: a.drive.unwrap_or(default_drive(a.speed)),
        view_size: a.view,
        depth: a.depth,
        camera_service: a.service,
        camera_hz: a.camera_hz,
        lockstep_timeout: Duration::from_secs_f64(a.lockstep_timeout_s),
        loss_land_s: a.loss_land_s.max(0.0),
        wall_limit: Duration::from_secs(a.wall_limit_s),
        faults: Faults::new(
            a.faults.drop_frames,
            (a.faults.frame_delay_ms > 0).then(|| Duration::from_millis(a.faults.frame_delay_ms)),
            a.faults.mavlink_loss,
            a.faults.seed,
        ),
        result: a.result,
        progress: a.progress,
        rc_throttle_us: a.rc_throttle_us,
        position_after_s: a.position_after_s,
    };
    let stop = AtomicBool::new(false);
    let rec = aerodpo_hil::run_sitl(&cfg, &stop)?;
    if a.json {
        println!("{}", serde_json::to_string(&rec)?);
    }
    Ok(())
}

fn run(a: RunArgs) -> Result<()> {
    check_faults(&a.faults)?;
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if a.decision_timeout_ms == 0 || a.decision_timeout_ms > 60_000 {
        bail!("--decision-timeout-ms {} is outside 1..=60000", a.decision_timeout_ms);
    }
    if a.stall_land_ms > 600_000 {
        bail!("--stall-land-ms {} is outside 0..=600000", a.stall_land_ms);
    }
    if !(a.lockstep_timeout_s > 0.0 && a.lockstep_timeout_s.is_finite()) {
        bail!("--lockstep-timeout-s must be positive");
    }
    let split = parse_split(&a.split)?;
    let exe = std::env::current_exe().context("locating this binary")?;
    let dir = exe.parent().map(PathBuf::from).unwrap_or_default();
    let files = aerodpo_runtime::ModelFiles::discover(&a.model, &Default::default())
        .with_context(|| format!("model directory {}", a.model.display()))?;
    let view = a.view.or_else(|| files.card.as_ref().and_then(|c| c.mosaic).map(|[w, _]| w)).unwrap_or(96);
    let cfg = RunConfig {
        model: a.model.clone(),
        split,
        first_route: a.first_route,
        episodes: a.episodes,
        speed: a.speed,
        view_size: view,
        flavour: a.autopilot,
        drive: a.drive.unwrap_or(default_drive(a.speed)),
        threads: a.threads,
        log_dir: a.logs,
        plot: a.plot,
        hil_bin: exe.clone(),
        fly_bin: a.fly_bin.unwrap_or_else(|| dir.join("aerodpo-fly")),
        drop_frames: a.faults.drop_frames,
        frame_delay_ms: a.faults.frame_delay_ms,
        stall_policy_ms: a.stall_policy_ms,
        freeze_runtime_ms: a.freeze_runtime_ms,
        stall_at_step: a.stall_at_step,
        decision_timeout_ms: a.decision_timeout_ms,
        stall_land_ms: a.stall_land_ms,
        kill_runtime_at_step: a.kill_runtime_at_step,
        mavlink_loss: a.faults.mavlink_loss,
        episode_timeout: Duration::from_secs(a.episode_timeout_s.max(10)),
        seed: a.faults.seed,
        lockstep_timeout_s: a.lockstep_timeout_s,
        arducopter: match &a.arducopter {
            Some(bin) => {
                let defaults = a.arducopter_defaults.clone().unwrap_or_else(|| {
                    bin.ancestors().nth(4).unwrap_or(Path::new("/")).join("Tools/autotest/default_params/copter.parm")
                });
                if !bin.is_file() {
                    bail!("--arducopter {}: no such file", bin.display());
                }
                if !defaults.is_file() {
                    bail!(
                        "ArduCopter's default parameters {}: no such file (--arducopter-defaults)",
                        defaults.display()
                    );
                }
                if !(a.arducopter_speedup > 0.0 && a.arducopter_speedup <= 20.0) {
                    bail!("--arducopter-speedup {} is outside (0, 20]", a.arducopter_speedup);
                }
                Some(aerodpo_hil::ArduCopterSitl { bin: bin.clone(), defaults, speedup: a.arducopter_speedup })
            }
            None => None,
        },
    };
    let n = a.episodes.min(split.len().saturating_sub(a.first_route));
    let bar = indicatif::ProgressBar::new(n as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {elapsed} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_prefix(format!("HIL {split}"));
    let rep = run_episodes(&cfg, |i, e| {
        bar.set_position(i as u64 + 1);
        if let Some(r) = e.result {
            bar.set_message(format!("route {}: {:?} in {} steps", e.route, r.end, r.steps));
        }
    })?;
    bar.finish_and_clear();
    if let Some(p) = &a.report {
        aerodpo_hil::write_atomic(p, &serde_json::to_vec(&rep)?).with_context(|| format!("writing {}", p.display()))?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&rep)?);
        return Ok(());
    }
    let r = &rep.report;
    let how = match &cfg.arducopter {
        Some(ap) => format!("a real ArduCopter SITL at {}x, the world as its camera", ap.speedup),
        None => format!("speed {:?}", rep.speed),
    };
    println!("{} on {} through HIL ({} episodes, {how}): {}", rep.model.display(), split, r.episodes, r.summary_line());
    for e in &rep.episodes {
        let res = e.result.map(|r| format!("{:?} after {} steps, NE {:.1} m", r.end, r.steps, r.ne_m));
        println!(
            "  route {:>4}: {}  runtime exit {:?} ({}){}",
            e.route,
            res.unwrap_or_else(|| "no result".into()),
            e.runtime_exit,
            match (&e.runtime_end, &e.runtime_vehicle_error) {
                (Some(end), Some(err)) => format!("{end}: {err}"),
                (Some(x), None) | (None, Some(x)) => x.clone(),
                (None, None) => "no log".into(),
            },
            if e.notes.is_empty() { String::new() } else { format!("  [{}]", e.notes.join("; ")) }
        );
    }
    let m = &rep.measurements;
    println!(
        "  wall per step {:.1} ms (world {:.2} ms), frame→decision p50 {:.2} ms p99 {:.2} ms, setpoint jitter (sim) p99 {:.2} ms",
        m.wall_ms_per_step.p50,
        m.world_wall_ms_per_step.p50,
        m.frame_to_decision_ms.p50,
        m.frame_to_decision_ms.p99,
        m.setpoint_jitter_sim_ms.p99
    );
    Ok(())
}

fn camera(a: CameraArgs) -> Result<()> {
    if a.view == 0 || a.view > aerodpo_core::frame::MAX_VIEW_SIZE {
        bail!("--view {} is outside 1..={}", a.view, aerodpo_core::frame::MAX_VIEW_SIZE);
    }
    let cfg = aerodpo_hil::CameraConfig {
        split: parse_split(&a.split)?,
        route: a.route,
        autopilot: a.autopilot,
        view_size: a.view,
        camera_service: a.service,
        wall_limit: Duration::from_secs(a.wall_limit_s),
        result: a.result,
        progress: a.progress,
    };
    let stop = AtomicBool::new(false);
    aerodpo_hil::run_camera(&cfg, &stop)?;
    Ok(())
}
