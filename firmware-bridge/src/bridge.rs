//! The [`Bridge`]: commands with bounded retries, mode switches, arming, readiness,
//! take-off, hold and land, per autopilot flavour.
//!
//! Why one file of ~950 lines: every method here is one step of the flavours' command
//! sequences (origin → mode → arm → take-off → hold → land) and they call each other; the
//! link threads, the shared state and the errors already live in their own modules. The link threads and the state they
//! share live in [`crate::shared`], the errors in [`crate::error`].
//!
//! Hold, per flavour (what [`Bridge::hold`] does, and why):
//!
//! | flavour | stream flying (OFFBOARD / GUIDED) | no stream, `hold = "position"` | no stream, `hold = "autopilot"` |
//! |---|---|---|---|
//! | ArduPilot | the stream holds the current position | GUIDED + a position target at the current position (ArduCopter keeps a position target with no timeout) | BRAKE |
//! | PX4 | the stream holds the current position | AUTO.LOITER (PX4 drops a position target 1 s after the stream stops) | AUTO.LOITER |
//!
//! Never ArduPilot LOITER: its climb rate is the throttle stick's (`mode_loiter.cpp`,
//! `get_pilot_desired_climb_rate()`); with no RC, or the stick at its minimum as in SITL,
//! it descends at `PILOT_SPEED_DN` into the ground. PX4's AUTO.LOITER holds altitude
//! without sticks; only moving them past `COM_RC_STICK_OV` (with `COM_RC_OVERRIDE`) hands
//! control to the pilot.

use crate::clock::{Clock, FcClock, WallClock};
use crate::config::{BridgeConfig, ClockChoice, GeoPoint, HoldChoice, Signing, StreamConfig};
use crate::error::*;
use crate::flavour::{Autopilot, FlightMode};
use crate::link::{Link, Recv};
use crate::setpoint::{MotionTarget, Setpoint};
use crate::shared::{heartbeat_loop, our_heartbeat, rx_loop, Kinematics, Shared, StallGuard};
use crate::shared::{BridgeEvent, EVENT_QUEUE};
use crate::streamer::{SetpointStreamer, StreamCore, StreamStatus};
use crate::telemetry::{MessageCount, Telemetry, VehicleState};
use aerodpo_core::{Ned, Pose};
use mavlink::dialects::ardupilotmega as mav;
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc::Receiver, Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Message ids the bridge asks for, with their rates (ArduPilot sends nothing on a new link
/// until asked): LOCAL_POSITION_NED, ATTITUDE, SYSTEM_TIME, SYS_STATUS (pre-arm health),
/// GPS_GLOBAL_ORIGIN, EKF_STATUS_REPORT (position estimate), GPS_RAW_INT, HOME_POSITION.
pub const TELEMETRY_RATES_HZ: [(u32, f32); 8] =
    [(32, 30.0), (30, 30.0), (2, 2.0), (1, 2.0), (49, 0.5), (193, 2.0), (24, 1.0), (242, 0.5)];

/// How long a refusal waits for the autopilot's STATUSTEXT giving the reason (ArduPilot
/// queues the text and sends it after the COMMAND_ACK), s.
pub const REASON_GRACE_S: f64 = 1.0;

/// Take-off: the climb counts as finished once the vehicle is this close to the requested
/// height, or has stopped climbing (|vz| below [`TAKEOFF_STILL_MPS`]) above
/// [`TAKEOFF_DONE_FRACTION`] of it; the bridge then commands the requested height itself.
pub const TAKEOFF_TOLERANCE_M: f32 = 0.3;
/// See [`TAKEOFF_TOLERANCE_M`].
pub const TAKEOFF_STILL_MPS: f32 = 0.1;
/// See [`TAKEOFF_TOLERANCE_M`].
pub const TAKEOFF_DONE_FRACTION: f32 = 0.9;
/// Armed and this high above home counts as flying: a take-off then goes to the height
/// with a position target instead of `MAV_CMD_NAV_TAKEOFF`, m.
pub const AIRBORNE_M: f32 = 1.0;

/// How [`Bridge::hold`] held.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HoldHow {
    /// The running setpoint stream holds the current position (OFFBOARD / GUIDED).
    Stream,
    /// ArduPilot GUIDED with a position target at the current position.
    PositionTarget,
    /// The autopilot's own stick-free hold mode (ArduPilot BRAKE, PX4 AUTO.LOITER).
    AutopilotMode,
}

