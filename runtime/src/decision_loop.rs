//! The decision loop: frame + vehicle state → fuzzy direction → decision →
//! motion target, with a deadline.
//!
//! The loop never streams setpoints itself: the bridge behind [`MotionSink`]
//! owns the setpoint stream and keeps it alive at its own rate. A decision that
//! takes longer than `decision_timeout` makes a watchdog thread tell the sink to
//! hold *at the deadline* (while inference is still running), and the late
//! decision is thrown away. A stop decision (` LAND` or `00 49 49`) lands.

use crate::frames::{FrameSource, FrameSourceError, FrameStats};
use crate::policy::{Observation, Policy, StageTimings};
use aerodpo_core::{Decision, DirectionHint, MotionPrimitive, Ned, Pose, UserTurn, MAX_EPISODE_STEPS};
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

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
    /// Waits until the current primitive is finished; `Ok(false)` on timeout.
    fn wait_settled(&self, timeout: Duration) -> Result<bool, SinkError>;
}

/// Where the vehicle's pose and time come from.
pub trait VehicleStateSource {
    /// The latest state.
    fn vehicle_state(&self) -> Result<VehicleState, SinkError>;
}

/// The mission: a target and its description.
#[derive(Debug, Clone, PartialEq)]
pub struct Mission {
    /// Target position, local NED, m.
    pub target: Ned,
    /// Object description used in the prompt.
    pub description: String,
}

/// Limits of the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopLimits {
    /// Longest a decision may take before the vehicle holds.
    pub decision_timeout: Duration,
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
}

/// Why the loop could not go on at all.
#[derive(Debug, thiserror::Error)]
pub enum LoopError {
    /// The vehicle side failed.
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

/// Arms a deadline and holds the vehicle when it passes.
struct Watchdog {
    state: Mutex<WatchState>,
    cv: Condvar,
}

#[derive(Default)]
struct WatchState {
    deadline: Option<Instant>,
    fired: bool,
    quit: bool,
    hold_error: Option<SinkError>,
}

impl Watchdog {
    fn new() -> Self {
        Watchdog { state: Mutex::new(WatchState::default()), cv: Condvar::new() }
    }
    fn lock(&self) -> std::sync::MutexGuard<'_, WatchState> {
        // A poisoned lock only means a panic elsewhere; the state is plain data.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn arm(&self, deadline: Instant) {
        let mut s = self.lock();
        s.deadline = Some(deadline);
        s.fired = false;
        self.cv.notify_all();
    }
    /// Disarms; true when the deadline had fired.
    fn disarm(&self) -> (bool, Option<SinkError>) {
        let mut s = self.lock();
        s.deadline = None;
        (std::mem::take(&mut s.fired), s.hold_error.take())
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
            match s.deadline {
                None => s = self.cv.wait(s).unwrap_or_else(|p| p.into_inner()),
                Some(d) => {
                    let now = Instant::now();
                    if now >= d {
                        s.deadline = None;
                        s.fired = true;
                        drop(s);
                        let r = sink.hold();
                        s = self.lock();
                        if let Err(e) = r {
                            s.hold_error = Some(e);
                        }
                    } else {
                        s = self.cv.wait_timeout(s, d - now).unwrap_or_else(|p| p.into_inner()).0;
                    }
                }
            }
        }
    }
}

/// Runs one episode of the decision loop.
///
/// `cancel` ends the loop (holding) before the next step when set.
pub fn run_episode<P, F, S, V>(
    policy: &mut P,
    frames: &mut F,
    sink: &S,
    vehicle: &V,
    mission: &Mission,
    limits: &LoopLimits,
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
    policy.begin_episode();
    let watchdog = Watchdog::new();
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
    watchdog: &Watchdog,
) -> Result<LoopReport, LoopError> {
    let mut steps = Vec::with_capacity(limits.max_steps as usize);
    let mut frame_timeouts = 0u32;
    let mut missed = 0u32;
    let start = vehicle.vehicle_state()?.pose.position;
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
        let got = frames.latest(limits.frame_timeout, |view| {
            let obs = Observation::from_frame(view, &turn);
            let t0 = Instant::now();
            watchdog.arm(t0 + limits.decision_timeout);
            let out = policy.decide(&obs);
            let ms = t0.elapsed();
            let (fired, hold_err) = watchdog.disarm();
            (
                view.header().seq,
                out.map_err(|e| e.to_string()),
                ms,
                fired || ms > limits.decision_timeout,
                fired,
                hold_err,
            )
        });
        let (seq, out, took, late, fired, hold_err) = match got {
            Ok(Some(x)) => x,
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
                return Err(LoopError::Frames(FrameSourceError::Ipc { service, what }));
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
                    timings: None,
                    outcome: StepOutcome::FrameRejected,
                });
                continue;
            }
        };
        missed = 0;
        if let Some(e) = hold_err {
            return Err(LoopError::Sink(e));
        }
        let decision_ms = took.as_secs_f64() * 1e3;
        let mut rec = StepRecord {
            step,
            frame_seq: Some(seq),
            state,
            hint,
            decision: None,
            decision_ms,
            timings: None,
            outcome: StepOutcome::PolicyFailed,
        };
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
    Ok(LoopReport { steps, end, frames: frames.stats(), frame_timeouts })
}
