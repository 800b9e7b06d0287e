//! The decision loop: frame + vehicle state → fuzzy direction → decision →
//! motion target, with a deadline.
//!
//! Why ~610 lines: the loop and its watchdog share the deadline state (armed, fired, the
//! late decision thrown away) and the end reasons; one file keeps the timing rules in one place.
//!
//! The loop never streams setpoints itself: the bridge behind [`MotionSink`]
//! owns the setpoint stream and keeps it alive at its own rate. A decision that
//! takes longer than `decision_timeout` makes a watchdog thread tell the sink to
//! hold *at the deadline* (while inference is still running), and the late
//! decision is thrown away; a decision still running `stall_land_timeout` after
//! its deadline makes the watchdog land the vehicle and ends the loop
//! ([`EndReason::PolicyStalled`]). A stop decision (` LAND` or `00 49 49`) lands.
//!
//! **Time.** Every timeout of the loop (the decision deadline, the stall landing, the
//! wait for a fresh frame) runs on the [`Clock`] the loop is given: the wall clock on a
//! real vehicle, the flight controller's clock ([`aerodpo_bridge::FcClock`], its
//! `time_boot_ms`) in hardware-in-the-loop, where simulated time may run faster or
//! slower than the wall clock — a 1 s deadline at 4× is 250 ms of wall time — or, in
//! lockstep, not at all while a decision is pending (thinking is then free; a stall is
//! the simulator's to detect, see the `aerodpo-hil` README). The wall time a decision
//! took is still recorded ([`StepRecord::decision_ms`]) next to its clock time.

use crate::frames::{FrameSource, FrameSourceError, FrameStats};
use crate::policy::{Observation, Policy, StageTimings};
use aerodpo_bridge::Clock;
use aerodpo_core::{Decision, DirectionHint, MotionPrimitive, Ned, Pose, UserTurn, MAX_EPISODE_STEPS};
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// The longest wall time one frame-source wait blocks before the loop re-reads its clock
/// (a simulated clock may pass the frame deadline faster than the wall clock).
pub const FRAME_WAIT_SLICE: Duration = Duration::from_millis(10);

/// What the vehicle reports.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct VehicleState {
    /// Pose in the local NED frame.
    pub pose: Pose,
    /// Vehicle time, seconds (the autopilot's or the simulator's clock).
    pub time_s: f64,
}

/// An error from the vehicle side (link down, command refused…).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("vehicle: {0}")]
pub struct SinkError(pub String);

/// Where decisions go: the firmware bridge (or a simulator) executing motion primitives.
///
/// Calls must not block for long: the bridge queues the target and its own
/// streamer turns it into setpoints.
pub trait MotionSink: Sync {
    /// Starts executing one motion primitive.
    fn submit(&self, motion: &MotionPrimitive) -> Result<(), SinkError>;
    /// Holds position (cancels the current primitive).
    fn hold(&self) -> Result<(), SinkError>;
    /// Lands.
    fn land(&self) -> Result<(), SinkError>;
    /// Waits until the current primitive is finished; `Ok(false)` on timeout. The timeout
    /// is on the sink's own clock, which should be the loop's.
    fn wait_settled(&self, timeout: Duration) -> Result<bool, SinkError>;
}

/// Where the vehicle's pose and time come from.
pub trait VehicleStateSource {
    /// The latest state.
    fn vehicle_state(&self) -> Result<VehicleState, SinkError>;

    /// Why the link to the vehicle is lost, if it is (the default: never). The loop checks
    /// it while it waits for a frame: a simulated clock whose simulator died stands still,
    /// and only a wall-clock bound (the bridge's link-silence timeout) can tell.
    fn link_lost(&self) -> Option<String> {
        None
    }
}

/// The mission: a target and its description.
#[derive(Debug, Clone, PartialEq)]
pub struct Mission {
    /// Target position, local NED, m.
    pub target: Ned,
    /// Object description used in the prompt.
    pub description: String,
}

/// Limits of the loop. Every duration is on the loop's [`Clock`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopLimits {
    /// Longest a decision may take before the vehicle holds.
    pub decision_timeout: Duration,
    /// A decision still running this long after its deadline lands the vehicle and ends
    /// the loop (the policy is stuck); `None`: hold for as long as it takes.
    pub stall_land_timeout: Option<Duration>,
    /// Longest to wait for a camera frame before holding.
    pub frame_timeout: Duration,
    /// Consecutive frame timeouts after which the loop ends (holding).
    pub max_missed_frames: u32,
    /// Longest to wait for a primitive to finish.
    pub settle_timeout: Duration,
    /// Steps per episode (≤ [`MAX_EPISODE_STEPS`]).
    pub max_steps: u32,
    /// Highest altitude a target may have (m above the local origin).
    pub max_altitude_m: f32,
    /// Farthest a target may be from the start, horizontally (m).
    pub geofence_radius_m: f32,
}

