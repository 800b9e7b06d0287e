//! The setpoint stream: its own thread, a fixed rate on the bridge clock, the latest
//! target, limits on every setpoint, the decision-timeout hold and the heartbeat-loss stop.
//!
//! [`StreamCore`] is the pure part (no threads, no I/O: `tick(now, vehicle) -> Setpoint`),
//! so its guarantees can be property-tested; [`SetpointStreamer`] is the handle the runtime
//! holds. The runtime never blocks the stream: the stream thread only `try_lock`s the slot
//! the runtime writes, and on contention flies the target it already has.

use crate::config::StreamConfig;
use crate::limits::{Limits, SetpointLimiter};
use crate::setpoint::{BodyVelocity, MotionPlan, MotionTarget, Setpoint};
use crate::shared::{BridgeEvent, Shared};
use aerodpo_core::Pose;
use serde::Serialize;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// Send times kept for rate and jitter statistics.
pub const SEND_HISTORY: usize = 4096;

pub use crate::shared::StreamEvent;

#[derive(Debug, Clone, Copy)]
enum Active {
    Plan { plan: MotionPlan, set_at: Duration, expires_at: Duration },
    Hold(Pose),
    Velocity { v: BodyVelocity, expires_at: Duration },
}

/// The pure setpoint generator.
#[derive(Debug, Clone)]
pub struct StreamCore {
    limits: Limits,
    decision_timeout: Duration,
    keepalive: Duration,
    limiter: SetpointLimiter,
    active: Active,
}

impl StreamCore {
    /// A core holding `pose` from `now`. `keepalive` is how long the autopilot keeps flying a
    /// velocity target without us ([`crate::Autopilot::velocity_keepalive`]).
    pub fn new(cfg: &StreamConfig, limits: Limits, keepalive: Duration, pose: Pose, now: Duration) -> Self {
        let mut limiter = SetpointLimiter::new(limits, cfg.period() * 2);
        limiter.reseed(pose, now);
        let hold = limiter.last().unwrap_or(pose);
        StreamCore { limits, decision_timeout: cfg.decision_timeout(), keepalive, limiter, active: Active::Hold(hold) }
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    fn hold_pose(&self, vehicle: Option<Pose>) -> Pose {
        self.limiter.last().or(vehicle).unwrap_or_default()
    }

    /// Replaces the target (takes effect at the next tick).
    pub fn set_target(&mut self, target: MotionTarget, now: Duration, vehicle: Option<Pose>) {
        let l = &self.limits;
        self.active = match target {
            MotionTarget::Primitive(p) => {
                let plan = MotionPlan::new(p, l.max_horizontal_speed_mps, l.max_vertical_speed_mps, l.max_yaw_rate_rps);
                Active::Plan { plan, set_at: now, expires_at: now + plan.duration() + self.decision_timeout }
            }
            MotionTarget::Hold => Active::Hold(vehicle.unwrap_or_else(|| self.hold_pose(None))),
            MotionTarget::HoldAt(pose) => Active::Hold(pose),
            MotionTarget::Velocity(v) => Active::Velocity { v, expires_at: now + self.decision_timeout },
        };
    }

    /// Restarts from the vehicle's pose, holding it (after a pause or a lost link).
    pub fn reseed(&mut self, pose: Pose, now: Duration) {
        self.limiter.reseed(pose, now);
        self.active = Active::Hold(self.limiter.last().unwrap_or(pose));
    }

    /// The setpoint for `now`, given the vehicle's latest pose. Returns `None` only when a
    /// velocity is asked for and neither the vehicle pose nor a previous setpoint is known.
    pub fn tick(&mut self, now: Duration, vehicle: Option<Pose>) -> (Option<Setpoint>, Option<StreamEvent>) {
        let mut event = None;
        let expired = match self.active {
            Active::Plan { expires_at, .. } | Active::Velocity { expires_at, .. } => now >= expires_at,
            Active::Hold(_) => false,
        };
        if expired {
            // Velocity flown: hold where the vehicle is; primitive done: hold its end.
            let hold = match self.active {
                Active::Velocity { .. } => vehicle.unwrap_or_else(|| self.hold_pose(None)),
                _ => self.hold_pose(vehicle),
            };
            let hold = Pose { position: self.limits.project(hold.position), yaw_rad: hold.yaw_rad };
            self.active = Active::Hold(hold);
            event = Some(StreamEvent::DecisionTimeout { hold });
        }
        let sp = match self.active {
            Active::Plan { plan, set_at, .. } => {
                let goal = plan.pose_at(now.saturating_sub(set_at));
                let (p, yaw) = self.limiter.limit_position(goal, vehicle.unwrap_or(goal), now);
                Some(Setpoint::Position { position: p, yaw_rad: yaw })
            }
            Active::Hold(goal) => {
                let (p, yaw) = self.limiter.limit_position(goal, vehicle.unwrap_or(goal), now);
                Some(Setpoint::Position { position: p, yaw_rad: yaw })
            }
            Active::Velocity { v, .. } => match vehicle {
                Some(pose) => {
                    self.limiter.clear();
                    let yaw = if pose.yaw_rad.is_finite() { pose.yaw_rad } else { 0.0 };
                    let ned = self.limits.fence_velocity(pose.position, v.to_ned(yaw), self.keepalive);
                    let r = self.limits.max_yaw_rate_rps;
                    let rate = if v.yaw_rate_rps.is_finite() { v.yaw_rate_rps.clamp(-r, r) } else { 0.0 };
                    Some(Setpoint::BodyVelocity(BodyVelocity::from_ned(ned, yaw, rate)))
                }
                // Without a pose the fence cannot be checked: hold the last setpoint instead.
                None => self.limiter.last().map(|goal| {
                    let (p, yaw) = self.limiter.limit_position(goal, goal, now);
                    Setpoint::Position { position: p, yaw_rad: yaw }
                }),
            },
        };
        (sp, event)
    }
}

/// The stream's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StreamStatus {
    /// Sending at the configured rate.
    Sending,
    /// Not sending because [`SetpointStreamer::pause`] was called (or the bridge is landing).
    Paused,
    /// Not sending because the flight controller's heartbeat was lost; call
    /// [`SetpointStreamer::resume`] once it is back.
    StoppedFcLost,
    /// The thread has ended.
    Closed,
}

