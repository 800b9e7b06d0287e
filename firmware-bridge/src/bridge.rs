//! The [`Bridge`]: link threads (receive, heartbeat + watchdog), commands with bounded
//! retries, mode switches, arming, take-off, hold and land, per autopilot flavour.

use crate::clock::{Clock, FcClock, WallClock};
use crate::config::{BridgeConfig, ClockChoice, ConfigError, GeoPoint, Signing, SigningKeyError, StreamConfig};
use crate::flavour::{Autopilot, FlightMode};
use crate::link::{Link, LinkError, Recv};
use crate::setpoint::MotionTarget;
use crate::streamer::{SetpointStreamer, StreamCore, StreamEvent, StreamStatus};
use crate::telemetry::{MessageCount, Telemetry, TelemetryEvent, VehicleState};
use aerodpo_core::{Ned, Pose};
use mavlink::dialects::ardupilotmega as mav;
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Events queued for the user (bounded; when nobody reads, further events are dropped and
/// counted, see [`Bridge::events_dropped`]).
pub const EVENT_QUEUE: usize = 1024;

/// Something the bridge reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "source", rename_all = "snake_case")]
pub enum BridgeEvent {
    /// From telemetry (mode, arming, status text, autopilot found).
    Telemetry(TelemetryEvent),
    /// The flight controller's heartbeat is older than the timeout (or the link went silent).
    FcHeartbeatLost {
        /// Age of the last heartbeat on the bridge clock, s (`None`: never heard).
        age_s: Option<f64>,
    },
    /// The heartbeat is back.
    FcHeartbeatRegained,
    /// The transport failed (TCP closed, serial unplugged).
    LinkClosed {
        /// The I/O error.
        reason: String,
    },
    /// From the setpoint stream.
    Stream(StreamEvent),
}

/// The small, copyable part of the state the stream reads every tick.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Kinematics {
    pub pose: Option<Pose>,
}

/// State shared by the bridge's threads and handles.
pub(crate) struct Shared {
    pub link: Link,
    pub clock: Arc<dyn Clock>,
    pub config: BridgeConfig,
    pub telemetry: Mutex<Telemetry>,
    pub changed: Condvar,
    kin: Mutex<Kinematics>,
    kin_cache: Mutex<Kinematics>,
    pub stop: AtomicBool,
    pub fc_lost: AtomicBool,
    pub target: (u8, u8),
    events: SyncSender<BridgeEvent>,
    events_dropped: AtomicU64,
    rx_bad: AtomicU64,
    last_frame_wall: Mutex<Instant>,
}

/// Detects a bridge clock that stopped advancing (a simulated clock whose simulator died),
/// so that waits on it end once `link_silence_timeout_s` of wall time passed without a tick.
struct StallGuard {
    limit: Option<Duration>,
    last: Duration,
    since: Instant,
}

impl StallGuard {
    fn new(s: &Shared) -> Self {
        StallGuard {
            limit: s.config.link_silence_timeout_s.map(BridgeConfig::secs),
            last: s.clock.now(),
            since: Instant::now(),
        }
    }

    fn stalled(&mut self, now: Duration) -> bool {
        if now != self.last {
            self.last = now;
            self.since = Instant::now();
            return false;
        }
        self.limit.is_some_and(|l| self.since.elapsed() > l)
    }
}