/// What [`Bridge::ensure_origin`] found or did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum OriginOutcome {
    /// The autopilot has an origin and none is configured (GPS): nothing to do.
    FromAutopilot {
        /// The autopilot's origin.
        current: GeoPoint,
    },
    /// The configured origin was set and confirmed.
    Set {
        /// The origin now in use.
        origin: GeoPoint,
    },
    /// The autopilot already has another origin (from its GPS) and keeps it: ArduPilot
    /// ignores `SET_GPS_GLOBAL_ORIGIN` once its EKF has one. The configured one is not used.
    KeptAutopilot {
        /// The autopilot's origin, in use.
        current: GeoPoint,
        /// The configured one, ignored.
        requested: GeoPoint,
    },
    /// Not ArduPilot: PX4 needs no origin from us.
    NotNeeded,
}

/// Whether the autopilot can arm, as far as its telemetry tells.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Readiness {
    /// SYS_STATUS pre-arm check health (`None`: no SYS_STATUS, or it does not report it).
    pub prearm_ok: Option<bool>,
    /// A position estimate: EKF_STATUS_REPORT flags where reported (ArduPilot), else a
    /// LOCAL_POSITION_NED has arrived (`None`: neither yet).
    pub position_ok: Option<bool>,
    /// EKF_STATUS_REPORT flags, if reported.
    pub ekf_flags: Option<u16>,
    /// GPS_RAW_INT fix type, if reported.
    pub gps_fix_type: Option<u8>,
    /// The autopilot's latest pre-arm message ("PreArm: …", "Preflight Fail: …").
    pub autopilot_says: Option<String>,
}

impl Readiness {
    /// Reads readiness off a state.
    pub fn of(s: &VehicleState) -> Readiness {
        let prearm_ok = s.sensors.and_then(|b| b.prearm_ok());
        let position_ok = s.ekf_has_position().or(s.position.map(|_| true));
        let autopilot_says = s
            .status_texts
            .iter()
            .rev()
            .find(|t| {
                let x = t.text.to_ascii_lowercase();
                x.starts_with("prearm") || x.starts_with("arm:") || x.contains("preflight fail")
            })
            .map(|t| t.text.clone());
        Readiness { prearm_ok, position_ok, ekf_flags: s.ekf_flags, gps_fix_type: s.gps_fix_type, autopilot_says }
    }

    /// Ready to arm: a position estimate, and pre-arm checks passing where reported.
    pub fn ready(&self) -> bool {
        self.position_ok == Some(true) && self.prearm_ok != Some(false)
    }

    /// What is still missing, in words (empty when ready).
    pub fn missing(&self) -> Vec<String> {
        let mut m = Vec::new();
        match self.position_ok {
            None => m.push("no position estimate reported yet (no EKF_STATUS_REPORT or LOCAL_POSITION_NED)".into()),
            Some(false) => m.push(format!(
                "no position estimate (EKF_STATUS_REPORT flags {:#06x}{})",
                self.ekf_flags.unwrap_or(0),
                match self.gps_fix_type {
                    Some(f) if f < 3 => format!(", GPS fix type {f}"),
                    _ => String::new(),
                }
            )),
            Some(true) => {}
        }
        if self.prearm_ok == Some(false) {
            m.push(match &self.autopilot_says {
                Some(t) => format!("pre-arm checks failing (autopilot says: {t})"),
                None => "pre-arm checks failing (SYS_STATUS pre-arm health bit clear)".into(),
            });
        }
        m
    }
}

