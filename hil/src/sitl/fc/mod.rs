//! The flight controller the endpoint imitates, as a pure state machine: no socket, no
//! camera, no wall clock. MAVLink messages go in through [`FlightController::receive`],
//! simulated time through [`FlightController::tick`] (20 ms each); what it does comes out,
//! in order, from [`FlightController::next_output`]: messages to send, frames to render,
//! the start and end of each action and each accepted setpoint (so the caller can measure
//! them on its own clock). The world's episode lives inside it: announced primitives step
//! it.
//!
//! Why ~600 lines: the state machine's fields, its public face and its core transitions
//! (tick, failsafes, landing, the running action) are one type; what arrives and what goes out
//! are already in [`inbound`] and [`link`].
//!
//! [`inbound`] handles what arrives (setpoints, commands, announced primitives), [`link`]
//! composes what goes out (heartbeat, telemetry, health, texts, acknowledgements).

mod inbound;
mod link;

use super::config::{Drive, Flavour, SitlConfig, Speed};
use super::record::{Event, FinalState, Quantiles, Samples, SitlRecord, SitlStats, Touchdown};
use super::rules::{
    disarm_after_touchdown_ms, guided_timeout, land_rate_mps, pilot_climb_rate_mps, Mode, GUID_TIMEOUT_MS,
    OFFBOARD_LOSS_MS, SUBSTEP_MS,
};
use aerodpo_bridge::dialect as mav;
use aerodpo_core::{MotionPrimitive, Ned, Pose};
use aerodpo_runtime::bridge_sink::ANNOUNCE_COMMAND;
use aerodpo_sim::{EndReason, Episode, PrimitiveTracker, Setpoint, Status};
use std::collections::VecDeque;

/// The parts of [`SitlConfig`] the flight controller obeys.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FcConfig {
    /// Autopilot flavour.
    pub flavour: Flavour,
    /// What flies the actions.
    pub drive: Drive,
    /// After an offboard-loss hold, land after this long, s.
    pub loss_land_s: f64,
    /// Simulated seconds from boot until the EKF has a position estimate, s.
    pub position_after_s: f64,
    /// ArduPilot flavour: the RC throttle stick, µs.
    pub rc_throttle_us: f32,
    /// Camera rate on simulated time, Hz; `None` in lockstep (one frame per step).
    pub camera_hz: Option<f64>,
}

impl FcConfig {
    /// What `cfg` asks of the flight controller.
    pub fn of(cfg: &SitlConfig) -> FcConfig {
        FcConfig {
            flavour: cfg.flavour,
            drive: cfg.drive,
            loss_land_s: cfg.loss_land_s,
            position_after_s: cfg.position_after_s,
            rc_throttle_us: cfg.rc_throttle_us,
            camera_hz: match cfg.speed {
                Speed::Factor(_) => Some(cfg.camera_hz),
                Speed::Lockstep => None,
            },
        }
    }
}

/// What the flight controller does, in the order it does it.
// Most outputs are messages, and the queue is drained after every call (a handful at a
// time): boxing them would allocate per message at 50 Hz for nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum Output {
    /// A message to the companion computer.
    Mavlink(mav::MavMessage),
    /// Render the cameras at the current state and publish the frame.
    Frame,
    /// The first frame of the mission is about to go out.
    MissionStarted,
    /// An announced primitive began.
    ActionBegan,
    /// The running primitive finished (`why`), at step `step` and simulated time `t_s`.
    ActionFinished {
        /// Steps of the episode so far.
        step: u32,
        /// Simulated time, s.
        t_s: f64,
        /// Why it finished.
        why: &'static str,
    },
    /// A setpoint was accepted.
    SetpointAccepted,
}

/// Where the mission is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Before the first frame: arming, mode, take-off.
    Preflight,
    /// A frame is out; the world waits for the decision.
    Await,
    /// An action runs.
    Acting,
    /// The episode is over.
    Ended,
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

struct Action {
    tracker: PrimitiveTracker,
    primitive: MotionPrimitive,
    substeps: u32,
    params: [f32; 7],
    sim_start_ms: u64,
}