impl Shared {
    pub(crate) fn emit(&self, e: BridgeEvent) {
        tracing::debug!(?e, "bridge event");
        if let Err(TrySendError::Full(_)) = self.events.try_send(e) {
            self.events_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// The latest kinematics without waiting: if the receive thread holds the lock right
    /// now, the previous copy is returned.
    pub(crate) fn kinematics_try(&self) -> Kinematics {
        match self.kin.try_lock() {
            Ok(k) => {
                let k = *k;
                if let Ok(mut c) = self.kin_cache.try_lock() {
                    *c = k;
                }
                k
            }
            Err(_) => self.kin_cache.try_lock().map(|c| *c).unwrap_or_default(),
        }
    }

    fn tel(&self) -> MutexGuard<'_, Telemetry> {
        // A panic in another thread while holding it would poison it; the data is still
        // a consistent plain value, so keep going.
        self.telemetry.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits (bridge clock) until `f` returns `Some`, the deadline passes, or the bridge stops.
    fn wait_for<T>(&self, deadline: Duration, mut f: impl FnMut(&Telemetry) -> Option<T>) -> Option<T> {
        let mut stall = StallGuard::new(self);
        let mut g = self.tel();
        loop {
            if let Some(v) = f(&g) {
                return Some(v);
            }
            let now = self.clock.now();
            if now >= deadline || self.stop.load(Ordering::Acquire) || stall.stalled(now) {
                return None;
            }
            g = self
                .changed
                .wait_timeout(g, Duration::from_millis(20))
                .map(|r| r.0)
                .unwrap_or_else(|p| p.into_inner().0);
        }
    }

    /// Waits on the bridge clock (without a condition).
    fn sleep(&self, d: Duration) {
        let until = self.clock.now() + d;
        let mut stall = StallGuard::new(self);
        loop {
            let now = self.clock.now();
            if now >= until || self.stop.load(Ordering::Acquire) || stall.stalled(now) {
                return;
            }
            self.clock.sleep_until(until);
        }
    }
}

/// Why [`Bridge::connect`] failed.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The signing key could not be loaded.
    #[error(transparent)]
    SigningKey(#[from] SigningKeyError),
    /// The transport could not be opened.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// No flight-controller HEARTBEAT within the connect timeout (with signing on, also the
    /// symptom of a wrong key or an unsigned peer).
    #[error("no flight-controller HEARTBEAT on {address} within {waited:?}{hint}")]
    NoHeartbeat {
        /// The address.
        address: String,
        /// How long we waited (wall clock).
        waited: Duration,
        /// Extra hint (signing).
        hint: &'static str,
    },
    /// The autopilot is not one this bridge flies.
    #[error("flight controller {system_id}/{component_id} announces autopilot {raw}, which is neither PX4 (12) nor ArduPilot (3)")]
    UnsupportedAutopilot {
        /// System id.
        system_id: u8,
        /// Component id.
        component_id: u8,
        /// `MAV_AUTOPILOT` value.
        raw: u8,
    },
    /// The configuration asked for another flavour.
    #[error("configured for {wanted} but the flight controller is {found}")]
    FlavourMismatch {
        /// Configured.
        wanted: Autopilot,
        /// Found.
        found: Autopilot,
    },
    /// A thread could not be started.
    #[error("starting the {what} thread: {source}")]
    Thread {
        /// Which thread.
        what: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Why a command failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// The autopilot answered with a final refusal (or kept rejecting temporarily).
    #[error("{command:?} rejected with {result:?} after {attempts} attempt(s)")]
    Rejected {
        /// The command.
        command: mav::MavCmd,
        /// The last ACK result.
        result: mav::MavResult,
        /// Attempts made.
        attempts: u32,
    },
    /// No COMMAND_ACK arrived.
    #[error("{command:?}: no COMMAND_ACK after {attempts} attempt(s) of {timeout:?} each")]
    NoAck {
        /// The command.
        command: mav::MavCmd,
        /// Attempts made.
        attempts: u32,
        /// Wait per attempt (bridge clock).
        timeout: Duration,
    },
    /// Sending failed at the transport.
    #[error("{command:?}: sending failed: {reason}")]
    Send {
        /// The command.
        command: mav::MavCmd,
        /// The I/O error.
        reason: String,
    },
}

/// The result of a successful command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandReport {
    /// The command.
    pub command: mav::MavCmd,
    /// `MAV_RESULT_ACCEPTED`, or `MAV_RESULT_IN_PROGRESS` when no final ack followed.
    pub result: mav::MavResult,
    /// Attempts it took (1 = first try).
    pub attempts: u32,
}

/// Why a mode switch failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModeError {
    /// The flavour has no such mode.
    #[error("{autopilot} has no {mode:?} mode")]
    Unsupported {
        /// Flavour.
        autopilot: Autopilot,
        /// Mode asked for.
        mode: FlightMode,
    },
    /// `MAV_CMD_DO_SET_MODE` failed.
    #[error("switching to {label}: {source}")]
    Command {
        /// Mode name.
        label: String,
        /// The command failure.
        source: CommandError,
    },
    /// Accepted, but the HEARTBEAT did not show the mode in time.
    #[error("switching to {label}: accepted, but the HEARTBEAT still shows {seen} after {waited:?}")]
    NotConfirmed {
        /// Mode name.
        label: String,
        /// Mode seen.
        seen: String,
        /// How long we waited (bridge clock).
        waited: Duration,
    },
}

/// Why arming or disarming failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArmError {
    /// `MAV_CMD_COMPONENT_ARM_DISARM` failed (pre-arm checks are reported in STATUSTEXT).
    #[error("{what}: {source}{status}")]
    Command {
        /// "arming" / "disarming".
        what: &'static str,
        /// The command failure.
        source: CommandError,
        /// The latest STATUSTEXT, if any.
        status: String,
    },
    /// Accepted, but the HEARTBEAT did not show the state in time.
    #[error("{what}: accepted, but the HEARTBEAT does not show it after {waited:?}")]
    NotConfirmed {
        /// "arming" / "disarming".
        what: &'static str,
        /// How long we waited.
        waited: Duration,
    },
}

/// Why setting the EKF origin failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OriginError {
    /// Sending failed.
    #[error("SET_GPS_GLOBAL_ORIGIN: sending failed: {0}")]
    Send(String),
    /// The autopilot never reported GPS_GLOBAL_ORIGIN back.
    #[error("SET_GPS_GLOBAL_ORIGIN: no GPS_GLOBAL_ORIGIN confirmation after {attempts} attempt(s)")]
    NotConfirmed {
        /// Attempts made.
        attempts: u32,
    },
    /// ArduPilot reports no EKF origin (no GPS) and none is configured.
    #[error("ArduPilot reports no EKF origin and none is configured (set `ekf_origin`): LOCAL_NED setpoints would be meaningless")]
    Missing,
}

