//! `aerodpo-hil sitl`: one route of the world behind a MAVLink endpoint with PX4-like
//! (or ArduPilot-Copter-like) semantics, and its camera over iceoryx2.
//!
//! Why one file of ~1 600 lines: the endpoint's flight-controller state machine, its
//! MAVLink I/O and its pacing are still one struct; splitting the state machine out as a
//! pure, socket-free type is planned work (the "one inference layer" issue's item 5).
//!
//! * **Link.** HEARTBEAT with `custom_mode` (PX4 main/sub modes, ArduPilot plain numbers),
//!   COMMAND_LONG for modes, arming, take-off, message intervals; SET_POSITION_TARGET_LOCAL_NED
//!   in LOCAL_NED and BODY_NED honouring `type_mask` (other frames are dropped, as PX4 does);
//!   LOCAL_POSITION_NED and ATTITUDE every 20 ms of simulated time (50 Hz), SYSTEM_TIME and
//!   HEARTBEAT at 1 Hz, all stamped with simulated `time_boot_ms`.
//! * **PX4 rules.** OFFBOARD is accepted only after > 1 s of > 2 Hz setpoints; in OFFBOARD,
//!   1 s without a setpoint is offboard loss: hold (AUTO.LOITER), then land after
//!   [`SitlConfig::loss_land_s`]. **ArduPilot rules** (ArduCopter `mode_guided.cpp`,
//!   `GCS_Mavlink.cpp`): GUIDED needs no stream and has no companion-loss failsafe;
//!   frames LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED are accepted, any
//!   other frame stops guided control (hold); `GUID_TIMEOUT` (3 s) without a new target
//!   zeroes a velocity target and stops a yaw rate, while a position target is held
//!   (ArduPilot applies the timeout to velocity, acceleration, angle and rate targets only).
//!   Modes as ArduCopter has them: BRAKE (17) holds without pilot input (`mode_brake.cpp`);
//!   LOITER (5) takes its climb rate from the throttle stick (`mode_loiter.cpp`,
//!   `Copter::get_pilot_desired_climb_rate()`: `THR_DZ` 100 around mid-stick, `PILOT_SPEED_DN`
//!   2.5 m/s), and the stick is [`SitlConfig::rc_throttle_us`] — 1000 µs by default, as SITL
//!   feeds it (`AP_RCProtocol_UDP::set_default_pwm_input_values()`) — so LOITER sinks to the
//!   surface and reports `SIM Hit ground at … m/s` (a policy flight cannot go on under it).
//!   Home is the local origin (on the ground under the map origin) and HOME_POSITION says so;
//!   the EKF origin is the world's fixed one, and `SET_GPS_GLOBAL_ORIGIN` is ignored without
//!   an answer (`GCS_MAVLINK::set_ekf_origin()` refuses once an origin exists). Until
//!   [`SitlConfig::position_after_s`] the EKF has no position estimate (EKF_STATUS_REPORT,
//!   SYS_STATUS pre-arm health, a "PreArm: Need Position Estimate" text) and arming is
//!   refused with FAILED, its "Arm: …" reason following the ACK as ArduPilot queues it.
//! * **Landing.** LAND (commanded, or a failsafe's) descends at the stack's default rates —
//!   PX4 `MPC_Z_V_AUTO_DN` 1.5 m/s above `MPC_LAND_ALT1` (10 m), blending to
//!   `MPC_LAND_SPEED` 0.7 m/s at `MPC_LAND_ALT2` (5 m); ArduPilot `WPNAV_SPEED_DN` 1.5 m/s
//!   above `LAND_ALT_LOW` (10 m), then `LAND_SPEED` 0.5 m/s — to the surface under the
//!   vehicle (ground or roof), reports the touchdown, and disarms after the land detector's
//!   delay (PX4 `COM_DISARM_LAND` 2 s, ArduPilot 1 s), all in simulated time. The descent
//!   comes after the episode's last step: the episode's result and trajectory are untouched.
//! * **Steps.** The world steps on announced primitives
//!   ([`aerodpo_runtime::bridge_sink::ANNOUNCE_COMMAND`]): the announcement starts one action
//!   of the episode (`begin_action`), which runs to completion under
//!   [`Drive::Tracker`] (the sim's own primitive tracker: bit-identical to in-process
//!   `Episode::step`) or [`Drive::Setpoints`] (the MAVLink setpoints as flown by a real
//!   autopilot), and is answered `ACCEPTED` when finished. A LAND mode request during an
//!   episode is the stop decision. A collision is reported by STATUSTEXT and disarms.
//! * **Time.** [`Speed::Factor`] paces simulated time at N × the wall clock;
//!   [`Speed::Lockstep`] advances it only while the runtime keeps up — never more than
//!   [`LOCKSTEP_WINDOW_MS`] past the bridge clock stamped on the last setpoint, and not at all
//!   while a frame waits for its decision — so a decision costs no simulated time and the
//!   runtime's simulated-time deadline cannot fire by thinking alone. The stall guard is the
//!   world's, on the wall clock: when a frame stays unanswered (no announced primitive, no
//!   LAND) for `lockstep_timeout`, or the runtime sends nothing at all for that long, the
//!   lockstep is *released* — time runs at 1× — until the runtime answers; every
//!   simulated-time timer (the runtime's decision deadline and stall landing, its bridge's
//!   failsafes, PX4's offboard loss) then acts as it would on a vehicle. Each release and
//!   resumption is an event of the record.
//! * **Camera.** Mosaics (+ depth) rendered straight into loaned iceoryx2 samples: one per
//!   step in lockstep (re-sent while unanswered), at `camera_hz` of simulated time otherwise.

use crate::faults::Faults;
use aerodpo_bridge::dialect as mav;
use aerodpo_core::{ActionBins, Decision, FrameLayout, MotionPrimitive, Ned, Pose};
use aerodpo_runtime::bridge_sink::ANNOUNCE_COMMAND;
use aerodpo_runtime::IceoryxFramePublisher;
use aerodpo_sim::{Catalog, EndReason, Episode, EpisodeResult, PrimitiveTracker, Setpoint, Split, Status};
use mavlink::{Connectable, MavConnection, MavHeader};
use serde::Serialize;
use std::collections::VecDeque;
use std::net::UdpSocket;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Simulated time per physics sub-step, ms (the world's 50 Hz).
pub const SUBSTEP_MS: u64 = 20;
/// In lockstep, simulated time may run this far past the last setpoint received, ms.
pub const LOCKSTEP_WINDOW_MS: u64 = 100;
/// PX4 `COM_OF_LOSS_T`: offboard loss after this long without a setpoint, ms.
pub const OFFBOARD_LOSS_MS: u64 = 1000;
/// ArduPilot `GUID_TIMEOUT`, ms.
pub const GUID_TIMEOUT_MS: u64 = 3000;
/// Descent rate of LAND above the slow-down height (PX4 `MPC_Z_V_AUTO_DN`, ArduPilot `WPNAV_SPEED_DN`), m/s.
pub const LAND_FAST_MPS: f32 = 1.5;
/// Height above the surface where LAND slows down (PX4 `MPC_LAND_ALT1`, ArduPilot `LAND_ALT_LOW`), m.
pub const LAND_SLOW_ALT_M: f32 = 10.0;
/// PX4 `MPC_LAND_ALT2`: below it PX4 descends at `MPC_LAND_SPEED`, m.
pub const PX4_LAND_ALT2_M: f32 = 5.0;
/// PX4 `MPC_LAND_SPEED`, m/s.
pub const PX4_LAND_SPEED_MPS: f32 = 0.7;
/// ArduPilot `LAND_SPEED`, m/s.
pub const ARDUPILOT_LAND_SPEED_MPS: f32 = 0.5;

/// LAND's descent rate at `agl_m` above the surface, m/s (the stack's default parameters).
pub fn land_rate_mps(flavour: Flavour, agl_m: f32) -> f32 {
    match flavour {
        Flavour::Px4 if agl_m >= LAND_SLOW_ALT_M => LAND_FAST_MPS,
        Flavour::Px4 if agl_m <= PX4_LAND_ALT2_M => PX4_LAND_SPEED_MPS,
        Flavour::Px4 => {
            let k = (agl_m - PX4_LAND_ALT2_M) / (LAND_SLOW_ALT_M - PX4_LAND_ALT2_M);
            PX4_LAND_SPEED_MPS + k * (LAND_FAST_MPS - PX4_LAND_SPEED_MPS)
        }
        Flavour::Ardupilot if agl_m >= LAND_SLOW_ALT_M => LAND_FAST_MPS,
        Flavour::Ardupilot => ARDUPILOT_LAND_SPEED_MPS,
    }
}

/// Simulated time from touchdown to disarm (PX4 `COM_DISARM_LAND`; ArduPilot's land detector), ms.
pub fn disarm_after_touchdown_ms(flavour: Flavour) -> u64 {
    match flavour {
        Flavour::Px4 => 2000,
        Flavour::Ardupilot => 1000,
    }
}
/// Our MAVLink system and component id (an autopilot).
pub const SYSTEM_ID: u8 = 1;
/// Our component id.
pub const COMPONENT_ID: u8 = 1;

/// How fast simulated time runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Speed {
    /// N × the wall clock (1 = real time).
    Factor(f64),
    /// As fast as the runtime answers: the world waits for each decision.
    Lockstep,
}

