//! The privileged [`Expert`]: A* on the occupancy grid, followed action by action.

use super::base::{Pilot, HOVER, LAND};
use crate::episode::Episode;
use crate::geometry::{to_v3, V3};
use crate::planner;
use crate::routes::Split;
use aerodpo_core::{wrap_angle, Action, Decision, MotionPrimitive, SUCCESS_RADIUS_M};

/// The expert lands once this close to the target, m.
pub const EXPERT_LAND_RADIUS_M: f32 = 8.0;
/// Off the planned path by more than this, the expert replans, m.
const REPLAN_DEVIATION_M: f32 = 2.5;
/// A waypoint this close counts as reached, m.
const WAYPOINT_REACHED_M: f32 = 0.6;
/// Bearings at or above this are turned in place first (below the 0.25 rad
/// translate threshold with room for the yaw bin's truncation).
const TURN_IN_PLACE_RAD: f32 = 0.2;
/// Radius of the ball swept along every commanded motion before it is emitted, m.
const CHECK_RADIUS_M: f32 = 0.75;

/// The privileged expert: A* on the clearance-inflated occupancy grid, smoothed
/// with parry3d sweeps, followed action by action within the codec's limits and
/// ended with ` LAND` near the target. It replans from wherever the vehicle is
/// (perturbed states included), and checks each quantized action's swept motion
/// before emitting it.
#[derive(Debug, Default, Clone)]
pub struct Expert {
    plan: Option<FollowedPlan>,
    replans: u32,
}

#[derive(Debug, Clone)]
struct FollowedPlan {
    key: (Split, u32),
    points: Vec<V3>,
    next: usize,
}

impl Expert {
    /// A fresh expert.
    pub fn new() -> Self {
        Self::default()
    }

    /// Replans made so far (for diagnostics).
    pub fn replans(&self) -> u32 {
        self.replans
    }

    fn replan(&mut self, ep: &Episode, p: V3) -> bool {
        self.replans += 1;
        let goal = to_v3(ep.route().reference_end());
        match planner::plan(ep.world(), ep.objects(), p, goal) {
            Ok(plan) => {
                self.plan = Some(FollowedPlan { key: (ep.route().split, ep.route().id), points: plan.points, next: 1 });
                true
            }
            Err(_) => {
                self.plan = None;
                false
            }
        }
    }

    /// The action towards the current waypoint, not yet checked.
    fn follow(&mut self, ep: &Episode, p: V3, yaw: f32) -> Option<Action> {
        let plan = self.plan.as_mut()?;
        while plan.next < plan.points.len() && (plan.points[plan.next] - p).length() < WAYPOINT_REACHED_M {
            plan.next += 1;
        }
        if plan.next >= plan.points.len() {
            return None;
        }
        let w = plan.points[plan.next];
        let dl = w - p;
        let dh = (dl.x * dl.x + dl.y * dl.y).sqrt();
        let _ = ep;
        if dh < 0.3 {
            return Some(Action { forward_m: 0.0, down_m: (-dl.z).clamp(-5.0, 5.0), yaw_rad: 0.0 });
        }
        let b = wrap_angle(dl.y.atan2(dl.x) - yaw);
        if b.abs() >= TURN_IN_PLACE_RAD {
            return Some(Action { forward_m: 0.0, down_m: 0.0, yaw_rad: b.clamp(-1.1, 1.1) });
        }
        let mut f = dh.min(5.0);
        let mut dz = dl.z * f / dh;
        if dz.abs() > 5.0 {
            f *= 5.0 / dz.abs();
            dz = dz.signum() * 5.0;
        }
        Some(Action { forward_m: f, down_m: -dz, yaw_rad: b })
    }

    fn off_path(&self, p: V3) -> bool {
        let Some(plan) = &self.plan else { return true };
        if plan.next == 0 || plan.next >= plan.points.len() {
            return false;
        }
        let (a, b) = (plan.points[plan.next - 1], plan.points[plan.next]);
        point_segment_distance(p, a, b) > REPLAN_DEVIATION_M
    }
}

fn point_segment_distance(p: V3, a: V3, b: V3) -> f32 {
    let ab = b - a;
    let l2 = ab.dot(ab);
    let t = if l2 > 0.0 { ((p - a).dot(ab) / l2).clamp(0.0, 1.0) } else { 0.0 };
    (a + ab * t - p).length()
}

impl Pilot for Expert {
    fn name(&self) -> &str {
        "expert"
    }

    fn reset(&mut self, ep: &Episode) {
        let r = ep.route();
        let points: Vec<V3> = r.reference.iter().map(|&n| to_v3(n)).collect();
        self.plan = Some(FollowedPlan { key: (r.split, r.id), points, next: 1 });
    }

    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        if ep.distance_to_target() <= EXPERT_LAND_RADIUS_M {
            return Ok(LAND);
        }
        let pose = ep.pose();
        let p = to_v3(pose.position);
        let key = (ep.route().split, ep.route().id);
        if self.plan.as_ref().is_none_or(|pl| pl.key != key) || self.off_path(p) {
            self.replan(ep, p);
        }
        for attempt in 0..2 {
            if let Some(a) = self.follow(ep, p, pose.yaw_rad) {
                let d = Decision::from_action(&a, false)?;
                let m = MotionPrimitive::new(pose, &d.action());
                let end = to_v3(m.target_position);
                if ep.world().sweep(p, end, CHECK_RADIUS_M, ep.objects()).is_none() {
                    return Ok(d);
                }
            } else if attempt == 0 && ep.distance_to_target() <= SUCCESS_RADIUS_M - 1.0 {
                return Ok(LAND);
            }
            if attempt == 0 && !self.replan(ep, p) {
                break;
            }
        }
        // No safe path step: climb if the way up is clear, else hover in place.
        let up = Decision::from_action(&Action { forward_m: 0.0, down_m: -2.0, yaw_rad: 0.0 }, false)?;
        let end = to_v3(MotionPrimitive::new(pose, &up.action()).target_position);
        if ep.world().sweep(p, end, CHECK_RADIUS_M, ep.objects()).is_none() {
            return Ok(up);
        }
        Ok(HOVER)
    }
}