impl StreamStatus {
    fn from_u8(v: u8) -> Self {
        match v {
            0 => StreamStatus::Sending,
            1 => StreamStatus::Paused,
            2 => StreamStatus::StoppedFcLost,
            _ => StreamStatus::Closed,
        }
    }
}

/// Counters of the stream (bridge clock).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct StreamStats {
    /// Setpoints sent.
    pub sent: u64,
    /// Sends that failed at the transport.
    pub send_errors: u64,
    /// Since when the stream has been sending without a gap (reset by pause/stop), s.
    pub continuous_since_s: Option<f64>,
    /// When the last setpoint went out, s.
    pub last_send_s: Option<f64>,
    /// Rate over the last second, Hz.
    pub recent_rate_hz: f64,
    /// The last setpoint sent.
    pub last_setpoint: Option<Setpoint>,
    /// The stream thread runs under `SCHED_FIFO` (asked for and granted).
    pub realtime: bool,
}

struct Slot {
    pending: Option<(MotionTarget, Duration)>,
    want_resume: bool,
    want_pause: bool,
}

struct Ring {
    times: Box<[Duration; SEND_HISTORY]>,
    len: usize,
    head: usize,
}

impl Ring {
    fn push(&mut self, t: Duration) {
        self.times[self.head] = t;
        self.head = (self.head + 1) % SEND_HISTORY;
        self.len = (self.len + 1).min(SEND_HISTORY);
    }
    fn iter(&self) -> impl Iterator<Item = Duration> + '_ {
        let start = (self.head + SEND_HISTORY - self.len) % SEND_HISTORY;
        (0..self.len).map(move |i| self.times[(start + i) % SEND_HISTORY])
    }
    fn rate_over(&self, now: Duration, window: Duration) -> f64 {
        let from = now.saturating_sub(window);
        let mut n = 0usize;
        let mut first = None;
        let mut last = None;
        for t in self.iter().filter(|t| *t >= from) {
            n += 1;
            first.get_or_insert(t);
            last = Some(t);
        }
        match (first, last) {
            (Some(a), Some(b)) if n >= 2 && b > a => (n - 1) as f64 / (b - a).as_secs_f64(),
            _ => 0.0,
        }
    }
}

