//! Setpoints and motion targets.
//!
//! The only frames sent are `MAV_FRAME_LOCAL_NED` (1) for position + yaw and
//! `MAV_FRAME_BODY_NED` (8) for velocity + yaw rate: PX4 accepts only 1 and 8, ArduCopter
//! accepts 1, 7, 8, 9 and *stops* guided control on anything else. In BODY_NED the velocity
//! is rotated by yaw only; `down` stays down.

use aerodpo_core::{wrap_angle, MotionPrimitive, Ned, Pose};
use mavlink::dialects::ardupilotmega as mav;
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// `type_mask` for position + yaw (velocity, acceleration and yaw rate ignored).
pub const TYPE_MASK_POSITION_YAW: u16 = 0x09F8;
/// `type_mask` for velocity + yaw rate (position, acceleration and yaw ignored).
pub const TYPE_MASK_VELOCITY_YAW_RATE: u16 = 0x05C7;
/// `MAV_FRAME_LOCAL_NED`.
pub const FRAME_LOCAL_NED: u8 = 1;
/// `MAV_FRAME_BODY_NED`.
pub const FRAME_BODY_NED: u8 = 8;

/// A body-frame velocity command (BODY_NED: forward/right rotated by yaw only, down is down).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct BodyVelocity {
    /// Forward, m/s.
    pub forward_mps: f32,
    /// Right, m/s.
    pub right_mps: f32,
    /// Down, m/s (negative climbs).
    pub down_mps: f32,
    /// Yaw rate, rad/s, positive turns right (clockwise from above).
    pub yaw_rate_rps: f32,
}

impl BodyVelocity {
    /// The velocity in NED for a vehicle heading `yaw_rad`.
    pub fn to_ned(&self, yaw_rad: f32) -> Ned {
        let (s, c) = yaw_rad.sin_cos();
        Ned::new(self.forward_mps * c - self.right_mps * s, self.forward_mps * s + self.right_mps * c, self.down_mps)
    }

    /// The body velocity of an NED velocity for a vehicle heading `yaw_rad`.
    pub fn from_ned(v: Ned, yaw_rad: f32, yaw_rate_rps: f32) -> Self {
        let (s, c) = yaw_rad.sin_cos();
        BodyVelocity {
            forward_mps: v.north * c + v.east * s,
            right_mps: -v.north * s + v.east * c,
            down_mps: v.down,
            yaw_rate_rps,
        }
    }
}

/// One SET_POSITION_TARGET_LOCAL_NED, before addressing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Setpoint {
    /// Position + yaw in LOCAL_NED.
    Position {
        /// Position, m.
        position: Ned,
        /// Heading, rad, clockwise from north.
        yaw_rad: f32,
    },
    /// Velocity + yaw rate in BODY_NED.
    BodyVelocity(BodyVelocity),
}

impl Setpoint {
    /// The `type_mask` this setpoint is sent with.
    pub fn type_mask(&self) -> u16 {
        match self {
            Setpoint::Position { .. } => TYPE_MASK_POSITION_YAW,
            Setpoint::BodyVelocity(_) => TYPE_MASK_VELOCITY_YAW_RATE,
        }
    }

    /// The `coordinate_frame` this setpoint is sent in.
    pub fn frame(&self) -> u8 {
        match self {
            Setpoint::Position { .. } => FRAME_LOCAL_NED,
            Setpoint::BodyVelocity(_) => FRAME_BODY_NED,
        }
    }

    /// The MAVLink message for `target_system`/`target_component`, stamped `time_boot_ms`.
    #[allow(deprecated)] // MAV_FRAME_BODY_NED is deprecated in the XML but is the one both stacks accept.
    pub fn to_message(&self, time_boot_ms: u32, target_system: u8, target_component: u8) -> mav::MavMessage {
        let mut d = mav::SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms,
            target_system,
            target_component,
            type_mask: mav::PositionTargetTypemask::from_bits_retain(self.type_mask()),
            ..Default::default()
        };
        match *self {
            Setpoint::Position { position, yaw_rad } => {
                d.coordinate_frame = mav::MavFrame::MAV_FRAME_LOCAL_NED;
                d.x = position.north;
                d.y = position.east;
                d.z = position.down;
                d.yaw = yaw_rad;
            }
            Setpoint::BodyVelocity(v) => {
                d.coordinate_frame = mav::MavFrame::MAV_FRAME_BODY_NED;
                d.vx = v.forward_mps;
                d.vy = v.right_mps;
                d.vz = v.down_mps;
                d.yaw_rate = v.yaw_rate_rps;
            }
        }
        mav::MavMessage::SET_POSITION_TARGET_LOCAL_NED(d)
    }
}

/// What the runtime asks the streamer to fly.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MotionTarget {
    /// One AeroVLA action: turn, then translate at ≤ 1 m/s, then hover.
    Primitive(MotionPrimitive),
    /// Hold the position the vehicle is at when this target takes effect.
    Hold,
    /// Hold the given pose.
    HoldAt(Pose),
    /// Fly a body-frame velocity (expires after the decision timeout like every target).
    Velocity(BodyVelocity),
}

