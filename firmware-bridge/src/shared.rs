//! State shared by the bridge's threads and handles, and the link threads themselves:
//! receive (telemetry ingest), heartbeat and the flight-controller watchdog.

use crate::clock::Clock;
use crate::config::{BridgeConfig, GeoPoint};
use crate::link::{Link, Recv};
use crate::telemetry::{Telemetry, TelemetryEvent};
use aerodpo_core::Pose;
use mavlink::dialects::ardupilotmega as mav;
use serde::Serialize;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// What the stream core noticed on a tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum StreamEvent {
    /// No new decision within the decision timeout: now holding this pose.
    DecisionTimeout {
        /// The hold pose.
        hold: Pose,
    },
    /// The flight controller's heartbeat was lost: the stream stopped.
    StoppedFcLost,
    /// The stream resumed (holding the current position).
    Resumed,
}

/// Events queued for the user (bounded; when nobody reads, further events are dropped and
/// counted, see [`crate::Bridge::events_dropped`]).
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
    /// ArduPilot already has an EKF origin (from its GPS) and ignores ours: it keeps its own.
    OriginKept {
        /// The autopilot's origin, in use.
        current: GeoPoint,
        /// The configured one, not used.
        requested: GeoPoint,
    },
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
    pub kin: Mutex<Kinematics>,
    pub kin_cache: Mutex<Kinematics>,
    pub stop: AtomicBool,
    pub fc_lost: AtomicBool,
    pub target: (u8, u8),
    pub events: SyncSender<BridgeEvent>,
    pub events_dropped: AtomicU64,
    pub rx_bad: AtomicU64,
    pub last_frame_wall: Mutex<Instant>,
}

/// Detects a bridge clock that stopped advancing (a simulated clock whose simulator died),
/// so that waits on it end once `link_silence_timeout_s` of wall time passed without a tick.
pub(crate) struct StallGuard {
    limit: Option<Duration>,
    last: Duration,
    since: Instant,
}

impl StallGuard {
    pub(crate) fn new(s: &Shared) -> Self {
        StallGuard {
            limit: s.config.link_silence_timeout_s.map(BridgeConfig::secs),
            last: s.clock.now(),
            since: Instant::now(),
        }
    }

    pub(crate) fn stalled(&mut self, now: Duration) -> bool {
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

    pub(crate) fn tel(&self) -> MutexGuard<'_, Telemetry> {
        // A panic in another thread while holding it would poison it; the data is still
        // a consistent plain value, so keep going.
        self.telemetry.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits (bridge clock) until `f` returns `Some`, the deadline passes, or the bridge stops.
    pub(crate) fn wait_for<T>(&self, deadline: Duration, mut f: impl FnMut(&Telemetry) -> Option<T>) -> Option<T> {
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
    pub(crate) fn sleep(&self, d: Duration) {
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

pub(crate) fn rx_loop(s: &Shared) {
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

pub(crate) fn heartbeat_loop(s: &Shared) {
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
