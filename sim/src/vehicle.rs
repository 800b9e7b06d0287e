//! The multirotor: a point mass with a body radius, yaw, and speed, acceleration
//! and yaw-rate limits, integrated at a fixed sub-step.
//!
//! It is driven by [`Setpoint`]s, one per sub-step — either produced by a
//! [`PrimitiveTracker`] from one action's [`MotionPrimitive`] (in-process
//! episodes) or streamed from outside (the HIL's MAVLink position/velocity
//! setpoints). Both paths run the very same [`VehicleState::integrate`], so an
//! external driver that streams the tracker's setpoints reproduces an
//! in-process episode bit for bit.

use crate::geometry::{to_ned, to_v3, V3};
use aerodpo_core::{wrap_angle, MotionPrimitive, Ned, Pose};
use serde::{Deserialize, Serialize};

/// Physical limits of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VehicleParams {
    /// Body radius used for collision, m.
    pub radius_m: f32,
    /// Speed limit (3-D), m/s.
    pub max_speed_mps: f32,
    /// Acceleration limit, m/s².
    pub max_accel_mps2: f32,
    /// Yaw-rate limit, rad/s.
    pub max_yaw_rate_rps: f32,
    /// Integration sub-step, s.
    pub dt_s: f32,
    /// Largest horizontal gust acceleration drawn per step, m/s².
    pub gust_mps2: f32,
    /// An action that has not settled after this long is ended where it is, s.
    pub max_action_time_s: f32,
}

impl Default for VehicleParams {
    fn default() -> Self {
        VehicleParams {
            radius_m: 0.4,
            max_speed_mps: aerodpo_core::motion::MAX_TRANSLATE_SPEED_MPS,
            max_accel_mps2: 2.0,
            max_yaw_rate_rps: 1.2,
            dt_s: 0.02,
            gust_mps2: 0.08,
            max_action_time_s: 20.0,
        }
    }
}

/// The integrated state (z-up internally; NED accessors).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VehicleState {
    /// Position (z-up frame), m.
    pub pos: [f32; 3],
    /// Velocity (z-up frame), m/s.
    pub vel: [f32; 3],
    /// Heading, rad, clockwise from north.
    pub yaw_rad: f32,
}

/// What the vehicle is asked to do during one sub-step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Setpoint {
    /// Position to go to (NED), if any.
    pub position: Option<Ned>,
    /// Velocity (NED, m/s): the command when no position is given, a feed-forward otherwise.
    pub velocity: Option<Ned>,
    /// Heading to turn to, rad, if any.
    pub yaw_rad: Option<f32>,
}

impl Setpoint {
    /// Hold the current position and heading.
    pub const HOLD: Setpoint = Setpoint { position: None, velocity: Some(Ned::ZERO), yaw_rad: None };
}

impl VehicleState {
    /// At rest at a pose.
    pub fn at(pose: Pose) -> Self {
        let p = to_v3(pose.position);
        VehicleState { pos: p.into(), vel: [0.0; 3], yaw_rad: wrap_angle(pose.yaw_rad) }
    }
    /// Pose (NED).
    pub fn pose(&self) -> Pose {
        Pose { position: to_ned(V3::from(self.pos)), yaw_rad: self.yaw_rad }
    }
    /// Velocity (NED).
    pub fn velocity(&self) -> Ned {
        to_ned(V3::from(self.vel))
    }
    pub(crate) fn p(&self) -> V3 {
        V3::from(self.pos)
    }

    /// Integrates one sub-step of `params.dt_s` towards `sp`, with an external
    /// horizontal acceleration `gust` (z-up, m/s²).
    ///
    /// Translation: the desired velocity points at the position setpoint with the
    /// largest speed that can still brake in time (`√(2·0.8·a·d)`, also at most
    /// `d/dt` and the speed limit), plus the velocity feed-forward; the actual
    /// velocity moves towards it by at most `a·dt` (the vehicle cannot stop instantly).
    pub fn integrate(&mut self, sp: &Setpoint, gust: V3, params: &VehicleParams) {
        let dt = params.dt_s;
        if let Some(y) = sp.yaw_rad {
            let e = wrap_angle(y - self.yaw_rad);
            let lim = params.max_yaw_rate_rps * dt;
            self.yaw_rad = wrap_angle(self.yaw_rad + e.clamp(-lim, lim));
        }
        let p = self.p();
        let v = V3::from(self.vel);
        let ff = sp.velocity.map(to_v3).unwrap_or(V3::ZERO);
        let mut v_des = match sp.position {
            Some(target) => {
                let e = to_v3(target) - p;
                let d = e.length();
                if d > 1e-6 {
                    let s = (2.0 * 0.8 * params.max_accel_mps2 * d).sqrt().min(d / dt).min(params.max_speed_mps);
                    e * (s / d) + ff
                } else {
                    ff
                }
            }
            None => ff,
        };
        let sp_len = v_des.length();
        if sp_len > params.max_speed_mps {
            v_des *= params.max_speed_mps / sp_len;
        }
        let mut dv = v_des - v;
        let lim = params.max_accel_mps2 * dt;
        let dl = dv.length();
        if dl > lim {
            dv *= lim / dl;
        }
        let v_new = v + dv + gust * dt;
        self.vel = v_new.into();
        self.pos = (p + v_new * dt).into();
    }
}