fn close_to(a: &GeoPoint, b: &GeoPoint) -> bool {
    (a.lat_deg - b.lat_deg).abs() < 1e-6 && (a.lon_deg - b.lon_deg).abs() < 1e-6 && (a.alt_m - b.alt_m).abs() < 0.5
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
        for (id, hz) in TELEMETRY_RATES_HZ {
            let msg = self.command_message(
                mav::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [id as f32, 1e6 / hz, 0.0, 0.0, 0.0, 0.0, 0.0],
                0,
            );
            let _ = self.shared.link.send(&msg);
        }
        // Home and origin once now, whatever the autopilot streams.
        self.request_message(242);
        self.request_message(49);
    }

    /// Asks for one message (`MAV_CMD_REQUEST_MESSAGE`), fire and forget.
    pub fn request_message(&self, id: u32) {
        let _ = self.shared.link.send(&self.command_message(
            mav::MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [id as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ));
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
        self.command_message_to(self.shared.target.1, command, p, confirmation)
    }

    fn command_message_to(&self, tc: u8, command: mav::MavCmd, p: [f32; 7], confirmation: u8) -> mav::MavMessage {
        crate::command::command_long((self.shared.target.0, tc), command, p, confirmation)
    }

    /// Sends COMMAND_LONG and waits for its ACK; no ACK or `TEMPORARILY_REJECTED` is retried
    /// up to `command_retries` more times (with `confirmation` counting up), a final refusal
    /// (`DENIED`, `UNSUPPORTED`, `FAILED`, …) is returned at once.
    pub fn command(&self, command: mav::MavCmd, params: [f32; 7]) -> Result<CommandReport, CommandError> {
        self.command_to(self.shared.target.1, command, params)
    }

    /// [`Bridge::command`] addressed to another component of the vehicle's system (a camera,
    /// a payload: the autopilot routes it there and the answer back).
    pub fn command_to(
        &self,
        component: u8,
        command: mav::MavCmd,
        params: [f32; 7],
    ) -> Result<CommandReport, CommandError> {
        let cfg = &self.shared.config;
        let timeout = BridgeConfig::secs(cfg.command_timeout_s);
        let attempts_max = cfg.command_retries + 1;
        let mut last_result = None;
        for attempt in 1..=attempts_max {
            let seq0 = self.shared.tel().ack_seq();
            let msg = self.command_message_to(component, command, params, (attempt - 1).min(255) as u8);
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
        let since = self.shared.clock.now().as_secs_f64();
        self.command(mav::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [p1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            .map_err(|source| ArmError::Command { what, source, status: self.refusal_reason(since, "Arm") })?;
        let waited = BridgeConfig::secs(self.shared.config.confirm_timeout_s);
        match self.wait_state(waited, |s| s.armed == arm) {
            Some(_) => Ok(()),
            None => Err(ArmError::NotConfirmed { what, waited }),
        }
    }

    /// The autopilot's reason for a refusal, from the STATUSTEXTs since `since_s` (bridge
    /// clock): it waits up to [`REASON_GRACE_S`] for one starting with `prefix` (ArduPilot
    /// sends "Arm: …" after the FAILED ack), and names those; without one, every text since.
    /// Texts older than the command are never blamed on it.
    fn refusal_reason(&self, since_s: f64, prefix: &str) -> String {
        let deadline = self.shared.clock.now() + Duration::from_secs_f64(REASON_GRACE_S);
        let matches = |t: &crate::telemetry::StatusText| t.text.starts_with(prefix);
        let _ = self.shared.wait_for(deadline, |t| t.status_since(since_s).any(matches).then_some(()));
        let texts: Vec<String> = {
            let t = self.shared.tel();
            let all: Vec<_> = t.status_since(since_s).collect();
            let chosen: Vec<_> = all.iter().copied().filter(|x| matches(x)).collect();
            let pick = if chosen.is_empty() { all } else { chosen };
            pick.into_iter().map(|s| s.text.clone()).collect()
        };
        let mut uniq: Vec<String> = Vec::new();
        for t in texts {
            if !uniq.contains(&t) {
                uniq.push(t);
            }
        }
        if uniq.is_empty() {
            String::new()
        } else {
            format!(" (autopilot says: {})", uniq.join("; "))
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
    /// the autopilot's GPS_GLOBAL_ORIGIN; retried like a command. An autopilot that answers
    /// with another origin keeps its own (ArduPilot ignores the message once its EKF has an
    /// origin, from GPS): that is [`OriginOutcome::KeptAutopilot`], not a failure.
    // The XML marks the message superseded by MAV_CMD_DO_SET_GLOBAL_ORIGIN (2025-04), but
    // the ArduCopter releases in the field only take the message.
    #[allow(deprecated)]
    pub fn set_ekf_origin(&self, origin: GeoPoint) -> Result<OriginOutcome, OriginError> {
        let msg = mav::MavMessage::SET_GPS_GLOBAL_ORIGIN(mav::SET_GPS_GLOBAL_ORIGIN_DATA {
            latitude: (origin.lat_deg * 1e7).round() as i32,
            longitude: (origin.lon_deg * 1e7).round() as i32,
            altitude: (origin.alt_m * 1e3).round() as i32,
            target_system: self.shared.target.0,
        });
        let cfg = &self.shared.config;
        let attempts = cfg.command_retries + 1;
        let mut other = None;
        for _ in 0..attempts {
            let seq0 = self.shared.tel().origin_seq();
            self.shared.link.send(&msg).map_err(|e| OriginError::Send(e.to_string()))?;
            // Ask for the confirmation explicitly (ArduPilot also sends it on its own).
            self.request_message(49);
            let reply =
                self.shared.wait_for(self.shared.clock.now() + BridgeConfig::secs(cfg.command_timeout_s), |t| {
                    (t.origin_seq() > seq0).then(|| t.state_ref().ekf_origin).flatten()
                });
            match reply {
                Some(o) if close_to(&o, &origin) => return Ok(OriginOutcome::Set { origin: o }),
                Some(o) => other = Some(o),
                None => {}
            }
        }
        match other {
            Some(current) => Ok(OriginOutcome::KeptAutopilot { current, requested: origin }),
            None => Err(OriginError::NotConfirmed { attempts }),
        }
    }

    /// Asks the autopilot for its EKF origin and waits up to `timeout` for an answer.
    pub fn query_ekf_origin(&self, timeout: Duration) -> Option<GeoPoint> {
        let seq0 = self.shared.tel().origin_seq();
        self.request_message(49);
        self.shared.wait_for(self.shared.clock.now() + timeout, |t| {
            (t.origin_seq() > seq0).then(|| t.state_ref().ekf_origin).flatten()
        })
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

    /// ArduPilot: makes sure the EKF has an origin before LOCAL_NED setpoints mean anything.
    /// The autopilot is asked first: one it already has (from GPS) is kept, and a configured
    /// `ekf_origin` that differs is reported ([`OriginOutcome::KeptAutopilot`], also a
    /// [`BridgeEvent::OriginKept`]), not forced; without one, the configured origin is set.
    pub fn ensure_origin(&self) -> Result<OriginOutcome, OriginError> {
        if self.autopilot != Autopilot::ArduPilot {
            return Ok(OriginOutcome::NotNeeded);
        }
        let t = BridgeConfig::secs(self.shared.config.command_timeout_s);
        let current = self.state().ekf_origin.or_else(|| self.query_ekf_origin(t));
        let outcome = match (current, self.shared.config.ekf_origin) {
            (Some(current), None) => OriginOutcome::FromAutopilot { current },
            (Some(current), Some(requested)) if close_to(&current, &requested) => {
                OriginOutcome::Set { origin: current }
            }
            (Some(current), Some(requested)) => OriginOutcome::KeptAutopilot { current, requested },
            (None, Some(requested)) => self.set_ekf_origin(requested)?,
            (None, None) => return Err(OriginError::Missing { gps_fix_type: self.state().gps_fix_type }),
        };
        if let OriginOutcome::KeptAutopilot { current, requested } = outcome {
            tracing::warn!(
                ?current,
                ?requested,
                "the autopilot keeps its own EKF origin; the configured one is not used"
            );
            self.shared.emit(BridgeEvent::OriginKept { current, requested });
        }
        Ok(outcome)
    }

    /// Waits (bridge clock, up to `timeout`) until the autopilot reports it can arm: a
    /// position estimate (EKF_STATUS_REPORT on ArduPilot) and its pre-arm checks passing
    /// (SYS_STATUS `MAV_SYS_STATUS_PREARM_CHECK`, where reported). On ArduPilot the EKF
    /// origin is seen to first ([`Bridge::ensure_origin`]): without GPS the EKF has no
    /// position until it has an origin. `progress` is called with each new readiness.
    pub fn wait_ready(&self, timeout: Duration, mut progress: impl FnMut(&Readiness)) -> Result<Readiness, ReadyError> {
        let deadline = self.shared.clock.now() + timeout;
        // A configured origin is for a vehicle without GPS; one with a GPS fix gets its
        // origin from it (and keeps it: `ensure_origin` then reports ours unused).
        if self.autopilot == Autopilot::ArduPilot && self.shared.config.ekf_origin.is_some() {
            let t = BridgeConfig::secs(self.shared.config.command_timeout_s) * 2;
            let fix = self.wait_state(t, |s| s.gps_fix_type.is_some()).and_then(|s| s.gps_fix_type);
            if fix.is_none_or(|f| f < 3) {
                self.ensure_origin()?;
            }
        }
        let mut last: Option<Readiness> = None;
        let mut stall = StallGuard::new(&self.shared);
        loop {
            let r = Readiness::of(&self.state());
            if last.as_ref() != Some(&r) {
                progress(&r);
                last = Some(r.clone());
            }
            if r.ready() {
                return Ok(r);
            }
            let now = self.shared.clock.now();
            if now >= deadline || self.shared.stop.load(Ordering::Acquire) || stall.stalled(now) {
                return Err(ReadyError::NotReady { waited: timeout, missing: r.missing() });
            }
            self.shared.sleep(Duration::from_millis(100));
        }
    }

    /// The whole launch in the flavour's order, to `altitude_m` above home (None: the
    /// configured one):
    /// * PX4: stream (hold) → > 2 Hz for > 1 s → OFFBOARD → arm → climb by setpoints.
    /// * ArduPilot: EKF origin (if no GPS) → GUIDED → arm → `MAV_CMD_NAV_TAKEOFF` → stream
    ///   holding the requested height.
    ///
    /// Returns the running stream, holding at the take-off height.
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
                // `takeoff` left the stream holding the requested height.
                self.streamer().ok_or(TakeoffError::Engage(EngageError::NoStream))
            }
        }
    }

    /// The requested take-off height as a local pose: here horizontally, `height_m` above
    /// home (the origin without HOME_POSITION), clamped to the altitude band.
    fn takeoff_pose(&self, height_m: f32) -> Pose {
        let st = self.state();
        let limits = &self.shared.config.limits;
        let here = st.pose().unwrap_or_default();
        let down = st.down_at_height(height_m).clamp(-limits.max_altitude_m, -limits.min_altitude_m);
        Pose { position: Ned::new(here.position.north, here.position.east, down), yaw_rad: here.yaw_rad }
    }

    /// Climbs to `altitude_m` above home (the autopilot's take-off reference; above the
    /// local origin where it reports no HOME_POSITION) and waits until within
    /// [`TAKEOFF_TOLERANCE_M`], holding exactly that height afterwards.
    /// PX4: the stream's hold target is raised (vehicle armed in OFFBOARD).
    /// ArduPilot: `MAV_CMD_NAV_TAKEOFF` in GUIDED (a running stream is paused meanwhile);
    /// once the climb is over, the stream holds the requested height — not wherever the
    /// vehicle is when it came within tolerance.
    pub fn takeoff(&self, altitude_m: f32) -> Result<(), TakeoffError> {
        let limits = self.shared.config.limits;
        // Home moves to where the vehicle armed: ask for the new one.
        let home_seq = self.shared.tel().home_seq();
        self.request_message(242);
        let t = BridgeConfig::secs(self.shared.config.command_timeout_s);
        let _ = self.shared.wait_for(self.shared.clock.now() + t, |t| (t.home_seq() > home_seq).then_some(()));
        let st = self.state();
        let alt = altitude_m.clamp(limits.min_altitude_m, limits.max_altitude_m);
        let climb = (alt - st.height_m().unwrap_or(0.0)).abs();
        let waited = Duration::from_secs_f32(climb / limits.max_vertical_speed_mps.min(1.0) * 2.0 + 10.0);
        let near = |s: &VehicleState| s.height_m().is_some_and(|h| (h - alt).abs() < TAKEOFF_TOLERANCE_M);
        let not_reached = |this: &Self| TakeoffError::AltitudeNotReached {
            target_m: alt,
            reached_m: this.state().height_m().unwrap_or(0.0),
            waited,
        };
        match self.autopilot {
            Autopilot::Px4 => {
                let s = self.streamer().ok_or(EngageError::NoStream)?;
                if !(st.armed && st.mode == Some(FlightMode::External)) {
                    return Err(TakeoffError::NotReady { mode: "OFFBOARD".into() });
                }
                s.set_target(MotionTarget::HoldAt(self.takeoff_pose(alt)));
            }
            Autopilot::ArduPilot if st.armed && st.height_m().is_some_and(|h| h > AIRBORNE_M) => {
                // Already flying: ArduCopter refuses a take-off unless landed
                // (`Mode::do_user_takeoff`), so go to the height with a position target.
                self.stream_to(MotionTarget::HoldAt(self.takeoff_pose(alt)))?;
            }
            Autopilot::ArduPilot => {
                if let Some(s) = self.streamer() {
                    s.pause();
                }
                // param7: altitude above home (`ModeGuided::do_user_takeoff_start`).
                self.command(mav::MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, f32::NAN, 0.0, 0.0, alt])?;
                // The autopilot's climb is over: within tolerance, or no longer climbing
                // near the top (ArduCopter ends its take-off a little short of the target).
                let mut still_since: Option<Duration> = None;
                let done = self.wait_state(waited, |s| {
                    let now = self.shared.clock.now();
                    let still = s.velocity.is_some_and(|v| v.down.abs() < TAKEOFF_STILL_MPS)
                        && s.height_m().is_some_and(|h| h >= alt * TAKEOFF_DONE_FRACTION);
                    still_since = if still { still_since.or(Some(now)) } else { None };
                    near(s) || still_since.is_some_and(|t0| now >= t0 + Duration::from_secs(1))
                });
                if done.is_none() {
                    return Err(not_reached(self));
                }
                self.stream_to(MotionTarget::HoldAt(self.takeoff_pose(alt)))?;
            }
        }
        match self.wait_state(waited, near) {
            Some(_) => Ok(()),
            None => Err(not_reached(self)),
        }
    }

    /// Puts `target` on the stream: the running one (resumed if paused), else a new one.
    fn stream_to(&self, target: MotionTarget) -> Result<(), StreamError> {
        match self.streamer() {
            Some(s) if s.status() != StreamStatus::Closed => {
                s.resume();
                s.set_target(target);
            }
            _ => self.start_streaming(self.shared.config.stream)?.set_target(target),
        }
        Ok(())
    }

    /// Sends one position + yaw target outside any stream (projected into the limits).
    fn send_position_target(&self, pose: Pose) -> Result<(), HoldError> {
        let position = self.shared.config.limits.project(pose.position);
        let sp = Setpoint::Position { position, yaw_rad: pose.yaw_rad };
        let ms = self.shared.clock.now().as_millis() as u32;
        let (ts, tc) = self.shared.target;
        self.shared.link.send(&sp.to_message(ms, ts, tc)).map(|_| ()).map_err(|e| HoldError::Send(e.to_string()))
    }

    /// Holds where the vehicle is, without depending on the pilot's sticks (see the
    /// module's table): a running stream in OFFBOARD / GUIDED holds the current position;
    /// otherwise ArduPilot gets GUIDED with a position target at the current position
    /// (`hold = "position"`, refreshed a few times) or BRAKE (`hold = "autopilot"`), and PX4
    /// AUTO.LOITER. Never ArduPilot LOITER.
    pub fn hold(&self) -> Result<HoldHow, HoldError> {
        if let Some(s) = self.streamer() {
            if s.status() == StreamStatus::Sending && self.state().mode == Some(FlightMode::External) {
                s.hold();
                return Ok(HoldHow::Stream);
            }
        }
        match (self.autopilot, self.shared.config.hold) {
            (Autopilot::ArduPilot, HoldChoice::Position) => {
                let waited = BridgeConfig::secs(self.shared.config.confirm_timeout_s);
                let pose = self
                    .wait_state(waited, |s| s.pose().is_some())
                    .and_then(|s| s.pose())
                    .ok_or(HoldError::NoPosition { waited })?;
                if self.state().mode != Some(FlightMode::External) {
                    self.ensure_origin()?;
                    // Entering GUIDED already holds the stopping point; the target pins
                    // the hold to where the vehicle is now.
                    self.set_mode(FlightMode::External)?;
                }
                // The target, refreshed: one lost datagram must not leave GUIDED on the
                // stopping point it chose itself.
                let period = self.shared.config.stream.period();
                for _ in 0..5 {
                    self.send_position_target(pose)?;
                    self.shared.sleep(period);
                }
                Ok(HoldHow::PositionTarget)
            }
            _ => {
                self.set_mode(FlightMode::Hold)?;
                Ok(HoldHow::AutopilotMode)
            }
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
    fn a_missing_origin_says_when_the_gps_will_bring_one() {
        // A GPS without a 3D fix yet (booting SITL): the origin comes with the fix.
        let e = OriginError::Missing { gps_fix_type: Some(1) }.to_string();
        assert!(e.contains("ekf_origin") && e.contains("--wait-ready") && e.contains("fix type 1"), "{e}");
        // No GPS at all (fix type 0), or none reported: only `ekf_origin` helps.
        for fix in [Some(0), None, Some(3)] {
            let e = OriginError::Missing { gps_fix_type: fix }.to_string();
            assert!(e.contains("ekf_origin") && !e.contains("--wait-ready"), "{e}");
        }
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