impl Default for LoopLimits {
    fn default() -> Self {
        LoopLimits {
            decision_timeout: Duration::from_millis(500),
            stall_land_timeout: Some(Duration::from_secs(5)),
            frame_timeout: Duration::from_millis(500),
            max_missed_frames: 10,
            settle_timeout: Duration::from_secs(15),
            max_steps: MAX_EPISODE_STEPS,
            max_altitude_m: 120.0,
            geofence_radius_m: 1000.0,
        }
    }
}

/// What happened in one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum StepOutcome {
    /// The primitive was handed to the sink.
    Moved {
        /// Whether it finished within `settle_timeout`.
        settled: bool,
    },
    /// A stop decision: the sink was told to land.
    Landed,
    /// The decision missed its deadline; the sink was told to hold.
    DeadlineMissed,
    /// The decision was still running `stall_land_timeout` after its deadline: the sink
    /// was told to hold, then to land.
    StalledLanded,
    /// The target broke a limit; the sink was told to hold.
    LimitRejected,
    /// The policy failed on this observation; the sink was told to hold.
    PolicyFailed,
    /// The freshest frame was rejected; the sink was told to hold.
    FrameRejected,
}

/// One step of the log.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepRecord {
    /// Step index (0-based).
    pub step: u32,
    /// Frame sequence number used (if any).
    pub frame_seq: Option<u64>,
    /// Vehicle state when deciding.
    pub state: VehicleState,
    /// Direction hint given.
    pub hint: DirectionHint,
    /// The decision (absent when the policy failed).
    pub decision: Option<Decision>,
    /// Decision wall time, ms.
    pub decision_ms: f64,
    /// Loop-clock time at which the decision started (the deadline counts from here), s.
    pub decision_started_s: f64,
    /// Decision time on the loop's clock, ms (what the deadline is measured against).
    pub decision_clock_ms: f64,
    /// Loop-clock time (s) at which the watchdog held, if it did during this decision.
    pub held_at_s: Option<f64>,
    /// Loop-clock time (s) at which the watchdog landed, if it did during this decision.
    pub landed_at_s: Option<f64>,
    /// Per-stage timings of the policy.
    pub timings: Option<StageTimings>,
    /// What was done.
    pub outcome: StepOutcome,
}

/// Why the loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// The policy decided to stop and the vehicle was told to land.
    Landed,
    /// `max_steps` were taken; the vehicle holds.
    StepLimit,
    /// No camera frame for `max_missed_frames` waits; the vehicle holds.
    CameraLost,
    /// Cancelled from outside; the vehicle holds.
    Cancelled,
    /// A decision ran `stall_land_timeout` past its deadline: the vehicle held, then landed.
    PolicyStalled,
    /// The vehicle side failed or refused mid-flight (disarmed — a collision, a failsafe —,
    /// left external control, link lost): see [`LoopReport::vehicle_error`].
    VehicleEnded,
}

/// The loop's log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopReport {
    /// Every step, in order.
    pub steps: Vec<StepRecord>,
    /// Why it ended.
    pub end: EndReason,
    /// Frame source counters at the end.
    pub frames: FrameStats,
    /// Frame waits that timed out.
    pub frame_timeouts: u32,
    /// The clock every timeout ran on ([`Clock::name`]: `wall`, `fc`, `manual`).
    pub clock: &'static str,
    /// What the vehicle side said when it ended the mission ([`EndReason::VehicleEnded`]).
    pub vehicle_error: Option<String>,
}

/// Inside the loop: a vehicle failure (reported) or a loop failure (returned).
enum SinkOrLoop {
    Sink(SinkError),
    Loop(LoopError),
}

impl From<SinkError> for SinkOrLoop {
    fn from(e: SinkError) -> Self {
        SinkOrLoop::Sink(e)
    }
}

impl From<LoopError> for SinkOrLoop {
    fn from(e: LoopError) -> Self {
        match e {
            LoopError::Sink(e) => SinkOrLoop::Sink(e),
            e => SinkOrLoop::Loop(e),
        }
    }
}

impl From<aerodpo_core::PromptError> for SinkOrLoop {
    fn from(e: aerodpo_core::PromptError) -> Self {
        SinkOrLoop::Loop(LoopError::Mission(e))
    }
}

