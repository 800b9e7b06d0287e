//! How one action is executed — the motion primitive shared by the world and
//! the firmware bridge: turn to ψ + Δψ; if |Δψ| < 0.25 rad translate by
//! `(fwd·cos ψ', fwd·sin ψ', down)` at ≤ 1 m/s; otherwise only change altitude;
//! then hover.

use crate::action::Action;
use crate::units::{wrap_angle, Ned, Pose};
use serde::{Deserialize, Serialize};

/// Turns at or above this magnitude (rad) do not translate horizontally.
pub const YAW_TRANSLATE_THRESHOLD_RAD: f32 = 0.25;
/// Translation speed limit while executing an action, m/s.
pub const MAX_TRANSLATE_SPEED_MPS: f32 = 1.0;

/// The target of one action, from the pose at which it was decided.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MotionPrimitive {
    /// Pose when the action was decided.
    pub start: Pose,
    /// Heading to turn to first, rad, in (−π, π].
    pub target_yaw_rad: f32,
    /// Position to reach after the turn.
    pub target_position: Ned,
    /// False when the turn was too large to translate horizontally.
    pub translates: bool,
}

impl MotionPrimitive {
    /// The primitive of `action` decided at `start`.
    pub fn new(start: Pose, action: &Action) -> Self {
        let yaw = wrap_angle(start.yaw_rad + action.yaw_rad);
        let translates = action.yaw_rad.abs() < YAW_TRANSLATE_THRESHOLD_RAD;
        let (n, e) = if translates {
            let (s, c) = yaw.sin_cos();
            (action.forward_m * c, action.forward_m * s)
        } else {
            (0.0, 0.0)
        };
        MotionPrimitive {
            start,
            target_yaw_rad: yaw,
            target_position: start.position + Ned::new(n, e, action.down_m),
            translates,
        }
    }

    /// The translation this primitive asks for.
    pub fn displacement(&self) -> Ned {
        self.target_position - self.start.position
    }

    /// Time needed to translate at [`MAX_TRANSLATE_SPEED_MPS`], s.
    pub fn translate_time_s(&self) -> f32 {
        self.displacement().norm() / MAX_TRANSLATE_SPEED_MPS
    }

    /// The final pose.
    pub fn target_pose(&self) -> Pose {
        Pose { position: self.target_position, yaw_rad: self.target_yaw_rad }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::FRAC_PI_2;

    #[test]
    fn small_turn_translates_along_new_heading() {
        let start = Pose { position: Ned::new(10.0, 0.0, -5.0), yaw_rad: FRAC_PI_2 };
        let m = MotionPrimitive::new(start, &Action { forward_m: 2.0, down_m: -1.0, yaw_rad: 0.1 });
        assert!(m.translates);
        let yaw = FRAC_PI_2 + 0.1;
        assert!((m.target_yaw_rad - yaw).abs() < 1e-6);
        assert!((m.target_position.north - (10.0 + 2.0 * yaw.cos())).abs() < 1e-5);
        assert!((m.target_position.east - 2.0 * yaw.sin()).abs() < 1e-5);
        assert_eq!(m.target_position.down, -6.0);
    }

    #[test]
    fn large_turn_only_changes_altitude() {
        let start = Pose { position: Ned::new(0.0, 0.0, -5.0), yaw_rad: 3.0 };
        for yaw in [0.25, -0.25, 1.1] {
            let m = MotionPrimitive::new(start, &Action { forward_m: 4.0, down_m: 2.0, yaw_rad: yaw });
            assert!(!m.translates);
            assert_eq!(m.displacement(), Ned::new(0.0, 0.0, 2.0));
            assert!(m.target_yaw_rad <= std::f32::consts::PI && m.target_yaw_rad > -std::f32::consts::PI);
        }
    }
}