/// The emulated autopilot with the world's episode inside.
pub struct FlightController {
    cfg: FcConfig,
    ep: Episode,
    now_ms: u64,
    boot_offset_ms: u32,
    armed: bool,
    mode: Mode,
    phase: Phase,
    action: Option<Action>,
    last_sp: Option<(u64, Setpoint, bool)>,
    sp_times: VecDeque<u64>,
    sp_prev_sim: Option<u64>,
    ever_sp: bool,
    answered_last: bool,
    sp_offset_ms: Option<i64>,
    sp_stamp_sim_ms: u64,
    loss_hold_since: Option<u64>,
    landing: Option<Landing>,
    touchdown: Option<Touchdown>,
    last_hb_ms: Option<u64>,
    last_frame_sim: u64,
    events: Vec<Event>,
    stats: SitlStats,
    step_sim_s: Vec<f64>,
    jitter_ms: Vec<f64>,
    /// A STATUSTEXT queued to follow an ACK: (due, simulated ms).
    pending_text: Option<(u64, &'static str)>,
    last_prearm_text_ms: Option<u64>,
    out: VecDeque<Output>,
}

/// What the caller measured on the wall clock, for the record.
#[derive(Debug, Clone, Default)]
pub struct WallSamples {
    /// Per step, announcement to completion, ms.
    pub step_world_ms: Vec<f64>,
    /// Step end to step end, ms.
    pub step_wall_ms: Vec<f64>,
    /// Setpoint inter-arrival, ms.
    pub interval_wall_ms: Vec<f64>,
    /// The whole run, s.
    pub wall_time_s: f64,
}

impl FlightController {
    /// On the pad (disarmed, manual mode) at simulated time 0, before the episode's first step.
    pub fn new(cfg: FcConfig, ep: Episode) -> FlightController {
        FlightController {
            cfg,
            ep,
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
            ever_sp: false,
            answered_last: false,
            sp_offset_ms: None,
            sp_stamp_sim_ms: 0,
            loss_hold_since: None,
            landing: None,
            touchdown: None,
            last_hb_ms: None,
            last_frame_sim: 0,
            events: Vec::new(),
            stats: SitlStats::default(),
            step_sim_s: Vec::new(),
            jitter_ms: Vec::new(),
            pending_text: None,
            last_prearm_text_ms: None,
            out: VecDeque::new(),
        }
    }

    /// Handles one message from the companion computer.
    pub fn receive(&mut self, m: mav::MavMessage) {
        self.handle(m);
    }

    /// The next thing to do, oldest first.
    pub fn next_output(&mut self) -> Option<Output> {
        self.out.pop_front()
    }

    /// While simulated time is frozen: keep the link alive (same stamps).
    pub fn keep_alive(&mut self) {
        self.send_heartbeat();
        self.send_state();
    }

    /// The frame (and the answer to the last primitive) again: either may have been lost.
    pub fn repeat_frame(&mut self) {
        self.publish_frame();
        if self.answered_last {
            self.ack(ANNOUNCE_COMMAND, mav::MavResult::MAV_RESULT_ACCEPTED);
        }
    }

    /// The endpoint stops: a vehicle under external control lands.
    pub fn shut_down(&mut self) {
        if self.armed && self.mode == Mode::External {
            self.status_text(mav::MavSeverity::MAV_SEVERITY_WARNING, "Endpoint stopping: landing");
            self.set_mode(Mode::Land, "endpoint stopping");
        }
    }

    /// Simulated time since start, ms.
    pub fn now_ms(&self) -> u64 {
        self.now_ms
    }

    /// Where the mission is.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The flight mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Whether the motors are armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The world's episode.
    pub fn episode(&self) -> &Episode {
        &self.ep
    }

    /// The events so far.
    pub fn events(&self) -> &[Event] {
        &self.events
    }

    /// The landing's touchdown, once there was one.
    pub fn touchdown(&self) -> Option<Touchdown> {
        self.touchdown
    }

    /// The counters, for the caller to add its own (frames, faults, lockstep releases).
    pub fn stats_mut(&mut self) -> &mut SitlStats {
        &mut self.stats
    }