/// Why the stream could not start.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// The stream configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// No LOCAL_POSITION_NED + ATTITUDE yet: there is no position to hold.
    #[error("no local position yet (LOCAL_POSITION_NED and ATTITUDE) after {waited:?}: nothing to hold")]
    NoPosition {
        /// How long we waited.
        waited: Duration,
    },
    /// A stream is already running on this bridge.
    #[error("a setpoint stream is already running on this bridge")]
    AlreadyStreaming,
    /// The thread could not be started.
    #[error("starting the setpoint thread: {0}")]
    Thread(std::io::Error),
}

/// Why handing control to the bridge (OFFBOARD / GUIDED) failed.
#[derive(Debug, thiserror::Error)]
pub enum EngageError {
    /// The stream did not reach > 2 Hz for > 1 s in time (PX4 would refuse OFFBOARD).
    #[error("setpoint stream not warm after {waited:?} (sent {sent}, {rate_hz:.1} Hz, status {status:?}); not asking for OFFBOARD")]
    NotWarm {
        /// How long we waited.
        waited: Duration,
        /// Setpoints sent.
        sent: u64,
        /// Rate over the last second.
        rate_hz: f64,
        /// Stream status.
        status: StreamStatus,
    },
    /// No stream is running.
    #[error("no setpoint stream running: start one with Bridge::start_streaming first")]
    NoStream,
    /// The mode switch failed.
    #[error(transparent)]
    Mode(#[from] ModeError),
    /// ArduPilot: the EKF origin is missing or could not be set.
    #[error(transparent)]
    Origin(#[from] OriginError),
}

/// Why a take-off (or the launch sequence) failed; names the step.
#[derive(Debug, thiserror::Error)]
pub enum TakeoffError {
    /// Setting the EKF origin failed.
    #[error("take-off: {0}")]
    Origin(#[from] OriginError),
    /// Starting the stream failed.
    #[error("take-off: {0}")]
    Stream(#[from] StreamError),
    /// Engaging external control failed.
    #[error("take-off: {0}")]
    Engage(#[from] EngageError),
    /// Arming failed.
    #[error("take-off: {0}")]
    Arm(#[from] ArmError),
    /// Mode switch failed.
    #[error("take-off: {0}")]
    Mode(#[from] ModeError),
    /// `MAV_CMD_NAV_TAKEOFF` failed.
    #[error("take-off: {0}")]
    Command(#[from] CommandError),
    /// The altitude was not reached in time.
    #[error("take-off: altitude {reached_m:.2} m of {target_m:.2} m after {waited:?}")]
    AltitudeNotReached {
        /// Target, m.
        target_m: f32,
        /// Best reached, m.
        reached_m: f32,
        /// How long we waited.
        waited: Duration,
    },
    /// The vehicle is not armed in external mode (PX4 take-off needs both).
    #[error("take-off: vehicle must be armed in {mode} first")]
    NotReady {
        /// The mode needed.
        mode: String,
    },
}

/// The link to one flight controller.
pub struct Bridge {
    shared: Arc<Shared>,
    autopilot: Autopilot,
    events: Mutex<Receiver<BridgeEvent>>,
    threads: Vec<JoinHandle<()>>,
    streamer: Mutex<Option<SetpointStreamer>>,
}

impl std::fmt::Debug for Bridge {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bridge")
            .field("address", &self.shared.config.address.to_string())
            .field("autopilot", &self.autopilot)
            .field("target", &self.shared.target)
            .finish()
    }
}

impl Bridge {
    /// Opens the link, starts the receive and heartbeat threads and waits for the flight
    /// controller's HEARTBEAT. The clock is chosen by `config.clock`.
    pub fn connect(config: BridgeConfig) -> Result<Bridge, ConnectError> {
        let clock: Arc<dyn Clock> = match config.clock {
            ClockChoice::Wall => Arc::new(WallClock::new()),
            ClockChoice::FlightController => Arc::new(FcClock::new()),
        };
        Self::connect_with_clock(config, clock)
    }

    /// Like [`Bridge::connect`] with a caller-provided clock (HIL harnesses, lockstep).
    pub fn connect_with_clock(config: BridgeConfig, clock: Arc<dyn Clock>) -> Result<Bridge, ConnectError> {
        config.validate()?;
        let signing = match &config.signing_key_file {
            Some(p) => Some(Signing::from_key_file(p, config.signing_link_id)?),
            None => None,
        };
        let connect_timeout = BridgeConfig::secs(config.connect_timeout_s);
        let link =
            Link::open(&config.address, signing.as_ref(), config.system_id, config.component_id, connect_timeout)?;
        let required = config.autopilot.required();

        // Phase 1: find the flight controller. The clock may be the controller's own and not
        // running yet, so this wait is on the wall clock.
        let mut telemetry = Telemetry::new(config.target_system, config.target_component, required);
        let start = Instant::now();
        let mut events = Vec::new();
        let mut last_hb = Instant::now() - Duration::from_secs(10);
        let mut early_events = Vec::new();
        let hb_msg = our_heartbeat();
        loop {
            // Announce ourselves so `udpin` peers learn our address.
            if last_hb.elapsed() >= Duration::from_millis(500) {
                let _ = link.send(&hb_msg);
                last_hb = Instant::now();
            }
            if let Recv::Message(h, m) = link.recv() {
                let o = telemetry.ingest(&h, &m, clock.now(), &mut events);
                if let Some(ms) = o.fc_time_boot_ms {
                    clock.observe_fc_time(ms);
                }
                early_events.append(&mut events);
                if telemetry.target().is_some() {
                    break;
                }
            }
            if start.elapsed() >= connect_timeout {
                return Err(ConnectError::NoHeartbeat {
                    address: config.address.to_string(),
                    waited: connect_timeout,
                    hint: if signing.is_some() {
                        " (signing is on: a wrong key or an unsigned peer looks like this)"
                    } else {
                        ""
                    },
                });
            }
        }
        let (tsys, tcomp) = telemetry.target().unwrap_or((1, 1));
        let autopilot = match (telemetry.state_ref().autopilot, required) {
            (Some(found), Some(wanted)) if found != wanted => {
                return Err(ConnectError::FlavourMismatch { wanted, found });
            }
            (Some(found), _) => found,
            (None, _) => {
                return Err(ConnectError::UnsupportedAutopilot {
                    system_id: tsys,
                    component_id: tcomp,
                    raw: telemetry.state_ref().autopilot_raw.unwrap_or(0),
                });
            }
        };
        let (tx, rx) = std::sync::mpsc::sync_channel(EVENT_QUEUE);
        let pose = telemetry.state_ref().pose();
        let shared = Arc::new(Shared {
            link,
            clock,
            config,
            telemetry: Mutex::new(telemetry),
            changed: Condvar::new(),
            kin: Mutex::new(Kinematics { pose }),
            kin_cache: Mutex::new(Kinematics { pose }),
            stop: AtomicBool::new(false),
            fc_lost: AtomicBool::new(false),
            target: (tsys, tcomp),
            events: tx,
            events_dropped: AtomicU64::new(0),
            rx_bad: AtomicU64::new(0),
            last_frame_wall: Mutex::new(Instant::now()),
        });
        for e in early_events {
            shared.emit(BridgeEvent::Telemetry(e));
        }
        let mut threads = Vec::new();
        let s = shared.clone();
        threads.push(
            std::thread::Builder::new()
                .name("aerodpo-mav-rx".into())
                .spawn(move || rx_loop(&s))
                .map_err(|source| ConnectError::Thread { what: "receive", source })?,
        );
        let s = shared.clone();
        threads.push(
            std::thread::Builder::new()
                .name("aerodpo-mav-hb".into())
                .spawn(move || heartbeat_loop(&s))
                .map_err(|source| ConnectError::Thread { what: "heartbeat", source })?,
        );
        let bridge = Bridge { shared, autopilot, events: Mutex::new(rx), threads, streamer: Mutex::new(None) };
        bridge.request_telemetry_rates();
        tracing::info!(autopilot = %autopilot, system = tsys, component = tcomp, "flight controller found");
        Ok(bridge)
    }

    /// Asks for the telemetry the bridge uses at useful rates (ArduPilot sends nothing on a
    /// new link until asked). Fire and forget: a refusal only means fewer updates.
    fn request_telemetry_rates(&self) {
        for (id, hz) in [(32u32, 30.0f32), (30, 30.0), (2, 2.0), (1, 2.0), (49, 0.5)] {
            let msg = self.command_message(
                mav::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [id as f32, 1e6 / hz, 0.0, 0.0, 0.0, 0.0, 0.0],
                0,
            );
            let _ = self.shared.link.send(&msg);
        }
    }

    /// The flavour found at connect.
    pub fn autopilot(&self) -> Autopilot {
        self.autopilot
    }

    /// The flight controller's (system, component).
    pub fn target(&self) -> (u8, u8) {
        self.shared.target
    }

    /// The clock that drives this bridge.
    pub fn clock(&self) -> Arc<dyn Clock> {
        self.shared.clock.clone()
    }

    /// The configuration in use.
    pub fn config(&self) -> &BridgeConfig {
        &self.shared.config
    }

    /// A snapshot of the vehicle state.
    pub fn state(&self) -> VehicleState {
        self.shared.tel().state()
    }

    /// Per-message counters (message id → name, count, first/last arrival).
    pub fn message_counts(&self) -> BTreeMap<u32, MessageCount> {
        self.shared.tel().counts().clone()
    }

    /// True while the flight controller's heartbeat is considered lost.
    pub fn fc_lost(&self) -> bool {
        self.shared.fc_lost.load(Ordering::Acquire)
    }

    /// Events dropped because the queue was full (nobody drained it).
    pub fn events_dropped(&self) -> u64 {
        self.shared.events_dropped.load(Ordering::Relaxed)
    }

    /// Frames the link dropped: bad CRC, unknown message, invalid enum value. (Frames that
    /// fail signature verification are dropped inside the transport and not counted here.)
    pub fn bad_frames(&self) -> u64 {
        self.shared.rx_bad.load(Ordering::Relaxed)
    }

    /// Events queued since the last call.
    pub fn drain_events(&self) -> Vec<BridgeEvent> {
        match self.events.lock() {
            Ok(rx) => rx.try_iter().collect(),
            Err(_) => Vec::new(),
        }
    }

    /// Waits up to `timeout` (wall clock) for the next event.
    pub fn next_event(&self, timeout: Duration) -> Option<BridgeEvent> {
        self.events.lock().ok()?.recv_timeout(timeout).ok()
    }

    /// Waits (bridge clock) until the state satisfies `f`, up to `timeout`.
    pub fn wait_state(&self, timeout: Duration, mut f: impl FnMut(&VehicleState) -> bool) -> Option<VehicleState> {
        let deadline = self.shared.clock.now() + timeout;
        self.shared.wait_for(deadline, |t| f(t.state_ref()).then(|| t.state()))
    }

    fn command_message(&self, command: mav::MavCmd, p: [f32; 7], confirmation: u8) -> mav::MavMessage {
        let (ts, tc) = self.shared.target;
        mav::MavMessage::COMMAND_LONG(mav::COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: ts,
            target_component: tc,
            confirmation,
        })
    }

    /// Sends COMMAND_LONG and waits for its ACK; no ACK or `TEMPORARILY_REJECTED` is retried
    /// up to `command_retries` more times (with `confirmation` counting up), a final refusal
    /// (`DENIED`, `UNSUPPORTED`, `FAILED`, …) is returned at once.
    pub fn command(&self, command: mav::MavCmd, params: [f32; 7]) -> Result<CommandReport, CommandError> {
        let cfg = &self.shared.config;
        let timeout = BridgeConfig::secs(cfg.command_timeout_s);
        let attempts_max = cfg.command_retries + 1;
        let mut last_result = None;
        for attempt in 1..=attempts_max {
            let seq0 = self.shared.tel().ack_seq();
            let msg = self.command_message(command, params, (attempt - 1).min(255) as u8);
            self.shared.link.send(&msg).map_err(|e| CommandError::Send { command, reason: e.to_string() })?;
            let deadline = self.shared.clock.now() + timeout;
            let ack = self.shared.wait_for(deadline, |t| t.acks_after(seq0, command).last().copied());
            let Some(ack) = ack else {
                tracing::warn!(?command, attempt, "no COMMAND_ACK");
                continue;
            };
            match ack.result {
                mav::MavResult::MAV_RESULT_ACCEPTED => {
                    return Ok(CommandReport { command, result: ack.result, attempts: attempt })
                }
                mav::MavResult::MAV_RESULT_IN_PROGRESS => {
                    // Wait for the final answer; if none comes the command is running.
                    let deadline = self.shared.clock.now() + BridgeConfig::secs(cfg.confirm_timeout_s);
                    let fin = self.shared.wait_for(deadline, |t| {
                        t.acks_after(ack.seq, command)
                            .find(|a| a.result != mav::MavResult::MAV_RESULT_IN_PROGRESS)
                            .copied()
                    });
                    return match fin {
                        Some(a) if a.result == mav::MavResult::MAV_RESULT_ACCEPTED => {
                            Ok(CommandReport { command, result: a.result, attempts: attempt })
                        }
                        Some(a) => Err(CommandError::Rejected { command, result: a.result, attempts: attempt }),
                        None => Ok(CommandReport { command, result: ack.result, attempts: attempt }),
                    };
                }
                mav::MavResult::MAV_RESULT_TEMPORARILY_REJECTED => {
                    tracing::warn!(?command, attempt, "temporarily rejected");
                    last_result = Some(ack.result);
                    self.shared.sleep(timeout / 2);
                }
                other => return Err(CommandError::Rejected { command, result: other, attempts: attempt }),
            }
        }
        Err(match last_result {
            Some(result) => CommandError::Rejected { command, result, attempts: attempts_max },
            None => CommandError::NoAck { command, attempts: attempts_max, timeout },
        })
    }

    /// Switches mode with `MAV_CMD_DO_SET_MODE` and waits for the HEARTBEAT to show it.
    pub fn set_mode(&self, mode: FlightMode) -> Result<(), ModeError> {
        let ap = self.autopilot;
        let label = mode.label(ap);
        let p = mode.set_mode_params(ap).ok_or(ModeError::Unsupported { autopilot: ap, mode })?;
        self.command(mav::MavCmd::MAV_CMD_DO_SET_MODE, [p[0], p[1], p[2], 0.0, 0.0, 0.0, 0.0])
            .map_err(|source| ModeError::Command { label: label.clone(), source })?;
        let waited = BridgeConfig::secs(self.shared.config.confirm_timeout_s);
        if self.wait_state(waited, |s| s.mode == Some(mode)).is_some() {
            tracing::info!(mode = %label, "mode confirmed");
            Ok(())
        } else {
            let seen = self.state().mode_label.unwrap_or_else(|| "nothing".into());
            Err(ModeError::NotConfirmed { label, seen, waited })
        }
    }

    fn arm_disarm(&self, arm: bool) -> Result<(), ArmError> {
        let what = if arm { "arming" } else { "disarming" };
        let p1 = if arm { 1.0 } else { 0.0 };
        self.command(mav::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [p1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).map_err(
            |source| {
                let status = self
                    .state()
                    .status_texts
                    .last()
                    .map(|s| format!(" (autopilot says: {})", s.text))
                    .unwrap_or_default();
                ArmError::Command { what, source, status }
            },
        )?;
        let waited = BridgeConfig::secs(self.shared.config.confirm_timeout_s);
        match self.wait_state(waited, |s| s.armed == arm) {
            Some(_) => Ok(()),
            None => Err(ArmError::NotConfirmed { what, waited }),
        }
    }

    /// Arms (`MAV_CMD_COMPONENT_ARM_DISARM` param1 = 1) and waits for the HEARTBEAT to show it.
    pub fn arm(&self) -> Result<(), ArmError> {
        self.arm_disarm(true)
    }

    /// Disarms and waits for the HEARTBEAT to show it.
    pub fn disarm(&self) -> Result<(), ArmError> {
        self.arm_disarm(false)
    }

    /// Sets the EKF origin (`SET_GPS_GLOBAL_ORIGIN`, for ArduPilot without GPS) and waits for
    /// the autopilot's GPS_GLOBAL_ORIGIN; retried like a command.
    // The XML marks the message superseded by MAV_CMD_DO_SET_GLOBAL_ORIGIN (2025-04), but
    // the ArduCopter releases in the field only take the message.
    #[allow(deprecated)]
    pub fn set_ekf_origin(&self, origin: GeoPoint) -> Result<(), OriginError> {
        let msg = mav::MavMessage::SET_GPS_GLOBAL_ORIGIN(mav::SET_GPS_GLOBAL_ORIGIN_DATA {
            latitude: (origin.lat_deg * 1e7).round() as i32,
            longitude: (origin.lon_deg * 1e7).round() as i32,
            altitude: (origin.alt_m * 1e3).round() as i32,
            target_system: self.shared.target.0,
        });
        let cfg = &self.shared.config;
        let attempts = cfg.command_retries + 1;
        for _ in 0..attempts {
            self.shared.link.send(&msg).map_err(|e| OriginError::Send(e.to_string()))?;
            // Ask for the confirmation explicitly (ArduPilot also sends it on its own).
            let _ = self.shared.link.send(&self.command_message(
                mav::MavCmd::MAV_CMD_REQUEST_MESSAGE,
                [49.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                0,
            ));
            let close =
                |o: &GeoPoint| (o.lat_deg - origin.lat_deg).abs() < 1e-6 && (o.lon_deg - origin.lon_deg).abs() < 1e-6;
            if self
                .wait_state(BridgeConfig::secs(cfg.command_timeout_s), |s| s.ekf_origin.as_ref().is_some_and(close))
                .is_some()
            {
                return Ok(());
            }
        }
        Err(OriginError::NotConfirmed { attempts })
    }

    /// Starts the setpoint stream, holding the current position. One stream per bridge.
    pub fn start_streaming(&self, config: StreamConfig) -> Result<SetpointStreamer, StreamError> {
        let mut cfg = self.shared.config.clone();
        cfg.stream = config;
        cfg.validate()?;
        let mut slot = self.streamer.lock().unwrap_or_else(|p| p.into_inner());
        if slot.as_ref().is_some_and(|s| s.status() != StreamStatus::Closed) {
            return Err(StreamError::AlreadyStreaming);
        }
        let waited = BridgeConfig::secs(self.shared.config.connect_timeout_s);
        let pose = self.wait_state(waited, |s| s.pose().is_some()).and_then(|s| s.pose());
        let Some(pose) = pose else { return Err(StreamError::NoPosition { waited }) };
        let core = StreamCore::new(
            &config,
            self.shared.config.limits,
            self.autopilot.velocity_keepalive(),
            pose,
            self.shared.clock.now(),
        );
        let s = SetpointStreamer::spawn(self.shared.clone(), config, core).map_err(StreamError::Thread)?;
        *slot = Some(s.clone());
        Ok(s)
    }

    /// The running stream, if any.
    pub fn streamer(&self) -> Option<SetpointStreamer> {
        self.streamer.lock().ok()?.clone()
    }

    /// Hands control to the bridge: PX4 — needs a running stream, waits until it has run
    /// > 2 Hz for > 1 s, then OFFBOARD; ArduPilot — sets the EKF origin where needed, then GUIDED.
    pub fn engage(&self) -> Result<(), EngageError> {
        if self.autopilot == Autopilot::ArduPilot {
            self.ensure_origin()?;
        }
        if self.autopilot.needs_stream_before_mode_switch() {
            let s = self.streamer().ok_or(EngageError::NoStream)?;
            // Margin over PX4's rule: 1.2 s of stream at > 2 Hz.
            let span = Duration::from_millis(1200);
            let waited = span + BridgeConfig::secs(self.shared.config.connect_timeout_s);
            let deadline = self.shared.clock.now() + waited;
            let mut stall = StallGuard::new(&self.shared);
            while !s.is_warm(span, 2.0) {
                let now = self.shared.clock.now();
                if now >= deadline || self.shared.stop.load(Ordering::Acquire) || stall.stalled(now) {
                    let st = s.stats();
                    return Err(EngageError::NotWarm {
                        waited,
                        sent: st.sent,
                        rate_hz: st.recent_rate_hz,
                        status: s.status(),
                    });
                }
                self.shared.sleep(Duration::from_millis(50));
            }
        }
        self.set_mode(FlightMode::External)?;
        Ok(())
    }

    fn ensure_origin(&self) -> Result<(), OriginError> {
        if self.autopilot != Autopilot::ArduPilot {
            return Ok(());
        }
        if let Some(o) = self.shared.config.ekf_origin {
            if self.state().ekf_origin.is_none() {
                self.set_ekf_origin(o)?;
            }
            return Ok(());
        }
        // No origin configured: fine only if the autopilot has one (GPS).
        let t = BridgeConfig::secs(self.shared.config.command_timeout_s);
        let _ = self.shared.link.send(&self.command_message(
            mav::MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [49.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ));
        match self.wait_state(t, |s| s.ekf_origin.is_some()) {
            Some(_) => Ok(()),
            None => Err(OriginError::Missing),
        }
    }

    /// The whole launch in the flavour's order, to `altitude_m` (None: the configured one):
    /// * PX4: stream (hold) → > 2 Hz for > 1 s → OFFBOARD → arm → climb by setpoints.
    /// * ArduPilot: EKF origin (if no GPS) → GUIDED → arm → `MAV_CMD_NAV_TAKEOFF` → stream (hold).
    ///
    /// Returns the running stream, holding at the take-off altitude.
    pub fn launch(&self, altitude_m: Option<f32>) -> Result<SetpointStreamer, TakeoffError> {
        let alt = altitude_m.unwrap_or(self.shared.config.takeoff_altitude_m);
        let stream_cfg = self.shared.config.stream;
        match self.autopilot {
            Autopilot::Px4 => {
                let s = match self.streamer() {
                    Some(s) if s.status() != StreamStatus::Closed => s,
                    _ => self.start_streaming(stream_cfg)?,
                };
                // The hold setpoint obeys the altitude floor, so arming in OFFBOARD already
                // lifts the vehicle to `min_altitude_m`; the take-off then raises the hold.
                self.engage()?;
                self.arm()?;
                self.takeoff(alt)?;
                Ok(s)
            }
            Autopilot::ArduPilot => {
                self.engage()?;
                self.arm()?;
                self.takeoff(alt)?;
                match self.streamer() {
                    Some(s) if s.status() != StreamStatus::Closed => {
                        s.resume();
                        s.hold();
                        Ok(s)
                    }
                    _ => Ok(self.start_streaming(stream_cfg)?),
                }
            }
        }
    }

    /// Climbs to `altitude_m` above the local origin and waits until within 0.3 m.
    /// PX4: the stream's hold target is raised (vehicle armed in OFFBOARD).
    /// ArduPilot: `MAV_CMD_NAV_TAKEOFF` in GUIDED (a running stream is paused meanwhile).
    pub fn takeoff(&self, altitude_m: f32) -> Result<(), TakeoffError> {
        let st = self.state();
        let limits = &self.shared.config.limits;
        let alt = altitude_m.clamp(limits.min_altitude_m, limits.max_altitude_m);
        match self.autopilot {
            Autopilot::Px4 => {
                let s = self.streamer().ok_or(EngageError::NoStream)?;
                if !(st.armed && st.mode == Some(FlightMode::External)) {
                    return Err(TakeoffError::NotReady { mode: "OFFBOARD".into() });
                }
                let here = st.pose().unwrap_or_default();
                s.set_target(MotionTarget::HoldAt(Pose {
                    position: Ned::new(here.position.north, here.position.east, -alt),
                    yaw_rad: here.yaw_rad,
                }));
            }
            Autopilot::ArduPilot => {
                if let Some(s) = self.streamer() {
                    s.pause();
                }
                self.command(mav::MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, f32::NAN, 0.0, 0.0, alt])?;
            }
        }
        let climb = (alt - st.altitude_m().unwrap_or(0.0)).abs();
        let waited = Duration::from_secs_f32(climb / limits.max_vertical_speed_mps.min(1.0) * 2.0 + 10.0);
        match self.wait_state(waited, |s| s.altitude_m().is_some_and(|a| (a - alt).abs() < 0.3)) {
            Some(_) => Ok(()),
            None => Err(TakeoffError::AltitudeNotReached {
                target_m: alt,
                reached_m: self.state().altitude_m().unwrap_or(0.0),
                waited,
            }),
        }
    }

    /// Explicit hold: with a running stream, hold the current position in OFFBOARD/GUIDED;
    /// otherwise the autopilot's own hold mode (PX4 AUTO.LOITER, ArduPilot LOITER).
    pub fn hold(&self) -> Result<(), ModeError> {
        match self.streamer() {
            Some(s) if s.status() == StreamStatus::Sending && self.state().mode == Some(FlightMode::External) => {
                s.hold();
                Ok(())
            }
            _ => self.set_mode(FlightMode::Hold),
        }
    }

    /// Lands where the vehicle is (PX4 AUTO.LAND, ArduPilot LAND); the stream is paused once
    /// the autopilot accepted.
    pub fn land(&self) -> Result<(), ModeError> {
        self.set_mode(FlightMode::Land)?;
        if let Some(s) = self.streamer() {
            s.pause();
        }
        Ok(())
    }

    /// Stops the stream and the link threads.
    pub fn close(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        if let Some(s) = self.streamer.lock().ok().and_then(|mut s| s.take()) {
            s.stop();
        }
        self.shared.stop.store(true, Ordering::Release);
        self.shared.changed.notify_all();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        self.shutdown();
    }
}

pub(crate) fn our_heartbeat() -> mav::MavMessage {
    mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: mav::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: mav::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: mav::MavModeFlag::empty(),
        system_status: mav::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn rx_loop(s: &Shared) {
    let mut events = Vec::new();
    let mut closed_reported = false;
    while !s.stop.load(Ordering::Acquire) {
        match s.link.recv() {
            Recv::Message(h, m) => {
                closed_reported = false;
                let now = s.clock.now();
                let (outcome, pose) = {
                    let mut t = s.tel();
                    let o = t.ingest(&h, &m, now, &mut events);
                    (o, t.state_ref().pose())
                };
                if outcome.accepted {
                    if let Some(ms) = outcome.fc_time_boot_ms {
                        s.clock.observe_fc_time(ms);
                    }
                    if let Ok(mut w) = s.last_frame_wall.lock() {
                        *w = Instant::now();
                    }
                    if let Ok(mut k) = s.kin.lock() {
                        k.pose = pose;
                    }
                }
                s.changed.notify_all();
                for e in events.drain(..) {
                    s.emit(BridgeEvent::Telemetry(e));
                }
            }
            Recv::Idle => {}
            Recv::Bad => {
                s.rx_bad.fetch_add(1, Ordering::Relaxed);
            }
            Recv::Closed(reason) => {
                if !closed_reported {
                    s.emit(BridgeEvent::LinkClosed { reason });
                    closed_reported = true;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
}

fn heartbeat_loop(s: &Shared) {
    let cfg = &s.config;
    let hb_period = Duration::from_secs_f64(1.0 / cfg.heartbeat_rate_hz);
    let fc_timeout = BridgeConfig::secs(cfg.fc_heartbeat_period_s + cfg.fc_heartbeat_timeout_s);
    let silence = cfg.link_silence_timeout_s.map(BridgeConfig::secs);
    let tick = Duration::from_millis(20).min(hb_period);
    let msg = our_heartbeat();
    let mut next_hb = s.clock.now();
    let mut next_tick = s.clock.now();
    while !s.stop.load(Ordering::Acquire) {
        if s.clock.now() < next_tick {
            s.clock.sleep_until(next_tick);
            // A frozen simulated clock must not freeze the watchdog's wall-clock half.
            if s.clock.now() < next_tick {
                check_watchdog(s, fc_timeout, silence);
                continue;
            }
        }
        let now = s.clock.now();
        next_tick = now + tick;
        if now >= next_hb {
            let _ = s.link.send(&msg);
            next_hb += hb_period;
            if next_hb < now {
                next_hb = now + hb_period;
            }
        }
        check_watchdog(s, fc_timeout, silence);
    }
}

fn check_watchdog(s: &Shared, fc_timeout: Duration, silence: Option<Duration>) {
    let now = s.clock.now();
    let hb_at = s.tel().state_ref().heartbeat_at_s;
    let age = hb_at.map(|t| now.as_secs_f64() - t);
    let clock_lost = age.is_none_or(|a| a > fc_timeout.as_secs_f64());
    let wall_lost = match (silence, s.last_frame_wall.lock()) {
        (Some(limit), Ok(w)) => w.elapsed() > limit,
        _ => false,
    };
    let lost = clock_lost || wall_lost;
    let was = s.fc_lost.swap(lost, Ordering::AcqRel);
    if lost && !was {
        tracing::warn!(?age, wall_lost, "flight-controller heartbeat lost");
        s.emit(BridgeEvent::FcHeartbeatLost { age_s: age });
        s.changed.notify_all();
    } else if !lost && was {
        tracing::info!("flight-controller heartbeat regained");
        s.emit(BridgeEvent::FcHeartbeatRegained);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn handles_can_be_shared_across_threads() {
        fn send_sync<T: Send + Sync>() {}
        send_sync::<Bridge>();
        send_sync::<SetpointStreamer>();
        send_sync::<BridgeEvent>();
    }

    #[test]
    fn errors_name_the_command_and_result() {
        let e = CommandError::Rejected {
            command: mav::MavCmd::MAV_CMD_DO_SET_MODE,
            result: mav::MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
            attempts: 4,
        };
        let s = e.to_string();
        assert!(s.contains("MAV_CMD_DO_SET_MODE") && s.contains("TEMPORARILY_REJECTED") && s.contains('4'), "{s}");
    }
}
