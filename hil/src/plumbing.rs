//! What every way of running HIL episodes shares: the run's configuration, its
//! errors and report types, the child processes and their `fly.toml`, and
//! collecting the world's record and the runtime's log into measurements.
//! `run.rs` (lockstep with our world) and `real.rs` (a real ArduCopter SITL)
//! both build on it.

use crate::sitl::{Drive, Flavour, Quantiles, Speed};
use aerodpo_sim::{EpisodeResult, EvalReport, Split};
use serde::Serialize;

use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

/// ArduCopter SITL, as built from ArduPilot's source.
#[derive(Debug, Clone)]
pub struct ArduCopterSitl {
    /// The `arducopter` binary (`build/sitl/bin/arducopter`).
    pub bin: PathBuf,
    /// Its default parameters (`Tools/autotest/default_params/copter.parm`).
    pub defaults: PathBuf,
    /// SITL's `--speedup` (simulated seconds per wall second).
    pub speedup: f64,
}

/// How to run the episodes.
#[derive(Debug, Clone)]
pub struct RunConfig {
    /// Model directory for the runtime.
    pub model: PathBuf,
    /// Split.
    pub split: Split,
    /// First route.
    pub first_route: u32,
    /// Episodes (routes `first_route..first_route + episodes`).
    pub episodes: u32,
    /// Time mode.
    pub speed: Speed,
    /// Camera view size, px.
    pub view_size: u32,
    /// Autopilot flavour.
    pub flavour: Flavour,
    /// What flies the actions.
    pub drive: Drive,
    /// Decoder threads of the runtime.
    pub threads: Option<u32>,
    /// Per-episode logs go here (one folder per episode).
    pub log_dir: PathBuf,
    /// Trajectory pictures go here.
    pub plot: Option<PathBuf>,
    /// `aerodpo-hil` binary (for `sitl`).
    pub hil_bin: PathBuf,
    /// `aerodpo-fly` binary.
    pub fly_bin: PathBuf,
    /// Probability of dropping a camera frame.
    pub drop_frames: f64,
    /// Delay before each frame, ms.
    pub frame_delay_ms: u64,
    /// Stall the runtime's policy for this long (wall ms) on decision `stall_at_step`: the
    /// decision blocks while the runtime's bridge, setpoint stream and watchdog keep running.
    pub stall_policy_ms: Option<u64>,
    /// Freeze the whole runtime process for this long (SIGSTOP … SIGCONT, wall ms) once
    /// `stall_at_step` steps are done: nothing of it runs, not even its setpoint stream.
    pub freeze_runtime_ms: Option<u64>,
    /// Step at which the stall or freeze happens.
    pub stall_at_step: u32,
    /// The runtime's decision deadline, ms of simulated time (the runtime runs on the
    /// world's clock in every time mode).
    pub decision_timeout_ms: u64,
    /// The runtime lands when a decision is still running this long after its deadline,
    /// ms of simulated time (0: never).
    pub stall_land_ms: u64,
    /// Kill the runtime process after this many steps.
    pub kill_runtime_at_step: Option<u32>,
    /// Probability of losing a MAVLink message (each way).
    pub mavlink_loss: f64,
    /// Wall-clock bound for one episode.
    pub episode_timeout: Duration,
    /// Seed of the fault generators.
    pub seed: u64,
    /// In lockstep, wall seconds of runtime silence after which the world's time runs at 1×.
    pub lockstep_timeout_s: f64,
    /// Fly a real ArduCopter SITL instead of the world's own flight controller: the world
    /// is its camera ([`crate::camera`]).
    pub arducopter: Option<ArduCopterSitl>,
}

/// One episode's summary.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeRun {
    /// Route index.
    pub route: u32,
    /// The world's result (absent if the endpoint failed).
    pub result: Option<EpisodeResult>,
    /// The runtime's exit status (None: killed by a signal).
    pub runtime_exit: Option<i32>,
    /// Why the runtime's loop ended, from its log.
    pub runtime_end: Option<String>,
    /// The runtime's vehicle error, if the vehicle ended the mission.
    pub runtime_vehicle_error: Option<String>,
    /// How the vehicle ended: armed, mode, pose.
    pub final_state: Option<serde_json::Value>,
    /// Faults and failsafes that happened (world events).
    pub events: Vec<String>,
    /// Harness notes (kills, stalls, timeouts).
    pub notes: Vec<String>,
    /// The episode's log folder.
    pub log_dir: PathBuf,
    /// Wall seconds.
    pub wall_s: f64,
}