impl std::str::FromStr for Speed {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "max" || s == "lockstep" {
            return Ok(Speed::Lockstep);
        }
        let f: f64 =
            s.trim_end_matches('x').parse().map_err(|_| format!("{s:?} is not `max` or a factor like 1 or 4"))?;
        if !(f.is_finite() && f > 0.0 && f <= 1000.0) {
            return Err(format!("speed factor {f} is outside (0, 1000]"));
        }
        Ok(Speed::Factor(f))
    }
}

/// Which autopilot the endpoint imitates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Flavour {
    /// PX4 (OFFBOARD).
    Px4,
    /// ArduPilot Copter (GUIDED).
    Ardupilot,
}

/// What moves the vehicle during an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Drive {
    /// The world's own primitive tracker for the announced primitive (exactly `Episode::step`).
    Tracker,
    /// The MAVLink setpoints received, as an autopilot flies them.
    Setpoints,
}

/// Everything the endpoint needs.
#[derive(Debug, Clone)]
pub struct SitlConfig {
    /// Route split.
    pub split: Split,
    /// Route index.
    pub route: u32,
    /// Where the runtime listens (`127.0.0.1:PORT`); we send there (udpout).
    pub peer: String,
    /// Autopilot flavour.
    pub flavour: Flavour,
    /// Time mode.
    pub speed: Speed,
    /// What flies the actions.
    pub drive: Drive,
    /// Camera view size, px.
    pub view_size: u32,
    /// Whether frames carry depth.
    pub depth: bool,
    /// iceoryx2 camera service.
    pub camera_service: String,
    /// Camera rate in simulated time (non-lockstep), Hz.
    pub camera_hz: f64,
    /// In lockstep, wall time without any message from the runtime after which time runs at 1×.
    pub lockstep_timeout: Duration,
    /// After an offboard-loss hold, land after this long, s.
    pub loss_land_s: f64,
    /// Wall time after which the endpoint gives up, whatever happens.
    pub wall_limit: Duration,
    /// Faults to inject.
    pub faults: Faults,
    /// Where to write the episode record (JSON, atomically).
    pub result: Option<PathBuf>,
    /// Print one JSON line per finished step on stdout (for the orchestrator).
    pub progress: bool,
    /// ArduPilot flavour: the RC throttle stick, µs (SITL's default 1000: LOITER sinks).
    pub rc_throttle_us: f32,
    /// Simulated seconds from boot until the EKF has a position estimate (arming is refused
    /// before), s.
    pub position_after_s: f64,
}

/// ArduCopter `THR_DZ`: the throttle dead zone around mid-stick, in control units (0–1000).
pub const THR_DZ: f32 = 100.0;
/// ArduCopter `PILOT_SPEED_UP` / `PILOT_SPEED_DN` (0 = up's), m/s.
pub const PILOT_SPEED_MPS: f32 = 2.5;
/// The world's EKF origin (it has no geodesy): ArduPilot's SITL home, CMAC.
pub const EKF_ORIGIN: (i32, i32, i32) = (-353_632_621, 1_491_652_374, 584_090);

/// `Copter::get_pilot_desired_climb_rate()`: the climb rate the throttle stick asks for, m/s up.
pub fn pilot_climb_rate_mps(throttle_us: f32) -> f32 {
    let control = (throttle_us - 1000.0).clamp(0.0, 1000.0);
    let (bottom, top) = (500.0 - THR_DZ, 500.0 + THR_DZ);
    if control < bottom {
        PILOT_SPEED_MPS * (control - bottom) / bottom
    } else if control > top {
        PILOT_SPEED_MPS * (control - top) / (1000.0 - top)
    } else {
        0.0
    }
}

/// Why the endpoint could not run.
#[derive(Debug, thiserror::Error)]
pub enum SitlError {
    /// The route does not exist.
    #[error("route {route} of {split}: {what}")]
    Route {
        /// Split.
        split: Split,
        /// Route.
        route: u32,
        /// Why.
        what: String,
    },
    /// The UDP socket could not be set up.
    #[error("MAVLink endpoint towards {peer}: {source}")]
    Link {
        /// The peer.
        peer: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The camera service failed.
    #[error("camera: {0}")]
    Camera(String),
    /// The record could not be written.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// One thing that happened, for the record.
#[derive(Debug, Clone, Serialize)]
pub struct Event {
    /// Simulated time, s.
    pub t_s: f64,
    /// Step of the episode.
    pub step: u32,
    /// What.
    pub what: String,
}

/// Quantiles of a sample.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Quantiles {
    /// Samples.
    pub n: usize,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

impl Quantiles {
    /// Quantiles of `v` (any order).
    pub fn of(v: &[f64]) -> Quantiles {
        if v.is_empty() {
            return Quantiles::default();
        }
        let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        if s.is_empty() {
            return Quantiles::default();
        }
        s.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| s[((s.len() - 1) as f64 * p).round() as usize];
        Quantiles {
            n: s.len(),
            mean: s.iter().sum::<f64>() / s.len() as f64,
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            max: s[s.len() - 1],
        }
    }
}

/// Measurements of one run of the endpoint.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SitlStats {
    /// Frames published.
    pub frames_sent: u64,
    /// Frames dropped by fault injection.
    pub frames_dropped: u64,
    /// Setpoints received (accepted frames and masks).
    pub setpoints: u64,
    /// Setpoints ignored (unsupported frame or mask).
    pub setpoints_ignored: u64,
    /// MAVLink messages dropped by fault injection (both ways).
    pub mavlink_dropped: u64,
    /// Announced primitives whose start differed from the vehicle's pose (should be 0).
    pub start_mismatches: u64,
    /// Announced primitives that no decision reproduces exactly (should be 0).
    pub unmatched_primitives: u64,
    /// Wall time per step from announcement to completion (the world's share), ms.
    pub step_world_wall_ms: Quantiles,
    /// Wall time from one step's end to the next (decision + action: runtime + world), ms.
    pub step_wall_ms: Quantiles,
    /// Simulated time per step, s.
    pub step_sim_s: Quantiles,
    /// Setpoint inter-arrival in simulated time minus the nominal period, ms (jitter).
    pub setpoint_jitter_sim_ms: Quantiles,
    /// Setpoint inter-arrival on the wall clock, ms.
    pub setpoint_interval_wall_ms: Quantiles,
    /// Times the lockstep was released (time ran at 1×: the runtime silent, or a frame
    /// unanswered, for `lockstep_timeout` of wall time).
    pub lockstep_releases: u64,
    /// Touchdowns faster than 1 m/s (LOITER with the stick low): `SIM Hit ground`.
    pub hard_touchdowns: u64,
    /// Simulated seconds at the end.
    pub sim_time_s: f64,
    /// Wall seconds of the whole run.
    pub wall_time_s: f64,
}

/// What the endpoint writes at the end.
#[derive(Debug, Clone, Serialize)]
pub struct SitlRecord {
    /// The TravelUAV result of the episode.
    pub result: EpisodeResult,
    /// Poses at the start and after every step.
    pub trajectory: Vec<Pose>,
    /// Mode, arming, failsafe and fault events.
    pub events: Vec<Event>,
    /// Measurements.
    pub stats: SitlStats,
    /// Whether the vehicle ended disarmed, holding or landing, and where.
    pub final_state: FinalState,
    /// Where and when a LAND reached the surface (absent: no landing, or not finished).
    pub touchdown: Option<Touchdown>,
    /// The raw samples behind the quantiles in `stats` (so runs can be pooled).
    pub samples: Samples,
}

/// Raw per-step and per-setpoint samples.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Samples {
    /// See [`SitlStats::step_world_wall_ms`].
    pub step_world_wall_ms: Vec<f64>,
    /// See [`SitlStats::step_wall_ms`].
    pub step_wall_ms: Vec<f64>,
    /// See [`SitlStats::step_sim_s`].
    pub step_sim_s: Vec<f64>,
    /// See [`SitlStats::setpoint_jitter_sim_ms`].
    pub setpoint_jitter_sim_ms: Vec<f64>,
    /// See [`SitlStats::setpoint_interval_wall_ms`].
    pub setpoint_interval_wall_ms: Vec<f64>,
}