pub(crate) struct StreamerShared {
    slot: Mutex<Slot>,
    stats: Mutex<(StreamStats, Ring)>,
    status: AtomicU8,
    stop: AtomicBool,
    thread: Mutex<Option<JoinHandle<()>>>,
    config: StreamConfig,
}

/// Handle to the setpoint stream (cheap to clone; the thread stops when the last handle and
/// the bridge are dropped, or on [`SetpointStreamer::stop`]).
#[derive(Clone)]
pub struct SetpointStreamer {
    pub(crate) inner: Arc<StreamerShared>,
    pub(crate) bridge: Arc<Shared>,
}

impl std::fmt::Debug for SetpointStreamer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SetpointStreamer").field("status", &self.status()).finish()
    }
}

impl SetpointStreamer {
    pub(crate) fn spawn(bridge: Arc<Shared>, config: StreamConfig, core: StreamCore) -> Result<Self, std::io::Error> {
        let inner = Arc::new(StreamerShared {
            slot: Mutex::new(Slot { pending: None, want_resume: false, want_pause: false }),
            stats: Mutex::new((
                StreamStats::default(),
                Ring { times: Box::new([Duration::ZERO; SEND_HISTORY]), len: 0, head: 0 },
            )),
            status: AtomicU8::new(0),
            stop: AtomicBool::new(false),
            thread: Mutex::new(None),
            config,
        });
        let (i2, b2) = (inner.clone(), bridge.clone());
        let handle =
            std::thread::Builder::new().name("aerodpo-setpoints".into()).spawn(move || stream_loop(&i2, &b2, core))?;
        if let Ok(mut t) = inner.thread.lock() {
            *t = Some(handle);
        }
        Ok(SetpointStreamer { inner, bridge })
    }

    /// Replaces the target; the stream picks it up at its next tick. Never waits on the
    /// stream (the slot lock is held only for a copy).
    pub fn set_target(&self, target: MotionTarget) {
        let now = self.bridge.clock.now();
        if let Ok(mut s) = self.inner.slot.lock() {
            s.pending = Some((target, now));
        }
    }

    /// Hold the current position (explicit hold; the stream keeps running).
    pub fn hold(&self) {
        self.set_target(MotionTarget::Hold);
    }

    /// Stops sending (the autopilot will apply its own loss behaviour if in external mode).
    pub fn pause(&self) {
        if let Ok(mut s) = self.inner.slot.lock() {
            s.want_pause = true;
            s.want_resume = false;
        }
    }

    /// Restarts sending after a pause or a heartbeat-loss stop, holding the current position.
    pub fn resume(&self) {
        if let Ok(mut s) = self.inner.slot.lock() {
            s.want_resume = true;
            s.want_pause = false;
        }
    }

    /// The stream's state.
    pub fn status(&self) -> StreamStatus {
        StreamStatus::from_u8(self.inner.status.load(Ordering::Acquire))
    }

    /// The configuration the stream runs with.
    pub fn config(&self) -> StreamConfig {
        self.inner.config
    }

    /// Counters.
    pub fn stats(&self) -> StreamStats {
        let now = self.bridge.clock.now();
        match self.inner.stats.lock() {
            Ok(g) => {
                let mut s = g.0;
                s.recent_rate_hz = g.1.rate_over(now, Duration::from_secs(1));
                s
            }
            Err(_) => StreamStats::default(),
        }
    }

    /// The last [`SEND_HISTORY`] send times (bridge clock), oldest first.
    pub fn send_times(&self) -> Vec<Duration> {
        self.inner.stats.lock().map(|g| g.1.iter().collect()).unwrap_or_default()
    }