/// Latency and timing measurements across the run.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Measurements {
    /// Wall time of the world per simulated step (announcement → done), ms.
    pub world_wall_ms_per_step: Quantiles,
    /// Wall time per step, frame to next frame (world + runtime), ms.
    pub wall_ms_per_step: Quantiles,
    /// Simulated seconds per step.
    pub sim_s_per_step: Quantiles,
    /// Frame published → decision started (runtime), ms.
    pub frame_to_decision_ms: Quantiles,
    /// Setpoint inter-arrival minus the 50 ms period, simulated time, ms.
    pub setpoint_jitter_sim_ms: Quantiles,
    /// Setpoint inter-arrival, wall clock, ms.
    pub setpoint_interval_wall_ms: Quantiles,
    /// Setpoint send-time jitter on the bridge's own clock (send interval − period), ms.
    pub setpoint_send_jitter_ms: Quantiles,
}

/// The whole run.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    /// Metrics, exactly as `aerodpo-sim fly --json` prints them.
    pub report: EvalReport,
    /// Per episode.
    pub episodes: Vec<EpisodeRun>,
    /// Timing.
    pub measurements: Measurements,
    /// Model directory flown.
    pub model: PathBuf,
    /// Time mode.
    pub speed: Speed,
}

/// Why the run could not proceed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A binary is missing.
    #[error("{what} binary {path} not found (build it with `cargo build -p {package}`)")]
    MissingBinary {
        /// Which.
        what: &'static str,
        /// Where it was looked for.
        path: PathBuf,
        /// Its package.
        package: &'static str,
    },
    /// A route could not be built.
    #[error("route {route} of {split}: {what}")]
    Route {
        /// Split.
        split: Split,
        /// Route.
        route: u32,
        /// Why.
        what: String,
    },
    /// A file could not be written or a process started.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// No episode produced a result.
    #[error("no episode produced a result (see the logs in {0})")]
    NoResults(PathBuf),
}