/// A LAND that reached the surface.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Touchdown {
    /// Simulated time of the touchdown, s.
    pub t_s: f64,
    /// Simulated seconds from the start of the descent.
    pub descent_s: f64,
    /// Height the descent started from, above the surface, m.
    pub from_agl_m: f32,
    /// Where (NED; `down` = −surface height).
    pub position: Ned,
    /// Height of the surface landed on (0 = open ground, else a roof), m.
    pub surface_m: f32,
}

/// A LAND in progress: the vehicle's pose from its start on (the episode's own pose stays
/// where its last step left it).
#[derive(Debug, Clone, Copy)]
struct Landing {
    pose: Pose,
    since_ms: u64,
    from_agl_m: f32,
    rate_mps: f32,
    touchdown_ms: Option<u64>,
    /// LOITER's stick-driven descent at this rate, not LAND's schedule.
    stick_mps: Option<f32>,
}

/// The vehicle at the end.
#[derive(Debug, Clone, Serialize)]
pub struct FinalState {
    /// Armed.
    pub armed: bool,
    /// Mode label.
    pub mode: String,
    /// Pose.
    pub pose: Pose,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// On the pad, not in external control (PX4 POSCTL, ArduPilot STABILIZE).
    Manual,
    /// OFFBOARD / GUIDED.
    External,
    /// AUTO.LOITER / BRAKE: holds without pilot input.
    Hold,
    /// ArduPilot LOITER: climb rate from the throttle stick.
    Loiter,
    /// AUTO.LAND / LAND.
    Land,
}