/// Phase of a [`PrimitiveTracker`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TrackPhase {
    /// Turning in place to the primitive's heading.
    Turn,
    /// Translating to the primitive's position.
    Translate,
    /// Settled at the target: hovering.
    Done,
}

/// Turns one action's [`MotionPrimitive`] into per-sub-step setpoints: turn to the
/// new heading holding position, then fly to the target position, then hover.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PrimitiveTracker {
    /// The primitive being executed.
    pub primitive: MotionPrimitive,
    /// Where the tracker is.
    pub phase: TrackPhase,
}

/// Heading error below which the turn is complete, rad.
const YAW_DONE_RAD: f32 = 1e-3;
/// Position error below which the translation is complete, m.
const POS_DONE_M: f32 = 0.01;
/// Speed below which the vehicle counts as settled, m/s.
const VEL_DONE_MPS: f32 = 0.02;

impl PrimitiveTracker {
    /// A tracker at the start of `primitive`.
    pub fn new(primitive: MotionPrimitive) -> Self {
        PrimitiveTracker { primitive, phase: TrackPhase::Turn }
    }

    /// The setpoint for the next sub-step given the vehicle state (advances the phase).
    pub fn setpoint(&mut self, state: &VehicleState) -> Setpoint {
        let m = &self.primitive;
        if self.phase == TrackPhase::Turn && wrap_angle(m.target_yaw_rad - state.yaw_rad).abs() < YAW_DONE_RAD {
            self.phase = TrackPhase::Translate;
        }
        if self.phase == TrackPhase::Translate {
            let e = (to_v3(m.target_position) - state.p()).length();
            if e < POS_DONE_M && V3::from(state.vel).length() < VEL_DONE_MPS {
                self.phase = TrackPhase::Done;
            }
        }
        match self.phase {
            TrackPhase::Turn => {
                Setpoint { position: Some(m.start.position), velocity: None, yaw_rad: Some(m.target_yaw_rad) }
            }
            TrackPhase::Translate | TrackPhase::Done => {
                Setpoint { position: Some(m.target_position), velocity: None, yaw_rad: Some(m.target_yaw_rad) }
            }
        }
    }

    /// True once settled.
    pub fn done(&self) -> bool {
        self.phase == TrackPhase::Done
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerodpo_core::Action;

    #[test]
    fn executes_primitive_without_overshoot_and_within_limits() {
        let params = VehicleParams { gust_mps2: 0.0, ..Default::default() };
        let start = Pose { position: Ned::new(0.0, 0.0, -10.0), yaw_rad: 0.0 };
        let m = MotionPrimitive::new(start, &Action { forward_m: 5.0, down_m: -2.0, yaw_rad: 0.2 });
        let mut s = VehicleState::at(start);
        let mut tr = PrimitiveTracker::new(m);
        let mut max_speed = 0.0f32;
        let mut steps = 0;
        let mut prev = s.velocity();
        while !tr.done() {
            let sp = tr.setpoint(&s);
            s.integrate(&sp, V3::ZERO, &params);
            let v = s.velocity();
            max_speed = max_speed.max(v.norm());
            assert!((v - prev).norm() <= params.max_accel_mps2 * params.dt_s + 1e-4, "acceleration limited");
            prev = v;
            steps += 1;
            assert!(steps < 2000);
        }
        assert!(max_speed <= 1.0 + 1e-5);
        let end = s.pose();
        assert!((end.position - m.target_position).norm() < 0.02);
        assert!((end.yaw_rad - m.target_yaw_rad).abs() < 2e-3);
        // 5.4 m at 1 m/s with accelerations: a bit over 5.4 s plus the turn.
        let t = steps as f32 * params.dt_s;
        assert!(t > 5.4 && t < 8.0, "{t}");
    }

    #[test]
    fn velocity_setpoints_drive_the_same_integrator() {
        let params = VehicleParams::default();
        let mut s = VehicleState::at(Pose::default());
        let sp = Setpoint { position: None, velocity: Some(Ned::new(0.5, 0.0, 0.0)), yaw_rad: None };
        for _ in 0..100 {
            s.integrate(&sp, V3::ZERO, &params);
        }
        assert!((s.velocity().north - 0.5).abs() < 1e-5);
        assert!(s.pose().position.north > 0.8 && s.pose().position.north < 1.0);
    }
}