pub(crate) fn io_err(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> RunError {
    let what = what.into();
    move |source| RunError::Io { what, source }
}

/// A child process killed (and reaped) when dropped.
pub(crate) struct Reaped {
    pub(crate) child: Option<Child>,
}

impl Reaped {
    pub(crate) fn pid(&self) -> Option<i32> {
        self.child.as_ref().map(|c| c.id() as i32)
    }
    pub(crate) fn try_wait(&mut self) -> Option<std::process::ExitStatus> {
        self.child.as_mut().and_then(|c| c.try_wait().ok().flatten())
    }
    pub(crate) fn wait_timeout(&mut self, d: Duration) -> Option<std::process::ExitStatus> {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.try_wait() {
                return Some(s);
            }
            if t0.elapsed() >= d {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    pub(crate) fn kill(&mut self) -> Option<std::process::ExitStatus> {
        let c = self.child.as_mut()?;
        // SIGCONT first: a stopped process cannot die of SIGKILL until it runs... it can,
        // but be explicit so no stopped child is ever left behind.
        signal(c.id() as i32, libc::SIGCONT);
        let _ = c.kill();
        c.wait().ok()
    }
}

impl Drop for Reaped {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            if c.try_wait().ok().flatten().is_none() {
                signal(c.id() as i32, libc::SIGCONT);
                let _ = c.kill();
            }
            let _ = c.wait();
        }
    }
}

pub(crate) fn signal(pid: i32, sig: i32) {
    // SAFETY: plain kill(2) on a child we spawned and have not reaped yet.
    unsafe {
        libc::kill(pid, sig);
    }
}

pub(crate) fn free_udp_port() -> Result<u16, RunError> {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").map_err(io_err("picking a loopback port"))?;
    Ok(s.local_addr().map_err(io_err("picking a loopback port"))?.port())
}

fn toml_str(s: &str) -> String {
    serde_json::to_string(s).unwrap_or_else(|_| "\"\"".into())
}

/// The world's own wall-clock limit inside an episode's: 10 s (or a quarter) earlier.
pub(crate) fn world_wall_limit(episode: Duration) -> Duration {
    episode.saturating_sub(Duration::from_secs(10)).max(episode * 3 / 4)
}

/// The fly.toml for one episode.
#[allow(clippy::too_many_arguments)]
pub(crate) fn fly_toml(
    model: &Path,
    threads: Option<u32>,
    service: &str,
    view: u32,
    address: &str,
    flavour: Flavour,
    target: [f32; 3],
    description: &str,
    decision_ms: u64,
    stall_land_ms: u64,
) -> String {
    let threads = threads.map(|t| format!("threads = {t}\nthreads_batch = {t}\n")).unwrap_or_default();
    let ap = match flavour {
        Flavour::Px4 => "px4",
        Flavour::Ardupilot => "ardupilot",
    };
    // Every timeout on the world's clock: in lockstep simulated time stands still while a
    // decision runs (a slow machine never makes one late); at N× the deadline is N times
    // shorter in wall time, as it must be for the flight to mean what it would at 1×.
    let frame_ms = 1_000;
    format!(
        "[model]\ndir = {}\n{threads}decode = \"fast\"\n\n[camera]\nservice = {}\nview_size = {view}\ndepth = false\n\n\
         [mavlink]\naddress = {}\nautopilot = \"{ap}\"\nsetpoint_hz = 20.0\n\n\
         [mission]\ntarget_ned = [{}, {}, {}]\ndescription = {}\n\n\
         [limits]\nclock = \"flight_controller\"\ndecision_timeout_ms = {decision_ms}\nstall_land_ms = {stall_land_ms}\n\
         frame_timeout_ms = {frame_ms}\nmax_missed_frames = 10\n\
         settle_timeout_ms = 30000\nmax_steps = 200\nmax_altitude_m = 1000.0\ngeofence_radius_m = 5000.0\n",
        toml_str(&model.display().to_string()),
        toml_str(service),
        toml_str(address),
        target[0],
        target[1],
        target[2],
        toml_str(description),
    )
}

#[derive(Default)]
pub(crate) struct Samples {
    world: Vec<f64>,
    wall: Vec<f64>,
    sim: Vec<f64>,
    f2d: Vec<f64>,
    jit: Vec<f64>,
    intv: Vec<f64>,
    send_jit: Vec<f64>,
    pub(crate) last_trajectory: Option<Vec<aerodpo_core::Pose>>,
}

impl Samples {
    pub(crate) fn finish(&self) -> Measurements {
        Measurements {
            world_wall_ms_per_step: Quantiles::of(&self.world),
            wall_ms_per_step: Quantiles::of(&self.wall),
            sim_s_per_step: Quantiles::of(&self.sim),
            frame_to_decision_ms: Quantiles::of(&self.f2d),
            setpoint_jitter_sim_ms: Quantiles::of(&self.jit),
            setpoint_interval_wall_ms: Quantiles::of(&self.intv),
            setpoint_send_jitter_ms: Quantiles::of(&self.send_jit),
        }
    }
}

fn nums(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().map(|a| a.iter().filter_map(|x| x.as_f64()).collect()).unwrap_or_default()
}

/// Reads the world's record and the runtime's log of one episode into its summary and the
/// run's samples.
pub(crate) fn collect(
    dir: &Path,
    route_id: u32,
    fly_status: Option<std::process::ExitStatus>,
    mut notes: Vec<String>,
    t0: Instant,
    m: &mut Samples,
) -> EpisodeRun {
    let world: Option<serde_json::Value> =
        std::fs::read(dir.join("world.json")).ok().and_then(|b| serde_json::from_slice(&b).ok());
    let rt: Option<serde_json::Value> =
        std::fs::read(dir.join("runtime.json")).ok().and_then(|b| serde_json::from_slice(&b).ok());
    let result = world.as_ref().and_then(|w| serde_json::from_value::<EpisodeResult>(w["result"].clone()).ok());
    m.last_trajectory =
        world.as_ref().and_then(|w| serde_json::from_value::<Vec<aerodpo_core::Pose>>(w["trajectory"].clone()).ok());
    if let Some(w) = &world {
        let sm = &w["samples"];
        m.world.extend(nums(&sm["step_world_wall_ms"]));
        m.wall.extend(nums(&sm["step_wall_ms"]));
        m.sim.extend(nums(&sm["step_sim_s"]));
        m.jit.extend(nums(&sm["setpoint_jitter_sim_ms"]));
        m.intv.extend(nums(&sm["setpoint_interval_wall_ms"]));
    }
    if let Some(r) = &rt {
        m.f2d.extend(nums(&r["frame_to_decision_ms"]));
        let times = nums(&r["setpoint_send_times_s"]);
        m.send_jit.extend(times.windows(2).map(|w| (w[1] - w[0]) * 1e3 - 50.0));
    }
    let events = world
        .as_ref()
        .and_then(|w| w["events"].as_array().cloned())
        .unwrap_or_default()
        .iter()
        .filter_map(|e| e["what"].as_str().map(|s| format!("t={:.2}s {s}", e["t_s"].as_f64().unwrap_or(0.0))))
        .collect();
    if world.is_none() {
        notes.push("the world wrote no record (see sitl.log)".into());
    }
    EpisodeRun {
        route: route_id,
        result,
        runtime_exit: fly_status.and_then(|s| s.code()),
        runtime_end: rt.as_ref().and_then(|r| r["log"]["end"].as_str().map(String::from)),
        runtime_vehicle_error: rt.as_ref().and_then(|r| r["vehicle_error"].as_str().map(String::from)),
        final_state: world.as_ref().map(|w| w["final_state"].clone()),
        events,
        notes,
        log_dir: dir.to_path_buf(),
        wall_s: t0.elapsed().as_secs_f64(),
    }
}