impl Mode {
    fn custom_mode(self, f: Flavour) -> u32 {
        let px4 = |main: u32, sub: u32| (main << 16) | (sub << 24);
        match (f, self) {
            (Flavour::Px4, Mode::Manual) => px4(3, 0),
            (Flavour::Px4, Mode::External) => px4(6, 0),
            (Flavour::Px4, Mode::Hold) => px4(4, 3),
            (Flavour::Px4, Mode::Land) => px4(4, 6),
            // Never entered on PX4 (no such mode); reported as AUTO.LOITER if it were.
            (Flavour::Px4, Mode::Loiter) => px4(4, 3),
            (Flavour::Ardupilot, Mode::Manual) => 0,
            (Flavour::Ardupilot, Mode::External) => 4,
            (Flavour::Ardupilot, Mode::Hold) => 17,
            (Flavour::Ardupilot, Mode::Loiter) => 5,
            (Flavour::Ardupilot, Mode::Land) => 9,
        }
    }
    fn label(self, f: Flavour) -> &'static str {
        match (f, self) {
            (Flavour::Px4, Mode::Manual) => "POSCTL",
            (Flavour::Px4, Mode::External) => "OFFBOARD",
            (Flavour::Px4, Mode::Hold) => "AUTO.LOITER",
            (Flavour::Px4, Mode::Land) => "AUTO.LAND",
            (Flavour::Px4, Mode::Loiter) => "AUTO.LOITER",
            (Flavour::Ardupilot, Mode::Manual) => "STABILIZE",
            (Flavour::Ardupilot, Mode::External) => "GUIDED",
            (Flavour::Ardupilot, Mode::Hold) => "BRAKE",
            (Flavour::Ardupilot, Mode::Loiter) => "LOITER",
            (Flavour::Ardupilot, Mode::Land) => "LAND",
        }
    }
    /// The mode a DO_SET_MODE (param2, param3) asks for.
    fn requested(f: Flavour, p2: f32, p3: f32) -> Option<Mode> {
        let (main, sub) = (p2 as u32, p3 as u32);
        match f {
            Flavour::Px4 => match (main, sub) {
                (6, _) => Some(Mode::External),
                (4, 3) => Some(Mode::Hold),
                (4, 6) => Some(Mode::Land),
                (3, _) | (2, _) => Some(Mode::Manual),
                _ => None,
            },
            Flavour::Ardupilot => match main {
                4 => Some(Mode::External),
                17 => Some(Mode::Hold),
                5 => Some(Mode::Loiter),
                9 => Some(Mode::Land),
                0 | 2 => Some(Mode::Manual),
                _ => None,
            },
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Before the first frame: arming, mode, take-off.
    Preflight,
    /// A frame is out; the world waits for the decision.
    Await,
    /// An action runs.
    Acting,
    /// The episode is over.
    Ended,
}

struct Action {
    tracker: PrimitiveTracker,
    primitive: MotionPrimitive,
    substeps: u32,
    params: [f32; 7],
    wall_start: Instant,
    sim_start_ms: u64,
}

/// The endpoint.
struct Sitl<'a> {
    cfg: &'a SitlConfig,
    ep: Episode,
    conn: mavlink::Connection<mav::MavMessage>,
    header: MavHeader,
    camera: IceoryxFramePublisher,
    now_ms: u64,
    boot_offset_ms: u32,
    armed: bool,
    mode: Mode,
    phase: Phase,
    action: Option<Action>,
    last_sp: Option<(u64, Setpoint, bool)>,
    sp_times: VecDeque<u64>,
    sp_prev_sim: Option<u64>,
    sp_prev_wall: Option<Instant>,
    ever_sp: bool,
    answered_last: bool,
    sp_offset_ms: Option<i64>,
    sp_stamp_sim_ms: u64,
    last_rx_wall: Instant,
    any_rx: bool,
    loss_hold_since: Option<u64>,
    landing: Option<Landing>,
    touchdown: Option<Touchdown>,
    await_since_wall: Option<Instant>,
    released: bool,
    last_hb_ms: Option<u64>,
    last_frozen_tx: Instant,
    last_frame_wall: Instant,
    last_frame_sim: u64,
    step_end_wall: Option<Instant>,
    events: Vec<Event>,
    stats: SitlStats,
    step_world_ms: Vec<f64>,
    step_wall_ms: Vec<f64>,
    step_sim_s: Vec<f64>,
    jitter_ms: Vec<f64>,
    interval_wall_ms: Vec<f64>,
    faults: Faults,
    ended_at_wall: Option<Instant>,
    /// A STATUSTEXT queued to follow an ACK: (due, simulated ms).
    pending_text: Option<(u64, &'static str)>,
    last_prearm_text_ms: Option<u64>,
}

fn unix_ns() -> u64 {
    // The frame stamp is for latency measurement only; the world never reads it.
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// What ArduCopter flies once `GUID_TIMEOUT` passed without a new target: `sp` is the
/// setpoint as it would be flown now, `last` the last one received (`rate`: its yaw was a rate).
fn guided_timeout(sp: Setpoint, last: Setpoint, rate: bool) -> Setpoint {
    match last.position {
        // Velocity control: zero velocity, heading held.
        None => Setpoint::HOLD,
        // Position (+ velocity) control: the position is held, the velocity feed-forward
        // zeroed, a yaw rate stopped (heading held).
        Some(p) => Setpoint { position: Some(p), velocity: None, yaw_rad: if rate { None } else { sp.yaw_rad } },
    }
}

/// The decision whose primitive from `pose` is exactly `target` (heading and position), if any.
pub fn decision_for(pose: Pose, target_pos: Ned, target_yaw: f32) -> Option<Decision> {
    let prim = |f: u8, d: u8, y: u8| {
        ActionBins::new(f, d, y).ok().map(|b| MotionPrimitive::new(pose, &Decision::new(b).action()))
    };
    let y = (0..=98u8).find(|&y| prim(0, 49, y).is_some_and(|m| m.target_yaw_rad.to_bits() == target_yaw.to_bits()))?;
    let d = (0..=98u8)
        .find(|&d| prim(0, d, y).is_some_and(|m| m.target_position.down.to_bits() == target_pos.down.to_bits()))?;
    let f = (0..=98u8).find(|&f| {
        prim(f, d, y).is_some_and(|m| {
            m.target_position.north.to_bits() == target_pos.north.to_bits()
                && m.target_position.east.to_bits() == target_pos.east.to_bits()
        })
    })?;
    let dec = Decision::new(ActionBins::new(f, d, y).ok()?);
    // `00 49 49` is the stop; a primitive never announces a stop.
    (!dec.is_stop()).then_some(dec)
}

/// Runs one episode behind the endpoint until it has ended and the runtime went quiet
/// (or `stop` is set, or the wall limit passes). Returns the record (also written to
/// `cfg.result`).
pub fn run_sitl(cfg: &SitlConfig, stop: &AtomicBool) -> Result<SitlRecord, SitlError> {
    let catalog = Catalog::new();
    let route = catalog.route(cfg.split, cfg.route).map_err(|e| SitlError::Route {
        split: cfg.split,
        route: cfg.route,
        what: e.to_string(),
    })?;
    let ep = Episode::new(catalog.world(route.map), route);
    let link_err = |source| SitlError::Link { peer: cfg.peer.clone(), source };
    let sock = UdpSocket::bind("127.0.0.1:0").map_err(link_err)?;
    sock.connect(&cfg.peer).map_err(link_err)?;
    sock.set_read_timeout(Some(Duration::from_millis(1))).map_err(link_err)?;
    let conn = mavlink::UdpConfig::from_socket(sock, mavlink::UdpMode::Udpout)
        .and_then(|c| c.connect::<mav::MavMessage>())
        .map_err(link_err)?;
    let layout = FrameLayout::mosaic(cfg.view_size, cfg.depth).map_err(|e| SitlError::Camera(e.to_string()))?;
    let camera =
        IceoryxFramePublisher::open(&cfg.camera_service, layout).map_err(|e| SitlError::Camera(e.to_string()))?;
    let now = Instant::now();
    let mut s = Sitl {
        cfg,
        ep,
        conn,
        header: MavHeader { system_id: SYSTEM_ID.into(), component_id: COMPONENT_ID, sequence: 0 },
        camera,
        now_ms: 0,
        // A nonzero boot time, as a real autopilot has when the companion connects.
        boot_offset_ms: 10_000,
        armed: false,
        mode: Mode::Manual,
        phase: Phase::Preflight,
        action: None,
        last_sp: None,
        sp_times: VecDeque::new(),
        sp_prev_sim: None,
        sp_prev_wall: None,
        ever_sp: false,
        answered_last: false,
        sp_offset_ms: None,
        sp_stamp_sim_ms: 0,
        last_rx_wall: now,
        any_rx: false,
        loss_hold_since: None,
        landing: None,
        touchdown: None,
        await_since_wall: None,
        released: false,
        last_hb_ms: None,
        last_frozen_tx: now - Duration::from_secs(1),
        last_frame_wall: now,
        last_frame_sim: 0,
        step_end_wall: None,
        events: Vec::new(),
        stats: SitlStats::default(),
        step_world_ms: Vec::new(),
        step_wall_ms: Vec::new(),
        step_sim_s: Vec::new(),
        jitter_ms: Vec::new(),
        interval_wall_ms: Vec::new(),
        faults: cfg.faults.clone(),
        ended_at_wall: None,
        pending_text: None,
        last_prearm_text_ms: None,
    };
    let start = Instant::now();
    let mut wall_anchor = (Instant::now(), 0u64);
    let mut last_tick_wall = Instant::now();
    // Wall time and simulated time when the lockstep was last released or resumed (1× pacing).
    let mut released_anchor = (Instant::now(), 0u64);
    loop {
        if stop.load(Ordering::Relaxed) || start.elapsed() > cfg.wall_limit {
            if start.elapsed() > cfg.wall_limit {
                s.event("wall-clock limit reached: endpoint stops".into());
            }
            // Whatever stopped us, the vehicle does not stay under external control.
            if s.armed && s.mode == Mode::External {
                s.status_text(mav::MavSeverity::MAV_SEVERITY_WARNING, "Endpoint stopping: landing");
                s.set_mode(Mode::Land, "endpoint stopping");
            }
            break;
        }
        s.receive();
        // Done: the episode ended, the autopilot's own flight is over (a failsafe hold has
        // landed, the landing touched down and disarmed) and the runtime has gone quiet.
        if s.phase == Phase::Ended {
            let quiet = s.last_rx_wall.elapsed() > Duration::from_millis(1500);
            // The autopilot still flying on its own: a landing, or a failsafe hold that lands.
            let autopilot_busy = s.armed
                && (s.mode == Mode::Land
                    || (s.mode == Mode::Loiter && s.landing.is_some())
                    || (s.mode == Mode::Hold && s.loss_hold_since.is_some()));
            let since = s.ended_at_wall.get_or_insert_with(Instant::now).elapsed();
            if (!autopilot_busy && quiet && since > Duration::from_millis(300)) || since > Duration::from_secs(300) {
                break;
            }
        }
        // The lockstep's stall guard (wall clock): a silent runtime, or a frame unanswered.
        match (s.phase, s.await_since_wall) {
            (Phase::Await, None) => s.await_since_wall = Some(Instant::now()),
            (Phase::Await, Some(_)) => {}
            _ => s.await_since_wall = None,
        }
        let silent = s.any_rx && s.last_rx_wall.elapsed() > cfg.lockstep_timeout;
        let unanswered = s.await_since_wall.is_some_and(|t| t.elapsed() > cfg.lockstep_timeout);
        // Released while waiting for a decision, it stays released until the decision comes
        // (the runtime's heartbeats and setpoints resuming with time are not an answer).
        let release = silent || unanswered || (s.released && s.phase == Phase::Await);
        if cfg.speed == Speed::Lockstep && release != s.released && s.phase != Phase::Ended {
            s.released = release;
            released_anchor = (Instant::now(), s.now_ms);
            if release {
                s.stats.lockstep_releases += 1;
                let why = if unanswered { "no decision on the frame" } else { "nothing from the runtime" };
                s.event(format!(
                    "lockstep released: {why} for {:.1} s of wall time; simulated time runs at 1x",
                    cfg.lockstep_timeout.as_secs_f64()
                ));
            } else {
                s.event("lockstep resumed: the runtime answered".into());
            }
        }
        let advance = match cfg.speed {
            Speed::Factor(f) => {
                if s.phase == Phase::Await && s.now_ms == 0 {
                    wall_anchor = (Instant::now(), s.now_ms);
                }
                let target = wall_anchor.1 + (wall_anchor.0.elapsed().as_secs_f64() * f * 1e3) as u64;
                s.now_ms + SUBSTEP_MS <= target
            }
            Speed::Lockstep => {
                if release {
                    // The runtime is gone or stuck: time runs at 1× while it is in control, so
                    // its timers and the link's act as on a vehicle; once the autopilot took
                    // over (hold, land) only the autopilot's timers are left: 10×.
                    if s.mode == Mode::External {
                        let (w0, t0) = released_anchor;
                        s.now_ms + SUBSTEP_MS <= t0 + w0.elapsed().as_millis() as u64
                    } else {
                        released_anchor = (Instant::now(), s.now_ms);
                        last_tick_wall.elapsed() >= Duration::from_millis(2)
                    }
                } else {
                    match s.phase {
                        Phase::Await => false,
                        // The flight is over: let the autopilot's own timers (landing) run.
                        Phase::Ended => last_tick_wall.elapsed() >= Duration::from_millis(2),
                        _ => match s.last_sp {
                            // Relative to the bridge's own clock as stamped on its latest
                            // setpoint, not to when it arrived: a runtime whose receive side
                            // lags (a loaded machine) then holds the world back instead of
                            // letting telemetry pile up (and overflow) in its socket.
                            Some(_) if s.ever_sp => s.now_ms < s.sp_stamp_sim_ms + LOCKSTEP_WINDOW_MS,
                            // No stream yet (connecting, ArduPilot's take-off): run at 10×.
                            _ => last_tick_wall.elapsed() >= Duration::from_millis(2),
                        },
                    }
                }
            }
        };
        if advance {
            last_tick_wall = Instant::now();
            s.tick();
        } else if s.last_frozen_tx.elapsed() >= Duration::from_millis(200) {
            // Frozen time: keep the link alive (same stamps: the bridge's clock does not move).
            s.last_frozen_tx = Instant::now();
            s.send_heartbeat();
            s.send_state();
        }
        if s.phase == Phase::Await
            && cfg.speed == Speed::Lockstep
            && s.last_frame_wall.elapsed() >= Duration::from_millis(300)
        {
            // The frame may have been lost (or dropped on purpose): the camera keeps running.
            s.publish_frame();
            // So may the answer to the last primitive (a lossy link): repeat it; the bridge
            // takes the first and ignores the rest.
            if s.answered_last {
                s.ack(ANNOUNCE_COMMAND, mav::MavResult::MAV_RESULT_ACCEPTED);
            }
        }
    }
    s.stats.sim_time_s = s.now_ms as f64 / 1e3;
    s.stats.wall_time_s = start.elapsed().as_secs_f64();
    s.stats.step_world_wall_ms = Quantiles::of(&s.step_world_ms);
    s.stats.step_wall_ms = Quantiles::of(&s.step_wall_ms);
    s.stats.step_sim_s = Quantiles::of(&s.step_sim_s);
    s.stats.setpoint_jitter_sim_ms = Quantiles::of(&s.jitter_ms);
    s.stats.setpoint_interval_wall_ms = Quantiles::of(&s.interval_wall_ms);
    let rec = SitlRecord {
        result: s.ep.result(),
        trajectory: s.ep.trajectory().to_vec(),
        events: s.events.clone(),
        stats: s.stats.clone(),
        final_state: FinalState { armed: s.armed, mode: s.mode.label(cfg.flavour).into(), pose: s.pose() },
        touchdown: s.touchdown,
        samples: Samples {
            step_world_wall_ms: s.step_world_ms.clone(),
            step_wall_ms: s.step_wall_ms.clone(),
            step_sim_s: s.step_sim_s.clone(),
            setpoint_jitter_sim_ms: s.jitter_ms.clone(),
            setpoint_interval_wall_ms: s.interval_wall_ms.clone(),
        },
    };
    if let Some(p) = &cfg.result {
        crate::write_atomic(p, &serde_json::to_vec(&rec).unwrap_or_default())
            .map_err(|source| SitlError::Write { path: p.clone(), source })?;
    }
    Ok(rec)
}

impl Sitl<'_> {
    fn boot_ms(&self) -> u32 {
        self.boot_offset_ms.wrapping_add(self.now_ms as u32)
    }

    fn event(&mut self, what: String) {
        tracing::info!(t_s = self.now_ms as f64 / 1e3, step = self.ep.steps(), "{what}");
        self.events.push(Event { t_s: self.now_ms as f64 / 1e3, step: self.ep.steps(), what });
    }

    fn send(&mut self, msg: &mav::MavMessage) {
        if self.faults.drop_mavlink() {
            self.stats.mavlink_dropped += 1;
            return;
        }
        // A peer not listening yet is normal (udpout before the runtime binds).
        let _ = self.conn.send(&self.header, msg);
    }

    fn send_heartbeat(&mut self) {
        let mut base = mav::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.armed {
            base |= mav::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let hb = mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
            custom_mode: self.mode.custom_mode(self.cfg.flavour),
            mavtype: mav::MavType::MAV_TYPE_QUADROTOR,
            autopilot: match self.cfg.flavour {
                Flavour::Px4 => mav::MavAutopilot::MAV_AUTOPILOT_PX4,
                Flavour::Ardupilot => mav::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            },
            base_mode: base,
            system_status: if self.armed { mav::MavState::MAV_STATE_ACTIVE } else { mav::MavState::MAV_STATE_STANDBY },
            mavlink_version: 3,
        });
        self.send(&hb);
    }

    /// The vehicle's pose: the episode's, or the landing's once a LAND began.
    fn pose(&self) -> Pose {
        self.landing.map_or_else(|| self.ep.pose(), |l| l.pose)
    }

    fn velocity(&self) -> Ned {
        match self.landing {
            Some(l) if l.touchdown_ms.is_none() => Ned::new(0.0, 0.0, l.rate_mps),
            Some(_) => Ned::ZERO,
            None => self.ep.vehicle().velocity(),
        }
    }

    fn surface_m(&self, p: Ned) -> f32 {
        self.ep.world().surface_height(p.north, p.east)
    }

    /// One sub-step of LAND: descend to the surface, touch down, disarm after the delay.
    fn land_tick(&mut self) {
        let dt = SUBSTEP_MS as f32 / 1e3;
        let flavour = self.cfg.flavour;
        let Some(mut l) = self.landing else { return };
        match l.touchdown_ms {
            None => {
                let surface = self.surface_m(l.pose.position);
                let agl = l.pose.position.altitude() - surface;
                l.rate_mps = l.stick_mps.unwrap_or_else(|| land_rate_mps(flavour, agl));
                if agl <= l.rate_mps * dt {
                    l.pose.position.down = -surface;
                    l.touchdown_ms = Some(self.now_ms);
                    let td = Touchdown {
                        t_s: self.now_ms as f64 / 1e3,
                        descent_s: self.now_ms.saturating_sub(l.since_ms) as f64 / 1e3,
                        from_agl_m: l.from_agl_m,
                        position: l.pose.position,
                        surface_m: surface,
                    };
                    self.touchdown = Some(td);
                    let on = if surface > 0.0 { format!("a roof at {surface:.1} m") } else { "the ground".into() };
                    self.event(format!(
                        "touchdown on {on} after {:.1} s of descent from {:.1} m",
                        td.descent_s, td.from_agl_m
                    ));
                    if l.rate_mps > 1.0 {
                        // ArduPilot SITL's words for a touchdown this hard.
                        self.stats.hard_touchdowns += 1;
                        let text = format!("SIM Hit ground at {:.2} m/s", l.rate_mps);
                        self.status_text(mav::MavSeverity::MAV_SEVERITY_CRITICAL, &text);
                    }
                } else {
                    l.pose.position.down += l.rate_mps * dt;
                }
                self.landing = Some(l);
            }
            Some(t) if self.now_ms >= t + disarm_after_touchdown_ms(flavour) => {
                self.set_armed(false, "landed");
                if self.phase != Phase::Ended {
                    self.end_episode();
                }
            }
            Some(_) => {}
        }
    }

    fn send_state(&mut self) {
        let p = self.pose();
        let vel = self.velocity();
        let t = self.boot_ms();
        self.send(&mav::MavMessage::LOCAL_POSITION_NED(mav::LOCAL_POSITION_NED_DATA {
            time_boot_ms: t,
            x: p.position.north,
            y: p.position.east,
            z: p.position.down,
            vx: vel.north,
            vy: vel.east,
            vz: vel.down,
        }));
        self.send(&mav::MavMessage::ATTITUDE(mav::ATTITUDE_DATA {
            time_boot_ms: t,
            roll: 0.0,
            pitch: 0.0,
            yaw: p.yaw_rad,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: 0.0,
        }));
    }

    fn position_estimate(&self) -> bool {
        self.now_ms as f64 / 1e3 >= self.cfg.position_after_s
    }

    /// SYS_STATUS with the pre-arm health bit, EKF_STATUS_REPORT (ArduPilot), and the
    /// periodic pre-arm complaint while there is no position estimate.
    fn send_health(&mut self) {
        const PREARM: u32 = 0x1000_0000;
        let ready = self.position_estimate() || self.armed;
        let bits = mav::MavSysStatusSensor::from_bits_retain(PREARM);
        self.send(&mav::MavMessage::SYS_STATUS(mav::SYS_STATUS_DATA {
            onboard_control_sensors_present: bits,
            onboard_control_sensors_enabled: bits,
            onboard_control_sensors_health: if ready { bits } else { mav::MavSysStatusSensor::empty() },
            battery_remaining: -1,
            voltage_battery: u16::MAX,
            ..Default::default()
        }));
        if self.cfg.flavour == Flavour::Ardupilot {
            // With: attitude, velocities, horizontal position (rel, abs, predicted), vertical.
            // Without: attitude and velocities in constant-position mode.
            let flags: u16 = if ready { 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512 } else { 1 | 2 | 4 | 128 };
            self.send(&mav::MavMessage::EKF_STATUS_REPORT(mav::EKF_STATUS_REPORT_DATA {
                flags: mav::EkfStatusFlags::from_bits_retain(flags),
                ..Default::default()
            }));
        }
        if !ready && self.last_prearm_text_ms.is_none_or(|t| self.now_ms >= t + 30_000) {
            self.last_prearm_text_ms = Some(self.now_ms);
            let text = match self.cfg.flavour {
                Flavour::Ardupilot => "PreArm: Need Position Estimate",
                Flavour::Px4 => "Preflight Fail: No valid position estimate",
            };
            self.status_text(mav::MavSeverity::MAV_SEVERITY_CRITICAL, text);
        }
    }

    fn status_text(&mut self, severity: mav::MavSeverity, text: &str) {
        let msg = mav::MavMessage::STATUSTEXT(mav::STATUSTEXT_DATA { severity, text: text.into() });
        self.send(&msg);
        self.event(format!("STATUSTEXT {text}"));
    }

    fn ack(&mut self, command: mav::MavCmd, result: mav::MavResult) {
        self.send(&mav::MavMessage::COMMAND_ACK(mav::COMMAND_ACK_DATA { command, result }));
    }

    fn set_mode(&mut self, m: Mode, why: &str) {
        if self.mode != m {
            self.mode = m;
            let label = m.label(self.cfg.flavour);
            self.event(format!("mode {label} ({why})"));
            if m == Mode::Land && self.armed && self.landing.is_none() {
                let pose = self.ep.pose();
                let agl = pose.position.altitude() - self.surface_m(pose.position);
                let rate_mps = land_rate_mps(self.cfg.flavour, agl);
                self.landing = Some(Landing {
                    pose,
                    since_ms: self.now_ms,
                    from_agl_m: agl,
                    rate_mps,
                    touchdown_ms: None,
                    stick_mps: None,
                });
            }
            let climb = pilot_climb_rate_mps(self.cfg.rc_throttle_us);
            if m == Mode::Loiter && self.armed && self.landing.is_none() && climb < 0.0 {
                // LOITER with the stick low: a descent at the stick's rate, to the surface.
                let pose = self.ep.pose();
                let agl = pose.position.altitude() - self.surface_m(pose.position);
                self.landing = Some(Landing {
                    pose,
                    since_ms: self.now_ms,
                    from_agl_m: agl,
                    rate_mps: -climb,
                    touchdown_ms: None,
                    stick_mps: Some(-climb),
                });
            }
            if m != Mode::Hold {
                self.loss_hold_since = None;
            }
            self.send_heartbeat();
        }
    }

    fn set_armed(&mut self, a: bool, why: &str) {
        if self.armed != a {
            self.armed = a;
            self.event(format!("{} ({why})", if a { "armed" } else { "disarmed" }));
            self.send_heartbeat();
        }
    }

    /// Reads everything queued on the link.
    fn receive(&mut self) {
        for _ in 0..64 {
            let (h, m) = match self.conn.try_recv() {
                Ok(x) => x,
                Err(_) => return,
            };
            if self.faults.drop_mavlink() {
                self.stats.mavlink_dropped += 1;
                continue;
            }
            self.last_rx_wall = Instant::now();
            self.any_rx = true;
            let _ = h;
            self.handle(m);
        }
    }

    fn stream_warm(&self) -> bool {
        // > 2 Hz for > 1 s: at least 3 setpoints in the last second, the first of them a
        // second or more after the oldest one we still remember.
        let recent: Vec<u64> = self.sp_times.iter().copied().filter(|&t| t + 1000 >= self.now_ms).collect();
        let span_ok = self.sp_times.front().is_some_and(|&t0| self.now_ms >= t0 + 1000);
        recent.len() > 2 && span_ok
    }

    fn handle(&mut self, m: mav::MavMessage) {
        match m {
            mav::MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => self.on_setpoint(&d),
            mav::MavMessage::COMMAND_LONG(c) => self.on_command(&c),
            // The world's EKF origin is fixed: like ArduPilot with an origin, ignore it
            // without an answer (PX4 sets its own origin and ignores the message too).
            #[allow(deprecated)]
            mav::MavMessage::SET_GPS_GLOBAL_ORIGIN(_) => self.event("SET_GPS_GLOBAL_ORIGIN ignored: origin set".into()),
            _ => {}
        }
    }

    #[allow(deprecated)]
    fn on_setpoint(&mut self, d: &mav::SET_POSITION_TARGET_LOCAL_NED_DATA) {
        use mav::MavFrame as Fr;
        let mask = d.type_mask.bits();
        let frame = d.coordinate_frame;
        let ardupilot = self.cfg.flavour == Flavour::Ardupilot;
        // PX4 takes LOCAL_NED and BODY_NED; ArduCopter also the two offset frames.
        let local = frame == Fr::MAV_FRAME_LOCAL_NED;
        let local_offset = ardupilot && frame == Fr::MAV_FRAME_LOCAL_OFFSET_NED;
        let body = frame == Fr::MAV_FRAME_BODY_NED || (ardupilot && frame == Fr::MAV_FRAME_BODY_OFFSET_NED);
        if !(local || local_offset || body) {
            self.stats.setpoints_ignored += 1;
            if ardupilot && self.mode == Mode::External {
                // ArduCopter: "input is not valid so stop" — guided control re-initialised to
                // a stop where the vehicle is.
                self.last_sp = Some((self.now_ms, Setpoint::HOLD, false));
                self.event(format!("GUIDED stopped: setpoint in unsupported frame {frame:?}"));
            }
            return;
        }
        let use_pos = mask & 0b111 == 0;
        let use_vel = mask & 0b111_000 == 0;
        let use_yaw = mask & (1 << 10) == 0;
        let use_rate = mask & (1 << 11) == 0;
        let yaw_now = self.ep.pose().yaw_rad;
        let rot = |n: f32, e: f32| {
            if body {
                let (s, c) = yaw_now.sin_cos();
                (n * c - e * s, n * s + e * c)
            } else {
                (n, e)
            }
        };
        let position = use_pos.then(|| {
            if body || local_offset {
                // Relative to where the vehicle is (ArduPilot adds the current position for
                // LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED; body frames rotate by yaw).
                let (n, e) = rot(d.x, d.y);
                self.ep.pose().position + Ned::new(n, e, d.z)
            } else {
                Ned::new(d.x, d.y, d.z)
            }
        });
        let velocity = use_vel.then(|| {
            let (n, e) = rot(d.vx, d.vy);
            Ned::new(n, e, d.vz)
        });
        let (yaw_rad, rate) = match (use_yaw, use_rate) {
            (true, _) => (Some(d.yaw), false),
            (false, true) => (Some(d.yaw_rate), true),
            _ => (None, false),
        };
        if !(position.is_some() || velocity.is_some() || yaw_rad.is_some())
            || position.is_some_and(|p| !p.is_finite())
            || velocity.is_some_and(|v| !v.is_finite())
            || yaw_rad.is_some_and(|y| !y.is_finite())
        {
            self.stats.setpoints_ignored += 1;
            return;
        }
        self.stats.setpoints += 1;
        let sp = Setpoint { position, velocity, yaw_rad };
        if let Some(prev) = self.sp_prev_sim {
            let period_ms = 50.0;
            let dt = self.now_ms.saturating_sub(prev) as f64;
            if dt > 0.0 {
                self.jitter_ms.push(dt - period_ms);
            }
        }
        if let Some(w) = self.sp_prev_wall {
            self.interval_wall_ms.push(w.elapsed().as_secs_f64() * 1e3);
        }
        self.sp_prev_sim = Some(self.now_ms);
        self.sp_prev_wall = Some(Instant::now());
        self.last_sp = Some((self.now_ms, sp, rate));
        // The bridge stamps setpoints with its clock, which counts our `time_boot_ms` from the
        // first one it saw: stamp + c = our time when it sent, for an unknown constant c no
        // larger than any (arrival − stamp). The smallest difference seen estimates c.
        let stamp = i64::from(d.time_boot_ms);
        let off = self.now_ms as i64 - stamp;
        let c = self.sp_offset_ms.map_or(off, |o| o.min(off));
        self.sp_offset_ms = Some(c);
        self.sp_stamp_sim_ms = (stamp + c).max(0) as u64;
        self.ever_sp = true;
        self.sp_times.push_back(self.now_ms);
        while self.sp_times.len() > 200 {
            self.sp_times.pop_front();
        }
    }

    fn on_command(&mut self, c: &mav::COMMAND_LONG_DATA) {
        use mav::MavCmd as C;
        use mav::MavResult as R;
        match c.command {
            C::MAV_CMD_DO_SET_MODE => {
                let Some(m) = Mode::requested(self.cfg.flavour, c.param2, c.param3) else {
                    return self.ack(c.command, R::MAV_RESULT_UNSUPPORTED);
                };
                if m == Mode::External && self.cfg.flavour == Flavour::Px4 && !self.stream_warm() {
                    self.event("OFFBOARD refused: no setpoint stream > 2 Hz for > 1 s".into());
                    return self.ack(c.command, R::MAV_RESULT_TEMPORARILY_REJECTED);
                }
                // The episode is over, or a landing has begun (the world's episode pose stays
                // where the descent started): no going back to external control.
                if m == Mode::External && (self.phase == Phase::Ended || self.landing.is_some()) {
                    return self.ack(c.command, R::MAV_RESULT_DENIED);
                }
                self.ack(c.command, R::MAV_RESULT_ACCEPTED);
                self.set_mode(m, "commanded");
                if m == Mode::Land && matches!(self.phase, Phase::Await | Phase::Acting) {
                    self.stop_decision();
                }
                if m == Mode::Loiter && matches!(self.phase, Phase::Await | Phase::Acting) {
                    // The stick flies now, not the policy.
                    if self.phase == Phase::Acting {
                        self.finish_action("the autopilot took over");
                    }
                    self.end_episode();
                }
                if m == Mode::External && self.armed && self.phase == Phase::Preflight {
                    self.start_mission();
                }
            }
            C::MAV_CMD_COMPONENT_ARM_DISARM => {
                let arm = c.param1 > 0.5;
                if arm && self.phase == Phase::Ended {
                    return self.ack(c.command, R::MAV_RESULT_DENIED);
                }
                if arm && !self.armed && !self.position_estimate() {
                    // The ACK at once, the reason queued after it (ArduPilot's order).
                    self.ack(c.command, R::MAV_RESULT_FAILED);
                    let text = match self.cfg.flavour {
                        Flavour::Ardupilot => "Arm: Need Position Estimate",
                        Flavour::Px4 => "Preflight Fail: No valid position estimate",
                    };
                    self.pending_text = Some((self.now_ms + SUBSTEP_MS, text));
                    return;
                }
                self.ack(c.command, R::MAV_RESULT_ACCEPTED);
                self.set_armed(arm, "commanded");
                if arm && self.mode == Mode::External && self.phase == Phase::Preflight {
                    self.start_mission();
                }
            }
            C::MAV_CMD_NAV_TAKEOFF => {
                // The route starts airborne: the vehicle is at its take-off altitude already.
                let r = if self.armed && self.mode == Mode::External {
                    R::MAV_RESULT_ACCEPTED
                } else {
                    R::MAV_RESULT_DENIED
                };
                self.ack(c.command, r);
            }
            C::MAV_CMD_SET_MESSAGE_INTERVAL => self.ack(c.command, R::MAV_RESULT_ACCEPTED),
            C::MAV_CMD_REQUEST_MESSAGE => {
                self.ack(c.command, R::MAV_RESULT_ACCEPTED);
                let (latitude, longitude, altitude) = EKF_ORIGIN;
                if c.param1 as u32 == 49 && self.cfg.flavour == Flavour::Ardupilot {
                    // A fixed EKF origin (the world has no geodesy).
                    let o = mav::GPS_GLOBAL_ORIGIN_DATA { latitude, longitude, altitude };
                    self.send(&mav::MavMessage::GPS_GLOBAL_ORIGIN(o));
                }
                if c.param1 as u32 == 242 {
                    // Home: the local origin, on the ground under the map origin.
                    self.send(&mav::MavMessage::HOME_POSITION(mav::HOME_POSITION_DATA {
                        latitude,
                        longitude,
                        altitude,
                        q: [1.0, 0.0, 0.0, 0.0],
                        ..Default::default()
                    }));
                }
            }
            cmd if cmd == ANNOUNCE_COMMAND => self.on_announce(c),
            _ => self.ack(c.command, R::MAV_RESULT_UNSUPPORTED),
        }
    }

    fn start_mission(&mut self) {
        self.event("mission start: first camera frame".into());
        self.step_end_wall = Some(Instant::now());
        self.phase = Phase::Await;
        self.publish_frame();
    }

    fn on_announce(&mut self, c: &mav::COMMAND_LONG_DATA) {
        use mav::MavResult as R;
        let params = [c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7];
        if let Some(a) = &self.action {
            if a.params == params {
                // A retry of the running one.
                return self.ack(ANNOUNCE_COMMAND, R::MAV_RESULT_IN_PROGRESS);
            }
        }
        if self.phase != Phase::Await || !self.armed || self.mode != Mode::External {
            self.event(format!(
                "primitive refused ({:?}, armed {}, {})",
                self.phase,
                self.armed,
                self.mode.label(self.cfg.flavour)
            ));
            return self.ack(ANNOUNCE_COMMAND, R::MAV_RESULT_DENIED);
        }
        let pose = self.ep.pose();
        let start = Ned::new(c.param5, c.param6, c.param7);
        if start != pose.position {
            self.stats.start_mismatches += 1;
        }
        let target = Ned::new(c.param1, c.param2, c.param3);
        let decision = match decision_for(pose, target, c.param4) {
            Some(d) => d,
            None => {
                self.stats.unmatched_primitives += 1;
                // Not a policy action from here (a different pose or a foreign primitive):
                // fly the nearest action.
                let yaw = aerodpo_core::wrap_angle(c.param4 - pose.yaw_rad);
                let off = target - pose.position;
                let fwd = off.horizontal_norm();
                let a = aerodpo_core::Action { forward_m: fwd, down_m: off.down, yaw_rad: yaw };
                match Decision::from_action(&a, false) {
                    Ok(d) if !d.is_stop() => d,
                    _ => aerodpo_sim::HOVER,
                }
            }
        };
        let prim = match self.ep.begin_action(&decision) {
            Ok(Some(p)) => p,
            Ok(None) | Err(_) => return self.ack(ANNOUNCE_COMMAND, R::MAV_RESULT_FAILED),
        };
        self.ack(ANNOUNCE_COMMAND, R::MAV_RESULT_IN_PROGRESS);
        self.answered_last = false;
        self.action = Some(Action {
            tracker: PrimitiveTracker::new(prim),
            primitive: prim,
            substeps: 0,
            params,
            wall_start: Instant::now(),
            sim_start_ms: self.now_ms,
        });
        self.phase = Phase::Acting;
    }

    /// LAND during an episode: the stop decision.
    fn stop_decision(&mut self) {
        if self.phase == Phase::Acting {
            self.finish_action("interrupted by LAND");
        }
        if self.phase == Phase::Await {
            if let Ok(None) = self.ep.begin_action(&aerodpo_sim::LAND) {
                let _ = self.ep.end_action();
            }
            self.end_episode();
        }
    }

    /// One sub-step of simulated time.
    fn tick(&mut self) {
        self.now_ms += SUBSTEP_MS;
        let p = self.cfg.flavour;
        // Failsafes.
        if self.armed {
            let since_sp = self.last_sp.map(|(t, _, _)| self.now_ms.saturating_sub(t));
            match (p, self.mode) {
                (Flavour::Px4, Mode::External) if since_sp.is_none_or(|d| d > OFFBOARD_LOSS_MS) => {
                    self.status_text(mav::MavSeverity::MAV_SEVERITY_WARNING, "Failsafe: offboard lost, holding");
                    self.set_mode(Mode::Hold, "offboard loss");
                    self.loss_hold_since = Some(self.now_ms);
                    match self.phase {
                        Phase::Acting => self.finish_action("offboard loss"),
                        // The failsafe took over while a decision was pending: the episode
                        // cannot go on under the policy.
                        Phase::Await => self.end_episode(),
                        _ => {}
                    }
                }
                (_, Mode::Hold) => {
                    if let Some(t0) = self.loss_hold_since {
                        if self.now_ms >= t0 + (self.cfg.loss_land_s * 1e3) as u64 {
                            self.status_text(mav::MavSeverity::MAV_SEVERITY_WARNING, "Failsafe: landing");
                            self.set_mode(Mode::Land, "offboard loss, hold time over");
                        }
                    }
                }
                (_, Mode::Land) | (_, Mode::Loiter) => self.land_tick(),
                _ => {}
            }
        }
        if self.phase == Phase::Acting {
            self.act();
        }
        // Telemetry every sub-step (50 Hz), heartbeat, time and health at 1 Hz.
        self.send_state();
        if self.last_hb_ms.is_none_or(|t| self.now_ms >= t + 1000) {
            self.last_hb_ms = Some(self.now_ms);
            self.send_heartbeat();
            let t = self.boot_ms();
            self.send(&mav::MavMessage::SYSTEM_TIME(mav::SYSTEM_TIME_DATA { time_unix_usec: 0, time_boot_ms: t }));
            self.send_health();
        }
        if let Some((due, text)) = self.pending_text {
            if self.now_ms >= due {
                self.pending_text = None;
                self.status_text(mav::MavSeverity::MAV_SEVERITY_CRITICAL, text);
            }
        }
        // The camera at its rate when time is not locked to the decisions.
        if let Speed::Factor(_) = self.cfg.speed {
            let period = (1e3 / self.cfg.camera_hz.max(0.1)) as u64;
            if matches!(self.phase, Phase::Await | Phase::Acting) && self.now_ms >= self.last_frame_sim + period {
                self.publish_frame();
            }
        }
    }

    fn act(&mut self) {
        let max_sub = (self.ep.params().max_action_time_s / self.ep.params().dt_s).round() as u32;
        let Some(a) = &mut self.action else { return };
        let vehicle = *self.ep.vehicle();
        let done = match self.cfg.drive {
            Drive::Tracker => a.tracker.done(),
            Drive::Setpoints => {
                let m = &a.primitive;
                let p = vehicle.pose();
                (p.position - m.target_position).norm() < 0.05
                    && vehicle.velocity().norm() < 0.05
                    && aerodpo_core::wrap_angle(p.yaw_rad - m.target_yaw_rad).abs() < 0.01
            }
        };
        if done || a.substeps >= max_sub {
            return self.finish_action(if done { "done" } else { "action time limit" });
        }
        let sp = match self.cfg.drive {
            Drive::Tracker => a.tracker.setpoint(&vehicle),
            Drive::Setpoints => match self.last_sp {
                Some((_, sp, rate)) => {
                    let mut sp = sp;
                    if rate {
                        sp.yaw_rad = sp.yaw_rad.map(|r| vehicle.yaw_rad + r * self.ep.params().dt_s);
                    }
                    sp
                }
                None => Setpoint::HOLD,
            },
        };
        // ArduPilot's GUID_TIMEOUT: velocity (and yaw-rate) targets stop, a position
        // target is held (`ModeGuided::get_timeout_ms`: velocity, acceleration, angle and
        // rates only).
        let sp = match (self.cfg.flavour, self.cfg.drive, self.last_sp) {
            (Flavour::Ardupilot, Drive::Setpoints, Some((t, last, rate))) if self.now_ms > t + GUID_TIMEOUT_MS => {
                guided_timeout(sp, last, rate)
            }
            _ => sp,
        };
        a.substeps += 1;
        let r = self.ep.substep(&sp);
        if r.is_err() || self.ep.is_done() {
            self.finish_action("episode ended during the action");
        }
    }

    fn finish_action(&mut self, why: &str) {
        let Some(a) = self.action.take() else { return };
        let _ = self.ep.end_action();
        self.step_world_ms.push(a.wall_start.elapsed().as_secs_f64() * 1e3);
        // Step to step on the wall clock: the decision (runtime) plus the action (world).
        if let Some(t) = self.step_end_wall.replace(Instant::now()) {
            self.step_wall_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        self.step_sim_s.push(self.now_ms.saturating_sub(a.sim_start_ms) as f64 / 1e3);
        tracing::debug!(step = self.ep.steps(), why, "action finished");
        // Final state first, then the frame, then the answer: the runtime reads all three in order.
        self.send_state();
        if self.cfg.progress {
            println!("{}", serde_json::json!({ "step": self.ep.steps(), "t_s": self.now_ms as f64 / 1e3, "why": why }));
        }
        if self.ep.is_done() {
            self.end_episode();
            // One last frame so the runtime's next decision meets the vehicle's answer.
            self.publish_frame();
        } else if self.mode == Mode::External {
            self.phase = Phase::Await;
            self.publish_frame();
        } else {
            // A failsafe took over: the episode cannot go on under the policy.
            self.end_episode();
        }
        self.ack(ANNOUNCE_COMMAND, mav::MavResult::MAV_RESULT_ACCEPTED);
        self.answered_last = true;
    }

    fn end_episode(&mut self) {
        if self.phase == Phase::Ended {
            return;
        }
        self.phase = Phase::Ended;
        let st = self.ep.status();
        let reason = match st {
            Status::Ended(r) => r,
            // The world is still running but the flight is over (failsafe): count it unfinished.
            Status::Running => {
                self.event("episode over before its end (failsafe)".into());
                return;
            }
        };
        match reason {
            EndReason::Collision => {
                let what = self.ep.contact_kind().map(|k| k.name()).unwrap_or("something");
                let text = format!("Collision with {what}: disarming");
                self.status_text(mav::MavSeverity::MAV_SEVERITY_CRITICAL, &text);
                self.set_armed(false, "collision");
            }
            EndReason::Success | EndReason::StoppedFar => {
                self.set_mode(Mode::Land, "stop decision");
            }
            EndReason::Stuck | EndReason::Timeout | EndReason::OutOfBounds => {
                let text = format!("Episode over ({reason:?}): holding");
                self.status_text(mav::MavSeverity::MAV_SEVERITY_NOTICE, &text);
                self.set_mode(Mode::Hold, "episode over");
            }
        }
    }

    fn publish_frame(&mut self) {
        self.last_frame_wall = Instant::now();
        self.last_frame_sim = self.now_ms;
        if self.faults.drop_frame() {
            self.stats.frames_dropped += 1;
            return;
        }
        if let Some(d) = self.faults.frame_delay {
            std::thread::sleep(d);
        }
        let ep = &self.ep;
        let size = self.cfg.view_size;
        let r = self.camera.publish_in_place(unix_ns(), |v| ep.render(size, v.rgb, v.depth));
        match r {
            Ok(Ok(_)) => self.stats.frames_sent += 1,
            Ok(Err(e)) => self.event(format!("render failed: {e}")),
            Err(e) => self.event(format!("camera: {e}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerodpo_bridge::{Autopilot, FlightMode};

    #[test]
    fn every_non_stop_decision_is_recovered_from_its_primitive() {
        let poses = [
            Pose { position: Ned::new(3.5, -20.25, -12.0), yaw_rad: 0.3 },
            Pose { position: Ned::new(-150.0, 77.7, -40.5), yaw_rad: -3.1 },
        ];
        for pose in poses {
            for (f, d, y) in [(0u8, 49u8, 50u8), (88, 44, 44), (98, 0, 98), (11, 88, 88), (40, 60, 10)] {
                let dec = Decision::new(ActionBins::new(f, d, y).unwrap());
                let m = MotionPrimitive::new(pose, &dec.action());
                let back = decision_for(pose, m.target_position, m.target_yaw_rad).expect("recovered");
                let m2 = MotionPrimitive::new(pose, &back.action());
                assert_eq!(m2, m, "{dec} -> {back}");
            }
        }
        // A target no action reaches exactly.
        let p = poses[0];
        assert!(decision_for(p, p.position + Ned::new(0.123, 0.0, 0.0), p.yaw_rad + 0.0001).is_none());
    }

    #[test]
    fn modes_speak_the_bridge_dialect() {
        for (f, ap) in [(Flavour::Px4, Autopilot::Px4), (Flavour::Ardupilot, Autopilot::ArduPilot)] {
            for (m, want) in
                [(Mode::External, FlightMode::External), (Mode::Hold, FlightMode::Hold), (Mode::Land, FlightMode::Land)]
            {
                assert_eq!(FlightMode::decode(ap, m.custom_mode(f)), want);
                let p = want.set_mode_params(ap).unwrap();
                assert_eq!(Mode::requested(f, p[1], p[2]), Some(m));
                assert_eq!(m.label(f), want.label(ap));
            }
        }
    }

    #[test]
    fn speed_parses_and_refuses_nonsense() {
        assert_eq!("max".parse::<Speed>(), Ok(Speed::Lockstep));
        assert_eq!("4".parse::<Speed>(), Ok(Speed::Factor(4.0)));
        assert_eq!("1x".parse::<Speed>(), Ok(Speed::Factor(1.0)));
        assert!("0".parse::<Speed>().is_err());
        assert!("fast".parse::<Speed>().is_err());
        assert!("nan".parse::<Speed>().is_err());
    }

    #[test]
    fn land_descends_at_each_stacks_default_rates() {
        assert_eq!(land_rate_mps(Flavour::Px4, 30.0), LAND_FAST_MPS);
        assert_eq!(land_rate_mps(Flavour::Px4, 3.0), PX4_LAND_SPEED_MPS);
        // Blended between MPC_LAND_ALT1 and MPC_LAND_ALT2.
        assert!((land_rate_mps(Flavour::Px4, 7.5) - 1.1).abs() < 1e-6);
        assert_eq!(land_rate_mps(Flavour::Ardupilot, 30.0), LAND_FAST_MPS);
        assert_eq!(land_rate_mps(Flavour::Ardupilot, 9.9), ARDUPILOT_LAND_SPEED_MPS);
        assert!(disarm_after_touchdown_ms(Flavour::Px4) > disarm_after_touchdown_ms(Flavour::Ardupilot));
    }

    #[test]
    fn guided_timeout_stops_velocity_and_yaw_rate_but_holds_a_position() {
        let v = Setpoint { position: None, velocity: Some(Ned::new(2.0, 0.0, 0.0)), yaw_rad: Some(0.3) };
        assert_eq!(guided_timeout(v, v, true), Setpoint::HOLD);
        let p = Ned::new(10.0, -4.0, -20.0);
        let pv = Setpoint { position: Some(p), velocity: Some(Ned::new(1.0, 0.0, 0.0)), yaw_rad: Some(1.0) };
        let after = guided_timeout(pv, pv, false);
        assert_eq!((after.position, after.velocity, after.yaw_rad), (Some(p), None, Some(1.0)));
        // A yaw rate stops (heading held); the position stays the target.
        let after = guided_timeout(pv, pv, true);
        assert_eq!((after.position, after.yaw_rad), (Some(p), None));
    }

    #[test]
    fn quantiles_of_a_sample() {
        let q = Quantiles::of(&[3.0, 1.0, 2.0, f64::NAN]);
        assert_eq!((q.n, q.p50, q.max), (3, 2.0, 3.0));
        assert_eq!(Quantiles::of(&[]).n, 0);
    }
}
