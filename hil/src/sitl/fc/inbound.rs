//! What arrives from the companion computer: setpoints, commands, announced primitives.

use super::{Action, FlightController, Output, Phase};
use crate::sitl::config::Flavour;
use crate::sitl::rules::{decision_for, Mode, EKF_ORIGIN, SUBSTEP_MS};
use aerodpo_bridge::dialect as mav;
use aerodpo_core::{Decision, Ned};
use aerodpo_runtime::bridge_sink::ANNOUNCE_COMMAND;
use aerodpo_sim::{PrimitiveTracker, Setpoint};

impl FlightController {
    fn stream_warm(&self) -> bool {
        // > 2 Hz for > 1 s: at least 3 setpoints in the last second, the first of them a
        // second or more after the oldest one we still remember.
        let recent: Vec<u64> = self.sp_times.iter().copied().filter(|&t| t + 1000 >= self.now_ms).collect();
        let span_ok = self.sp_times.front().is_some_and(|&t0| self.now_ms >= t0 + 1000);
        recent.len() > 2 && span_ok
    }

    pub(super) fn handle(&mut self, m: mav::MavMessage) {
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
        self.sp_prev_sim = Some(self.now_ms);
        self.out.push_back(Output::SetpointAccepted);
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
                    self.send(mav::MavMessage::GPS_GLOBAL_ORIGIN(o));
                }
                if c.param1 as u32 == 242 {
                    // Home: the local origin, on the ground under the map origin.
                    self.send(mav::MavMessage::HOME_POSITION(mav::HOME_POSITION_DATA {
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
        self.out.push_back(Output::MissionStarted);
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
        self.out.push_back(Output::ActionBegan);
        self.answered_last = false;
        self.action = Some(Action {
            tracker: PrimitiveTracker::new(prim),
            primitive: prim,
            substeps: 0,
            params,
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
}