    /// The autopilot still flying on its own: a landing, or a failsafe hold that lands.
    pub fn autopilot_busy(&self) -> bool {
        self.armed
            && (self.mode == Mode::Land
                || (self.mode == Mode::Loiter && self.landing.is_some())
                || (self.mode == Mode::Hold && self.loss_hold_since.is_some()))
    }

    /// When the latest setpoint was sent, on our simulated clock (the bridge's stamp mapped
    /// back); `None` before the first setpoint.
    pub fn stream_stamp_ms(&self) -> Option<u64> {
        self.ever_sp.then_some(self.sp_stamp_sim_ms)
    }

    /// The record of the run, with what the caller measured on the wall clock.
    pub fn into_record(self, wall: WallSamples) -> SitlRecord {
        let mut stats = self.stats.clone();
        stats.sim_time_s = self.now_ms as f64 / 1e3;
        stats.wall_time_s = wall.wall_time_s;
        stats.step_world_wall_ms = Quantiles::of(&wall.step_world_ms);
        stats.step_wall_ms = Quantiles::of(&wall.step_wall_ms);
        stats.step_sim_s = Quantiles::of(&self.step_sim_s);
        stats.setpoint_jitter_sim_ms = Quantiles::of(&self.jitter_ms);
        stats.setpoint_interval_wall_ms = Quantiles::of(&wall.interval_wall_ms);
        let final_state =
            FinalState { armed: self.armed, mode: self.mode.label(self.cfg.flavour).into(), pose: self.pose() };
        SitlRecord {
            result: self.ep.result(),
            trajectory: self.ep.trajectory().to_vec(),
            events: self.events,
            stats,
            final_state,
            touchdown: self.touchdown,
            samples: Samples {
                step_world_wall_ms: wall.step_world_ms,
                step_wall_ms: wall.step_wall_ms,
                step_sim_s: self.step_sim_s,
                setpoint_jitter_sim_ms: self.jitter_ms,
                setpoint_interval_wall_ms: wall.interval_wall_ms,
            },
        }
    }

    fn boot_ms(&self) -> u32 {
        self.boot_offset_ms.wrapping_add(self.now_ms as u32)
    }

    /// Records `what` as an event at the current simulated time and step.
    pub fn event(&mut self, what: String) {
        tracing::info!(t_s = self.now_ms as f64 / 1e3, step = self.ep.steps(), "{what}");
        self.events.push(Event { t_s: self.now_ms as f64 / 1e3, step: self.ep.steps(), what });
    }

    /// The vehicle's pose: the episode's, or the landing's once a LAND began.
    pub fn pose(&self) -> Pose {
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

    fn position_estimate(&self) -> bool {
        self.now_ms as f64 / 1e3 >= self.cfg.position_after_s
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

    /// Advances simulated time by one sub-step ([`SUBSTEP_MS`]): failsafes, landing, the
    /// running action, telemetry at 50 Hz, heartbeat and health at 1 Hz, queued texts and
    /// (when the camera runs on simulated time) frames.
    pub fn tick(&mut self) {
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
            self.send(mav::MavMessage::SYSTEM_TIME(mav::SYSTEM_TIME_DATA { time_unix_usec: 0, time_boot_ms: t }));
            self.send_health();
        }
        if let Some((due, text)) = self.pending_text {
            if self.now_ms >= due {
                self.pending_text = None;
                self.status_text(mav::MavSeverity::MAV_SEVERITY_CRITICAL, text);
            }
        }
        // The camera at its rate when time is not locked to the decisions.
        if let Some(hz) = self.cfg.camera_hz {
            let period = (1e3 / hz.max(0.1)) as u64;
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

    fn finish_action(&mut self, why: &'static str) {
        let Some(a) = self.action.take() else { return };
        let _ = self.ep.end_action();
        self.step_sim_s.push(self.now_ms.saturating_sub(a.sim_start_ms) as f64 / 1e3);
        tracing::debug!(step = self.ep.steps(), why, "action finished");
        self.out.push_back(Output::ActionFinished { step: self.ep.steps(), t_s: self.now_ms as f64 / 1e3, why });
        // Final state first, then the frame, then the answer: the runtime reads all three in order.
        self.send_state();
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
        self.last_frame_sim = self.now_ms;
        self.out.push_back(Output::Frame);
    }
}