/// Why the loop could not go on at all.
#[derive(Debug, thiserror::Error)]
pub enum LoopError {
    /// The vehicle side failed before the first step (mid-flight failures end the loop
    /// with [`EndReason::VehicleEnded`] instead, keeping the steps flown).
    #[error(transparent)]
    Sink(#[from] SinkError),
    /// The frame source failed (not a bad frame: the service itself).
    #[error(transparent)]
    Frames(FrameSourceError),
    /// A limit is not usable.
    #[error("invalid loop limits: {0}")]
    Limits(String),
    /// The mission description is not usable in a prompt.
    #[error("mission: {0}")]
    Mission(#[from] aerodpo_core::PromptError),
}

/// Arms a deadline on the loop's clock; holds the vehicle when it passes and lands it
/// when the stall-landing time passes too.
struct Watchdog<'c> {
    clock: &'c dyn Clock,
    state: Mutex<WatchState>,
    cv: Condvar,
}

#[derive(Default)]
struct WatchState {
    armed: Option<Armed>,
    /// Clock time of the hold of the current (or last) decision.
    held_at: Option<Duration>,
    /// Clock time of the landing of the current (or last) decision.
    landed_at: Option<Duration>,
    quit: bool,
    sink_error: Option<SinkError>,
}

#[derive(Clone, Copy)]
struct Armed {
    hold_at: Duration,
    land_at: Option<Duration>,
}

/// What the watchdog did during one decision.
struct Fired {
    held_at: Option<Duration>,
    landed_at: Option<Duration>,
    sink_error: Option<SinkError>,
}

impl<'c> Watchdog<'c> {
    fn new(clock: &'c dyn Clock) -> Self {
        Watchdog { clock, state: Mutex::new(WatchState::default()), cv: Condvar::new() }
    }
    fn lock(&self) -> std::sync::MutexGuard<'_, WatchState> {
        // A poisoned lock only means a panic elsewhere; the state is plain data.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn arm(&self, hold_at: Duration, land_at: Option<Duration>) {
        let mut s = self.lock();
        s.armed = Some(Armed { hold_at, land_at });
        s.held_at = None;
        s.landed_at = None;
        self.cv.notify_all();
    }
    /// Disarms; says what fired meanwhile.
    fn disarm(&self) -> Fired {
        let mut s = self.lock();
        s.armed = None;
        Fired { held_at: s.held_at.take(), landed_at: s.landed_at.take(), sink_error: s.sink_error.take() }
    }
    fn quit(&self) {
        self.lock().quit = true;
        self.cv.notify_all();
    }
    fn run(&self, sink: &dyn MotionSink) {
        let mut s = self.lock();
        loop {
            if s.quit {
                return;
            }
            let Some(a) = s.armed else {
                s = self.cv.wait(s).unwrap_or_else(|p| p.into_inner());
                continue;
            };
            let now = self.clock.now();
            if s.held_at.is_none() && now >= a.hold_at {
                // Marked before the call so the loop, disarming meanwhile, does not hold twice.
                s.held_at = Some(now);
                drop(s);
                let r = sink.hold();
                s = self.lock();
                if let Err(e) = r {
                    s.sink_error.get_or_insert(e);
                }
                continue;
            }
            match a.land_at {
                Some(l) if s.held_at.is_some() && s.landed_at.is_none() && now >= l => {
                    s.landed_at = Some(now);
                    drop(s);
                    let r = sink.land();
                    s = self.lock();
                    if let Err(e) = r {
                        s.sink_error.get_or_insert(e);
                    }
                }
                _ => {
                    let next = if s.held_at.is_none() {
                        a.hold_at
                    } else if let (Some(l), None) = (a.land_at, s.landed_at) {
                        l
                    } else {
                        // Nothing left to do for this decision.
                        s = self.cv.wait(s).unwrap_or_else(|p| p.into_inner());
                        continue;
                    };
                    // Sleep on the loop's clock: a simulated clock wakes us when it passes the
                    // deadline; every clock returns within a short wall-clock slice, so a
                    // disarm or quit is noticed soon after.
                    drop(s);
                    self.clock.sleep_until(next);
                    s = self.lock();
                }
            }
        }
    }
}