    /// True when the stream has sent without a gap for at least `span` at more than `min_rate_hz`
    /// (PX4's condition before OFFBOARD: > 2 Hz for > 1 s).
    pub fn is_warm(&self, span: Duration, min_rate_hz: f64) -> bool {
        let now = self.bridge.clock.now();
        let Ok(g) = self.inner.stats.lock() else { return false };
        let Some(since) = g.0.continuous_since_s else { return false };
        now.as_secs_f64() - since >= span.as_secs_f64() && g.1.rate_over(now, span) > min_rate_hz
    }

    /// Stops the thread and waits for it.
    pub fn stop(&self) {
        self.inner.stop.store(true, Ordering::Release);
        let h = self.inner.thread.lock().ok().and_then(|mut t| t.take());
        if let Some(h) = h {
            let _ = h.join();
        }
        self.inner.status.store(3, Ordering::Release);
    }
}

fn set_status(inner: &StreamerShared, s: StreamStatus) {
    let v = match s {
        StreamStatus::Sending => 0,
        StreamStatus::Paused => 1,
        StreamStatus::StoppedFcLost => 2,
        StreamStatus::Closed => 3,
    };
    inner.status.store(v, Ordering::Release);
}

/// Puts the calling thread under `SCHED_FIFO` at `priority`; false when the OS refuses.
#[cfg(target_os = "linux")]
fn make_realtime(priority: u8) -> bool {
    let param = libc::sched_param { sched_priority: i32::from(priority) };
    // SAFETY: plain syscall on the calling thread (pid 0) with a valid, initialised parameter.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
}

#[cfg(not(target_os = "linux"))]
fn make_realtime(_priority: u8) -> bool {
    false
}

fn stream_loop(inner: &StreamerShared, bridge: &Shared, mut core: StreamCore) {
    if let Some(p) = inner.config.realtime_priority {
        let ok = make_realtime(p);
        if !ok {
            tracing::warn!(priority = p, "SCHED_FIFO refused; the setpoint stream runs under the normal scheduler");
        }
        if let Ok(mut g) = inner.stats.lock() {
            g.0.realtime = ok;
        }
    }
    let clock = &bridge.clock;
    let period = inner.config.period();
    let mut next = clock.now();
    let mut status = StreamStatus::Sending;
    let (tsys, tcomp) = bridge.target;
    while !inner.stop.load(Ordering::Acquire) && !bridge.stop.load(Ordering::Acquire) {
        if clock.now() < next {
            clock.sleep_until(next);
            // A frozen simulated clock must not hide a lost flight controller.
            if status == StreamStatus::Sending && bridge.fc_lost.load(Ordering::Acquire) {
                status = stop_for_fc_lost(inner, bridge);
            }
            continue; // re-check stop flags and the time
        }
        let now = clock.now();
        next += period;
        if next + period < now {
            // Far behind (a clock jump, a suspended process): skip, never burst.
            next = now + period;
        }
        let vehicle = bridge.kinematics_try();
        // Requests from the handle; contention means the runtime is writing right now:
        // keep flying what we have.
        if let Ok(mut slot) = inner.slot.try_lock() {
            if slot.want_pause {
                slot.want_pause = false;
                status = StreamStatus::Paused;
                set_status(inner, status);
                reset_continuity(inner);
            }
            if slot.want_resume {
                slot.want_resume = false;
                if status != StreamStatus::Sending && !bridge.fc_lost.load(Ordering::Acquire) {
                    if let Some(v) = vehicle.pose {
                        core.reseed(v, now);
                    }
                    status = StreamStatus::Sending;
                    set_status(inner, status);
                    bridge.emit(BridgeEvent::Stream(StreamEvent::Resumed));
                }
            }
            if let Some((target, at)) = slot.pending.take() {
                core.set_target(target, at.min(now), vehicle.pose);
            }
        }
        if status == StreamStatus::Sending && bridge.fc_lost.load(Ordering::Acquire) {
            status = stop_for_fc_lost(inner, bridge);
        }
        if status != StreamStatus::Sending {
            continue;
        }
        let (sp, ev) = core.tick(now, vehicle.pose);
        if let Some(ev) = ev {
            bridge.emit(BridgeEvent::Stream(ev));
        }
        let Some(sp) = sp else { continue };
        let ms = now.as_millis() as u32; // wraps after 49 days, like time_boot_ms itself
        let ok = bridge.link.send(&sp.to_message(ms, tsys, tcomp)).is_ok();
        if let Ok(mut g) = inner.stats.lock() {
            let (stats, ring) = &mut *g;
            if ok {
                stats.sent += 1;
                ring.push(now);
                stats.last_send_s = Some(now.as_secs_f64());
                stats.continuous_since_s.get_or_insert(now.as_secs_f64());
                stats.last_setpoint = Some(sp);
            } else {
                stats.send_errors += 1;
            }
        }
    }
    set_status(inner, StreamStatus::Closed);
}