/// The time-parametrised trajectory of one [`MotionPrimitive`]: a yaw ramp at the yaw-rate
/// limit, then a straight line at ≤ 1 m/s (and within the speed limits), then hover.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionPlan {
    primitive: MotionPrimitive,
    turn_s: f32,
    translate_s: f32,
    yaw_delta: f32,
}

impl MotionPlan {
    /// Plans `primitive` under the given speed and yaw-rate limits.
    pub fn new(primitive: MotionPrimitive, max_h_mps: f32, max_v_mps: f32, max_yaw_rate_rps: f32) -> Self {
        let yaw_delta = wrap_angle(primitive.target_yaw_rad - primitive.start.yaw_rad);
        let yaw_delta = if yaw_delta.is_finite() { yaw_delta } else { 0.0 };
        let turn_s = yaw_delta.abs() / max_yaw_rate_rps.max(1e-3);
        let d = primitive.displacement();
        let speed = aerodpo_core::motion::MAX_TRANSLATE_SPEED_MPS;
        let translate_s =
            (d.norm() / speed).max(d.horizontal_norm() / max_h_mps.max(1e-3)).max(d.down.abs() / max_v_mps.max(1e-3));
        let translate_s = if translate_s.is_finite() { translate_s } else { 0.0 };
        MotionPlan { primitive, turn_s, translate_s, yaw_delta }
    }

    /// Total time until hover, s.
    pub fn duration(&self) -> Duration {
        Duration::from_secs_f32((self.turn_s + self.translate_s).clamp(0.0, 1e6))
    }

    /// The pose to be at `t` after the plan started.
    pub fn pose_at(&self, t: Duration) -> Pose {
        let t = t.as_secs_f32();
        let p = &self.primitive;
        if t < self.turn_s {
            let frac = t / self.turn_s;
            Pose { position: p.start.position, yaw_rad: wrap_angle(p.start.yaw_rad + self.yaw_delta * frac) }
        } else if t < self.turn_s + self.translate_s {
            let frac = (t - self.turn_s) / self.translate_s;
            Pose { position: p.start.position + p.displacement() * frac, yaw_rad: p.target_yaw_rad }
        } else {
            p.target_pose()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerodpo_core::Action;

    #[test]
    fn masks_and_frames() {
        let p = Setpoint::Position { position: Ned::new(1.0, 2.0, -3.0), yaw_rad: 0.5 };
        let mav::MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = p.to_message(7, 1, 1) else { panic!() };
        assert_eq!(d.type_mask.bits(), 0x09F8);
        assert_eq!(d.coordinate_frame as u8, 1);
        assert_eq!((d.x, d.y, d.z, d.yaw, d.time_boot_ms), (1.0, 2.0, -3.0, 0.5, 7));
        let v =
            Setpoint::BodyVelocity(BodyVelocity { forward_mps: 1.0, right_mps: 0.0, down_mps: 0.2, yaw_rate_rps: 0.1 });
        let mav::MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = v.to_message(7, 1, 1) else { panic!() };
        assert_eq!(d.type_mask.bits(), 0x05C7);
        assert_eq!(d.coordinate_frame as u8, 8);
        assert_eq!((d.vx, d.vz, d.yaw_rate), (1.0, 0.2, 0.1));
    }

    #[test]
    fn body_ned_rotation_round_trips() {
        let b = BodyVelocity { forward_mps: 1.0, right_mps: 0.5, down_mps: -0.3, yaw_rate_rps: 0.0 };
        let n = b.to_ned(1.0);
        let back = BodyVelocity::from_ned(n, 1.0, 0.0);
        assert!((back.forward_mps - 1.0).abs() < 1e-5 && (back.right_mps - 0.5).abs() < 1e-5);
        // Facing east, forward is east.
        let n = BodyVelocity { forward_mps: 1.0, ..Default::default() }.to_ned(std::f32::consts::FRAC_PI_2);
        assert!(n.north.abs() < 1e-6 && (n.east - 1.0).abs() < 1e-6);
    }

    #[test]
    fn plan_turns_then_translates_then_hovers() {
        let start = Pose { position: Ned::new(0.0, 0.0, -5.0), yaw_rad: 0.0 };
        let prim = MotionPrimitive::new(start, &Action { forward_m: 2.0, down_m: 0.0, yaw_rad: 0.2 });
        let plan = MotionPlan::new(prim, 2.0, 1.0, 0.4);
        // 0.5 s of turning, then 2 s of translation at 1 m/s.
        assert!((plan.duration().as_secs_f32() - 2.5).abs() < 1e-4);
        let mid_turn = plan.pose_at(Duration::from_millis(250));
        assert_eq!(mid_turn.position, start.position);
        assert!((mid_turn.yaw_rad - 0.1).abs() < 1e-5);
        let mid = plan.pose_at(Duration::from_millis(1500));
        assert!((mid.position.north - 0.2f32.cos()).abs() < 1e-4);
        assert_eq!(plan.pose_at(Duration::from_secs(10)), prim.target_pose());
    }
}