/// Runs one episode of the decision loop, every timeout on `clock` (see the module docs).
///
/// `cancel` ends the loop (holding) before the next step, or during a frame wait, when set.
#[allow(clippy::too_many_arguments)]
pub fn run_episode<P, F, S, V>(
    policy: &mut P,
    frames: &mut F,
    sink: &S,
    vehicle: &V,
    mission: &Mission,
    limits: &LoopLimits,
    clock: &dyn Clock,
    cancel: &AtomicBool,
) -> Result<LoopReport, LoopError>
where
    P: Policy,
    F: FrameSource,
    S: MotionSink,
    V: VehicleStateSource,
{
    if limits.decision_timeout.is_zero() || limits.max_steps == 0 || limits.max_steps > MAX_EPISODE_STEPS {
        return Err(LoopError::Limits(format!(
            "decision_timeout must be > 0 and max_steps in 1..={MAX_EPISODE_STEPS} (got {:?}, {})",
            limits.decision_timeout, limits.max_steps
        )));
    }
    // Validate the description once, before flying.
    UserTurn::new(DirectionHint::StraightAhead, &mission.description)?;
    if limits.stall_land_timeout.is_some_and(|d| d.is_zero()) {
        return Err(LoopError::Limits("stall_land_timeout must be > 0 (or None: never land)".into()));
    }
    policy.begin_episode();
    let watchdog = Watchdog::new(clock);
    std::thread::scope(|scope| {
        scope.spawn(|| watchdog.run(sink));
        let r = episode_body(policy, frames, sink, vehicle, mission, limits, cancel, &watchdog);
        watchdog.quit();
        r
    })
}