fn stop_for_fc_lost(inner: &StreamerShared, bridge: &Shared) -> StreamStatus {
    set_status(inner, StreamStatus::StoppedFcLost);
    reset_continuity(inner);
    bridge.emit(BridgeEvent::Stream(StreamEvent::StoppedFcLost));
    StreamStatus::StoppedFcLost
}

fn reset_continuity(inner: &StreamerShared) {
    if let Ok(mut g) = inner.stats.lock() {
        g.0.continuous_since_s = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerodpo_core::{Action, MotionPrimitive, Ned};

    fn cfg() -> StreamConfig {
        StreamConfig { rate_hz: 20.0, decision_timeout_s: 1.0, realtime_priority: None }
    }

    #[test]
    fn velocity_expires_into_a_hold_where_the_vehicle_is() {
        let start = Pose { position: Ned::new(0.0, 0.0, -5.0), yaw_rad: 0.0 };
        let mut c = StreamCore::new(&cfg(), Limits::default(), Duration::from_secs(1), start, Duration::ZERO);
        let v = BodyVelocity { forward_mps: 1.0, ..Default::default() };
        c.set_target(MotionTarget::Velocity(v), Duration::ZERO, Some(start));
        let (sp, ev) = c.tick(Duration::from_millis(50), Some(start));
        assert!(matches!(sp, Some(Setpoint::BodyVelocity(b)) if (b.forward_mps - 1.0).abs() < 1e-4));
        assert!(ev.is_none());
        let moved = Pose { position: Ned::new(1.0, 0.0, -5.0), yaw_rad: 0.0 };
        let (sp, ev) = c.tick(Duration::from_millis(1000), Some(moved));
        assert!(matches!(ev, Some(StreamEvent::DecisionTimeout { hold }) if hold.position == moved.position));
        assert!(matches!(sp, Some(Setpoint::Position { position, .. }) if position == moved.position));
    }

    #[test]
    fn primitive_reaches_its_target_and_then_holds() {
        let start = Pose { position: Ned::new(0.0, 0.0, -5.0), yaw_rad: 0.0 };
        let mut c = StreamCore::new(&cfg(), Limits::default(), Duration::from_secs(1), start, Duration::ZERO);
        let prim = MotionPrimitive::new(start, &Action { forward_m: 2.0, down_m: -1.0, yaw_rad: 0.0 });
        c.set_target(MotionTarget::Primitive(prim), Duration::ZERO, Some(start));
        let mut last = None;
        let mut t = Duration::ZERO;
        let mut timed_out = false;
        while t < Duration::from_secs(6) {
            t += Duration::from_millis(50);
            let (sp, ev) = c.tick(t, Some(start));
            timed_out |= ev.is_some();
            last = sp;
        }
        let Some(Setpoint::Position { position, .. }) = last else { panic!("{last:?}") };
        assert!((position - prim.target_position).norm() < 1e-3, "{position:?}");
        // Plan ≈ 2.24 s + 1 s timeout: the hold took over, at the primitive's end.
        assert!(timed_out);
    }
}