#[allow(clippy::too_many_arguments)]
fn episode_body<P: Policy, F: FrameSource, S: MotionSink, V: VehicleStateSource>(
    policy: &mut P,
    frames: &mut F,
    sink: &S,
    vehicle: &V,
    mission: &Mission,
    limits: &LoopLimits,
    cancel: &AtomicBool,
    watchdog: &Watchdog<'_>,
) -> Result<LoopReport, LoopError> {
    let clock = watchdog.clock;
    let mut steps = Vec::with_capacity(limits.max_steps as usize);
    let mut frame_timeouts = 0u32;
    let mut missed = 0u32;
    let start = vehicle.vehicle_state()?.pose.position;
    // Every step is kept when the vehicle side fails mid-flight: the log says what happened.
    let mut fly = || -> Result<EndReason, SinkOrLoop> {
        let end = loop {
            if cancel.load(Ordering::Relaxed) {
                sink.hold()?;
                break EndReason::Cancelled;
            }
            if steps.len() as u32 >= limits.max_steps {
                sink.hold()?;
                break EndReason::StepLimit;
            }
            let state = vehicle.vehicle_state()?;
            let hint = DirectionHint::from_offset(mission.target - state.pose.position, state.pose.yaw_rad)
                .unwrap_or(DirectionHint::StraightAhead);
            let turn = UserTurn::new(hint, &mission.description)?;
            let step = steps.len() as u32;
            // Wait for a fresh frame on the loop's clock: short wall-clock waits on the frame
            // source (it wakes at once when a frame comes), re-reading the clock between them.
            let frame_deadline = clock.now() + limits.frame_timeout;
            let got = loop {
                let slice = frame_deadline.saturating_sub(clock.now()).min(FRAME_WAIT_SLICE);
                let r = frames.latest(slice, |view| {
                    let obs = Observation::from_frame(view, &turn);
                    let (t0, c0) = (Instant::now(), clock.now());
                    let land_at = limits.stall_land_timeout.map(|l| c0 + limits.decision_timeout + l);
                    watchdog.arm(c0 + limits.decision_timeout, land_at);
                    let out = policy.decide(&obs);
                    let took = Decided {
                        wall: t0.elapsed(),
                        started: c0,
                        clock: clock.now().saturating_sub(c0),
                        fired: watchdog.disarm(),
                    };
                    (view.header().seq, out.map_err(|e| e.to_string()), took)
                });
                match r {
                    Ok(None) if clock.now() < frame_deadline && !cancel.load(Ordering::Relaxed) => {
                        if let Some(why) = vehicle.link_lost() {
                            return Err(SinkOrLoop::Sink(SinkError(format!("while waiting for a frame: {why}"))));
                        }
                        continue;
                    }
                    r => break r,
                }
            };
            let (seq, out, took) = match got {
                Ok(Some(x)) => x,
                // Cancelled while waiting: the top of the loop holds and ends.
                Ok(None) if cancel.load(Ordering::Relaxed) => continue,
                Ok(None) => {
                    frame_timeouts += 1;
                    missed += 1;
                    sink.hold()?;
                    if missed >= limits.max_missed_frames.max(1) {
                        break EndReason::CameraLost;
                    }
                    continue;
                }
                Err(FrameSourceError::Ipc { service, what }) => {
                    sink.hold()?;
                    return Err(SinkOrLoop::Loop(LoopError::Frames(FrameSourceError::Ipc { service, what })));
                }
                Err(e) => {
                    tracing::warn!("{e}");
                    sink.hold()?;
                    let seq = match e {
                        FrameSourceError::Invalid { seq, .. } | FrameSourceError::Layout { seq, .. } => Some(seq),
                        _ => None,
                    };
                    steps.push(StepRecord {
                        step,
                        frame_seq: seq,
                        state,
                        hint,
                        decision: None,
                        decision_ms: 0.0,
                        decision_started_s: clock.now().as_secs_f64(),
                        decision_clock_ms: 0.0,
                        held_at_s: None,
                        landed_at_s: None,
                        timings: None,
                        outcome: StepOutcome::FrameRejected,
                    });
                    continue;
                }
            };
            missed = 0;
            let Decided { wall, started, clock: took_clock, fired } = took;
            if let Some(e) = fired.sink_error {
                return Err(SinkOrLoop::Sink(e));
            }
            // Late and stalled by the clock, whether or not the watchdog got to act first (a
            // simulated clock can pass both deadlines while the policy runs).
            let late = fired.held_at.is_some() || took_clock > limits.decision_timeout;
            let stalled = fired.landed_at.is_some()
                || limits.stall_land_timeout.is_some_and(|l| took_clock > limits.decision_timeout + l);
            let mut rec = StepRecord {
                step,
                frame_seq: Some(seq),
                state,
                hint,
                decision: None,
                decision_ms: wall.as_secs_f64() * 1e3,
                decision_started_s: started.as_secs_f64(),
                decision_clock_ms: took_clock.as_secs_f64() * 1e3,
                held_at_s: fired.held_at.map(|t| t.as_secs_f64()),
                landed_at_s: fired.landed_at.map(|t| t.as_secs_f64()),
                timings: None,
                outcome: StepOutcome::PolicyFailed,
            };
            if stalled {
                if let Ok(o) = &out {
                    rec.decision = Some(o.decision);
                    rec.timings = Some(o.timings);
                }
                if fired.landed_at.is_none() {
                    if fired.held_at.is_none() {
                        sink.hold()?;
                    }
                    sink.land()?;
                }
                tracing::warn!(step, clock_ms = rec.decision_clock_ms, "policy stalled: landed");
                rec.outcome = StepOutcome::StalledLanded;
                steps.push(rec);
                break EndReason::PolicyStalled;
            }
            let fired = fired.held_at.is_some();
            match out {
                Err(e) => {
                    tracing::warn!(step, "policy failed: {e}");
                    if !fired {
                        sink.hold()?;
                    }
                }
                Ok(o) => {
                    rec.decision = Some(o.decision);
                    rec.timings = Some(o.timings);
                    if late {
                        if !fired {
                            sink.hold()?;
                        }
                        rec.outcome = StepOutcome::DeadlineMissed;
                    } else if o.decision.is_stop() {
                        sink.land()?;
                        rec.outcome = StepOutcome::Landed;
                        steps.push(rec);
                        break EndReason::Landed;
                    } else {
                        let m = MotionPrimitive::new(state.pose, &o.decision.action());
                        let off = m.target_position - start;
                        if m.target_position.altitude() > limits.max_altitude_m
                            || off.horizontal_norm() > limits.geofence_radius_m
                        {
                            sink.hold()?;
                            rec.outcome = StepOutcome::LimitRejected;
                        } else {
                            sink.submit(&m)?;
                            let settled = sink.wait_settled(limits.settle_timeout)?;
                            rec.outcome = StepOutcome::Moved { settled };
                        }
                    }
                }
            }
            steps.push(rec);
        };
        Ok(end)
    };
    let (end, vehicle_error) = match fly() {
        Ok(end) => (end, None),
        Err(SinkOrLoop::Sink(e)) => {
            // The vehicle ended the mission (disarmed, left external control, link lost):
            // a flight outcome, reported with the steps flown.
            tracing::warn!("the vehicle ended the mission: {e}");
            (EndReason::VehicleEnded, Some(e.0))
        }
        Err(SinkOrLoop::Loop(e)) => return Err(e),
    };
    Ok(LoopReport { steps, end, frames: frames.stats(), frame_timeouts, clock: clock.name(), vehicle_error })
}

/// How one decision went: its wall and clock durations and what the watchdog did meanwhile.
struct Decided {
    wall: Duration,
    started: Duration,
    clock: Duration,
    fired: Fired,
}
