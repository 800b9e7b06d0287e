//! Pilots: anything that turns an episode's current state into a [`Decision`].
//! The privileged [`Expert`] and the [`GreedyDirection`] baseline live here; the
//! trainer's learned policy plugs in by implementing [`Pilot`] too.

use crate::episode::Episode;
use crate::geometry::{to_v3, V3};
use crate::planner;
use crate::routes::Split;
use aerodpo_core::{
    wrap_angle, Action, ActionBins, Decision, DirectionHint, MotionPrimitive, SUCCESS_RADIUS_M,
    YAW_TRANSLATE_THRESHOLD_RAD,
};

/// A decision maker flying episodes.
pub trait Pilot {
    /// A short name for reports.
    fn name(&self) -> &str;
    /// Called once at the start of each episode (drop per-route state here).
    fn reset(&mut self, _episode: &Episode) {}
    /// The decision for the episode's current state. Must not change the episode.
    fn decide(&mut self, episode: &Episode) -> anyhow::Result<Decision>;
}

/// The stop decision ` LAND` (bins `00 49 49`).
pub const LAND: Decision = Decision { bins: ActionBins::STOP, land: true };

/// Hold position: no forward move, no climb, the smallest right turn (0.022 rad) —
/// `00 49 49` itself would be a stop. It counts towards "stuck" like any move < 5 cm.
pub const HOVER: Decision = Decision { bins: ActionBins { forward: 0, down: 49, yaw: 50 }, land: false };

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

/// Sweep radius of the [`ReactiveExpert`]'s candidate motions, m (body 0.4 m plus margin).
pub const REACTIVE_SWEEP_RADIUS_M: f32 = 0.9;
/// Below this clearance at a motion's end the [`ReactiveExpert`]'s field repels, m.
pub const REACTIVE_CLEARANCE_M: f32 = 3.0;
/// Within this horizontal distance of the goal the [`ReactiveExpert`] descends (or
/// climbs) towards it; farther away it keeps its altitude unless blocked, m (the
/// default of [`ReactiveExpert::with_approach_range`]).
pub const REACTIVE_APPROACH_RANGE_M: f32 = 40.0;
/// The [`ReactiveExpert`] never climbs above this altitude, m.
const REACTIVE_CEILING_M: f32 = crate::episode::MAX_ALTITUDE_M - 10.0;

/// The privileged reactive expert: a local potential field over the exact geometry,
/// with no plan and no memory, whose turns are a function of the fuzzy hint.
///
/// Each decision, in order:
/// 1. ` LAND` within the landing radius of the target (3-D;
///    [`EXPERT_LAND_RADIUS_M`] unless [`ReactiveExpert::with_land_radius`]);
/// 2. a hint other than straight ahead is answered by a fixed turn in place —
///    ±0.3 rad for forward-left / forward-right (small enough that a turn never
///    jumps over the ±15° straight-ahead band), ±1.1 rad for the side and rear
///    hints — so a policy that sees only the hint can learn the turn exactly;
/// 3. straight ahead, it scores candidate motions — heading offsets within the
///    translate limit (towards the exact bearing), 1–5 m forward, holding or
///    tracking the goal's altitude (only within [`REACTIVE_APPROACH_RANGE_M`]) or
///    climbing 2.5 / 5 m — by the progress towards the goal (4 m above the
///    target), minus a quadratic repulsion below [`REACTIVE_CLEARANCE_M`] of
///    clearance at the motion's end and small costs for climbing and steering;
///    every candidate's swept ball must be free of the world and the objects;
/// 4. with no candidate worth taking (blocked ahead), it climbs 5 m if the way
///    up is free, else turns right in place.
///
/// The obstacles that change its moves are the ones ahead of it, in the front
/// camera's view, and the altitude it keeps is the one it has: what it does is
/// what a policy can see, unlike the [`Expert`]'s global detours. Its stop
/// still needs the privileged distance. It is also the synthesiser of preferred
/// actions a potential-field correction needs.
///
/// **Look-ahead** ([`ReactiveExpert::with_lookahead`], off by default): each
/// candidate is also charged for an obstacle on the straight line that
/// continues it, level, up to `lookahead_m` beyond its end (never past the
/// goal), the more the nearer the contact. Without it the expert climbs or
/// steers only once the next 5 m are blocked — one labelled step per obstacle,
/// which a student one step late crashes through; with it the avoidance starts
/// while the obstacle fills the front view and spans several steps.
///
/// **Look-ahead width** ([`ReactiveExpert::with_lookahead_width`], 0 by
/// default): the look-ahead checks a corridor of parallel level lines up to
/// `half_width_m` to either side of that line, so a facade beside the path
/// also makes it climb or steer — what covers the middle of the front view,
/// rather than the few pixels the path's own tube covers there.
///
/// **Overhead landing** ([`ReactiveExpert::with_overhead_landing`], off by
/// default): it also has pure vertical moves towards the goal, and lands only
/// once within `radius_m` of the target horizontally (and the landing radius
/// in 3-D): it stops over the target, which then fills the down view, instead of
/// wherever the landing radius is first crossed — arriving, with the target
/// ahead, or just after passing it, with the target behind.
///
/// **Approach range** ([`ReactiveExpert::with_approach_range`], default
/// [`REACTIVE_APPROACH_RANGE_M`]): how far from the goal horizontally it starts
/// tracking the goal's altitude. Within 40 m its descents are cued by a distance
/// no camera shows; a range beyond the map makes it track that altitude all the
/// way, so it descends whenever it is above the goal and the way down is free —
/// after every climb over an obstacle — and arrives at the target's height.
///
/// **Cruise altitude** ([`ReactiveExpert::with_cruise_altitude`], off by
/// default): beyond the approach range a climb towards `altitude_m` earns
/// [`CRUISE_CLIMB_CREDIT`] m of progress per metre instead of its small cost,
/// so the expert climbs while it flies on and crosses the maps above most of
/// what stands in them; within the approach range it tracks the goal's height
/// as before.
#[derive(Debug, Clone, Copy)]
pub struct ReactiveExpert {
    land_m: f32,
    lookahead_m: f32,
    lookahead_width_m: f32,
    overhead_m: f32,
    approach_m: f32,
    cruise_m: f32,
}

impl Default for ReactiveExpert {
    fn default() -> Self {
        Self::new()
    }
}

/// Penalty of a look-ahead contact at the candidate's end (falls linearly to 0
/// at the look-ahead's end), in metres of progress.
const LOOKAHEAD_PENALTY_M: f32 = 4.0;

/// The widest look-ahead corridor, m to either side ([`ReactiveExpert::with_lookahead_width`]).
pub const MAX_LOOKAHEAD_WIDTH_M: f32 = 10.0;

/// Progress credited per metre of climb below the cruise altitude, m
/// ([`ReactiveExpert::with_cruise_altitude`]).
pub const CRUISE_CLIMB_CREDIT: f32 = 0.6;

impl ReactiveExpert {
    /// The plain expert: no look-ahead, no overhead landing, the default approach
    /// range (what `ReactiveExpert::default()` is).
    pub const fn new() -> Self {
        ReactiveExpert {
            land_m: EXPERT_LAND_RADIUS_M,
            lookahead_m: 0.0,
            lookahead_width_m: 0.0,
            overhead_m: 0.0,
            approach_m: REACTIVE_APPROACH_RANGE_M,
            cruise_m: 0.0,
        }
    }

    /// The expert with a look-ahead of `lookahead_m` (finite, ≥ 0; 0 turns it off).
    pub fn with_lookahead(lookahead_m: f32) -> Result<Self, String> {
        if !(lookahead_m.is_finite() && lookahead_m >= 0.0) {
            return Err(format!("the look-ahead must be a finite, non-negative number of metres, got {lookahead_m}"));
        }
        Ok(ReactiveExpert { lookahead_m, ..Self::new() })
    }

    /// This expert tracking the goal's altitude within `range_m` of it horizontally
    /// (finite, > 0; [`REACTIVE_APPROACH_RANGE_M`] by default, more than the map's
    /// size: always).
    pub fn with_approach_range(self, range_m: f32) -> Result<Self, String> {
        if !(range_m.is_finite() && range_m > 0.0) {
            return Err(format!("the approach range must be a finite, positive number of metres, got {range_m}"));
        }
        Ok(ReactiveExpert { approach_m: range_m, ..self })
    }

    /// The approach range, m.
    pub const fn approach_range_m(&self) -> f32 {
        self.approach_m
    }

    /// Whether this is the plain expert ([`ReactiveExpert::new`]): the default
    /// landing radius, no look-ahead, no overhead landing, the default approach
    /// range, no cruise altitude.
    pub fn is_plain(&self) -> bool {
        self.land_m == EXPERT_LAND_RADIUS_M
            && self.lookahead_m == 0.0
            && self.lookahead_width_m == 0.0
            && self.overhead_m == 0.0
            && self.approach_m == REACTIVE_APPROACH_RANGE_M
            && self.cruise_m == 0.0
    }

    /// This expert climbing to `altitude_m` above the ground (finite, ≥ 0; 0:
    /// off) while it is beyond the approach range: below that altitude a climb
    /// is credited with [`CRUISE_CLIMB_CREDIT`] m of progress per metre instead
    /// of being charged, so it climbs while it flies on. Above the clutter a
    /// student's late or missed avoidance costs less.
    pub fn with_cruise_altitude(self, altitude_m: f32) -> Result<Self, String> {
        if !(0.0..=REACTIVE_CEILING_M).contains(&altitude_m) {
            return Err(format!(
                "the cruise altitude must be a finite number of metres within 0..={REACTIVE_CEILING_M}, got {altitude_m}"
            ));
        }
        Ok(ReactiveExpert { cruise_m: altitude_m, ..self })
    }

    /// The cruise altitude, m (0: off).
    pub const fn cruise_altitude_m(&self) -> f32 {
        self.cruise_m
    }

    /// This expert landing only within `radius_m` of the target horizontally
    /// (finite, ≥ 0; 0: off, the plain landing radius).
    pub fn with_overhead_landing(self, radius_m: f32) -> Result<Self, String> {
        if !(radius_m.is_finite() && radius_m >= 0.0) {
            return Err(format!(
                "the overhead landing radius must be a finite, non-negative number of metres, got {radius_m}"
            ));
        }
        Ok(ReactiveExpert { overhead_m: radius_m, ..self })
    }

    /// The overhead landing radius, m (0: off).
    pub const fn overhead_landing_m(&self) -> f32 {
        self.overhead_m
    }

    /// This expert landing within `radius_m` of the target (3-D; finite, more
    /// than 0 and less than [`SUCCESS_RADIUS_M`]; default [`EXPERT_LAND_RADIUS_M`]).
    /// A wider radius stops it where the target is still ahead and larger in the
    /// front view, before it reaches what the target stands on; with the
    /// overhead landing both conditions hold.
    pub fn with_land_radius(self, radius_m: f32) -> Result<Self, String> {
        if !(radius_m.is_finite() && radius_m > 0.0 && radius_m < SUCCESS_RADIUS_M) {
            return Err(format!(
                "the landing radius must be a number of metres above 0 and below the success radius {SUCCESS_RADIUS_M}, got {radius_m}"
            ));
        }
        Ok(ReactiveExpert { land_m: radius_m, ..self })
    }

    /// The landing radius, m (3-D).
    pub const fn land_radius_m(&self) -> f32 {
        self.land_m
    }

    fn lands(&self, ep: &Episode) -> bool {
        if ep.distance_to_target() > self.land_m {
            return false;
        }
        self.overhead_m <= 0.0 || (ep.route().target - ep.pose().position).horizontal_norm() <= self.overhead_m
    }

    /// The look-ahead distance, m (0: off).
    pub const fn lookahead_m(&self) -> f32 {
        self.lookahead_m
    }

    /// This expert looking ahead along a corridor `half_width_m` to either side
    /// of the line that continues each candidate (finite, 0..=[`MAX_LOOKAHEAD_WIDTH_M`];
    /// 0, the default: the line alone, swept with the motions' own radius).
    /// Parallel level lines at most 1.8 m apart cover the corridor, and the
    /// nearest contact on any of them is charged. A wide corridor makes the
    /// expert avoid what stands beside its path as well as what stands on it:
    /// a facade that covers the middle of the front view, not the few pixels
    /// the path's own tube covers there.
    pub fn with_lookahead_width(self, half_width_m: f32) -> Result<Self, String> {
        if !(0.0..=MAX_LOOKAHEAD_WIDTH_M).contains(&half_width_m) {
            return Err(format!(
                "the look-ahead half-width must be a finite number of metres within 0..={MAX_LOOKAHEAD_WIDTH_M}, got {half_width_m}"
            ));
        }
        Ok(ReactiveExpert { lookahead_width_m: half_width_m, ..self })
    }

    /// The look-ahead corridor's half-width, m (0: the line alone).
    pub const fn lookahead_width_m(&self) -> f32 {
        self.lookahead_width_m
    }

    /// The look-ahead charge of a candidate ending at `end` with `heading`: 0 when
    /// the level line beyond it (up to the look-ahead, stopping 3 m short of the
    /// goal horizontally) is free, up to [`LOOKAHEAD_PENALTY_M`] for a contact at `end`.
    fn lookahead_cost(
        &self,
        world: &crate::World,
        objects: &[crate::geometry::Primitive],
        end: V3,
        heading: f32,
        goal: V3,
    ) -> f32 {
        if self.lookahead_m <= 0.0 {
            return 0.0;
        }
        let to_goal = ((goal.x - end.x).powi(2) + (goal.y - end.y).powi(2)).sqrt();
        let len = self.lookahead_m.min(to_goal - 3.0);
        if len <= 0.5 {
            return 0.0;
        }
        let along = V3::new(len * heading.cos(), len * heading.sin(), 0.0);
        let side = V3::new(-heading.sin(), heading.cos(), 0.0);
        // Lines one sweep diameter apart at most: the corridor has no gaps wider than that.
        let lines = (self.lookahead_width_m / (2.0 * REACTIVE_SWEEP_RADIUS_M)).ceil() as i32;
        let mut nearest: Option<f32> = None;
        for k in -lines..=lines {
            let offset = if lines == 0 { 0.0 } else { self.lookahead_width_m * k as f32 / lines as f32 };
            let start = end + side * offset;
            if let Some(c) = world.sweep(start, start + along, REACTIVE_SWEEP_RADIUS_M, objects) {
                let f = c.fraction.clamp(0.0, 1.0);
                nearest = Some(nearest.map_or(f, |n| n.min(f)));
            }
        }
        match nearest {
            Some(f) => LOOKAHEAD_PENALTY_M * (1.0 - f) * len / self.lookahead_m,
            None => 0.0,
        }
    }

    /// The turn in place that answers `hint`, rad (0 for straight ahead / here).
    pub const fn hint_turn(hint: DirectionHint) -> f32 {
        match hint {
            DirectionHint::StraightAhead | DirectionHint::Here => 0.0,
            DirectionHint::ForwardRight => 0.3,
            DirectionHint::ForwardLeft => -0.3,
            DirectionHint::Right | DirectionHint::RightRear => 1.1,
            DirectionHint::Left | DirectionHint::LeftRear => -1.1,
        }
    }
}

impl Pilot for ReactiveExpert {
    fn name(&self) -> &str {
        "reactive"
    }

    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        if self.lands(ep) {
            return Ok(LAND);
        }
        let pose = ep.pose();
        let p = to_v3(pose.position);
        let goal = to_v3(ep.route().reference_end());
        let off = goal - p;
        let dh = (off.x * off.x + off.y * off.y).sqrt();
        let turn = Self::hint_turn(ep.hint());
        if turn != 0.0 && dh > 3.0 {
            return Ok(Decision::from_action(&Action { forward_m: 0.0, down_m: 0.0, yaw_rad: turn }, false)?);
        }
        let bearing = wrap_angle(off.y.atan2(off.x) - pose.yaw_rad);
        let track_up = if dh < self.approach_m { off.z.clamp(-5.0, 5.0) } else { 0.0 };
        let cruising = self.cruise_m > 0.0 && dh >= self.approach_m;
        let (world, objects) = (ep.world(), ep.objects());
        let limit = YAW_TRANSLATE_THRESHOLD_RAD - 0.01;
        let mut best: Option<(f32, Action)> = None;
        // Forward distances; the overhead landing adds pure vertical moves (0 m).
        let forwards: &[f32] = if self.overhead_m > 0.0 { &[5.0, 3.5, 2.0, 1.0, 0.0] } else { &[5.0, 3.5, 2.0, 1.0] };
        for steer in [0.0f32, -0.1, 0.1, -0.2, 0.2] {
            let yaw = (bearing + steer).clamp(-limit, limit);
            let heading = pose.yaw_rad + yaw;
            for &forward in forwards {
                let track = if forward == 0.0 { track_up } else { track_up * (forward / 5.0).max(0.4) };
                for up in [track, 0.0, 2.5, 5.0] {
                    if forward == 0.0 && up == 0.0 {
                        continue;
                    }
                    let end = p + V3::new(forward * heading.cos(), forward * heading.sin(), up);
                    if world.sweep(p, end, REACTIVE_SWEEP_RADIUS_M, objects).is_some() {
                        continue;
                    }
                    let clearance = world.clearance(end, REACTIVE_CLEARANCE_M + 2.0);
                    let climb =
                        if cruising { (end.z.min(self.cruise_m) - p.z.min(self.cruise_m)).max(0.0) } else { 0.0 };
                    let score = (goal - p).length()
                        - (goal - end).length()
                        - 2.0 * (REACTIVE_CLEARANCE_M - clearance).max(0.0).powi(2)
                        - 0.15 * (up.max(0.0) - climb)
                        + CRUISE_CLIMB_CREDIT * climb
                        - 0.5 * steer.abs()
                        - self.lookahead_cost(world, objects, end, heading, goal);
                    if best.as_ref().is_none_or(|(s, _)| score > *s) {
                        best = Some((score, Action { forward_m: forward, down_m: -up, yaw_rad: yaw }));
                    }
                }
            }
        }
        if let Some((score, a)) = best {
            if score > 0.3 {
                return Ok(Decision::from_action(&a, false)?);
            }
        }
        let up = p + V3::new(0.0, 0.0, 5.0);
        if p.z + 5.0 < REACTIVE_CEILING_M && world.sweep(p, up, REACTIVE_SWEEP_RADIUS_M, objects).is_none() {
            return Ok(Decision::from_action(&Action { forward_m: 0.0, down_m: -5.0, yaw_rad: 0.0 }, false)?);
        }
        Ok(Decision::from_action(&Action { forward_m: 0.0, down_m: 0.0, yaw_rad: 0.6 }, false)?)
    }
}

/// The non-learning baseline: turn towards the fuzzy direction hint, fly 5 m
/// forward when it says straight ahead, descend towards the target only when
/// close, and land once within 20 m (privileged distance). It does not look.
#[derive(Debug, Default, Clone, Copy)]
pub struct GreedyDirection;

/// A diagnostic, not a pilot to ship: another pilot's moves with a privileged
/// stop — ` LAND` once closer to the target than `radius_m` (as
/// [`GreedyDirection`] does), never elsewhere: a stop the pilot asks for farther
/// away becomes [`HOVER`]. Flown beside the pilot alone, it splits the pilot's
/// failures into the stop and the flight (the moves still have to get there).
pub struct OracleStop<'a> {
    inner: &'a mut dyn Pilot,
    radius_m: f32,
    name: String,
    /// Stops of the inner pilot replaced by [`HOVER`] (too far from the target).
    pub suppressed: u64,
    /// Stops taken for it (close enough, whatever it asked for).
    pub taken: u64,
}

impl<'a> OracleStop<'a> {
    /// The default radius: [`GreedyDirection`]'s (half a metre inside success).
    pub const RADIUS_M: f32 = SUCCESS_RADIUS_M - 0.5;

    /// `inner` with the privileged stop at `radius_m` (finite, positive).
    pub fn new(inner: &'a mut dyn Pilot, radius_m: f32) -> Result<Self, String> {
        if !(radius_m.is_finite() && radius_m > 0.0) {
            return Err(format!("the oracle stop radius must be a positive number of metres, got {radius_m}"));
        }
        let name = format!("{}+oracle-stop", inner.name());
        Ok(OracleStop { inner, radius_m, name, suppressed: 0, taken: 0 })
    }
}

impl Pilot for OracleStop<'_> {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, episode: &Episode) {
        self.inner.reset(episode);
    }

    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        if ep.distance_to_target() < self.radius_m {
            self.taken += 1;
            return Ok(LAND);
        }
        let d = self.inner.decide(ep)?;
        if d.is_stop() {
            self.suppressed += 1;
            return Ok(HOVER);
        }
        Ok(d)
    }
}

/// A diagnostic, not a pilot to ship: another pilot whose moves are, with a
/// seeded probability, replaced by a fixed decision — typically
/// [`Lapses::CRUISE`], the 5 m level move a behaviour-cloned student answers
/// with when unsure. Stops are left alone. How often a teacher's flight still
/// crashes through such lapses says how much margin its avoidance leaves a
/// student that copies it a step late.
pub struct Lapses<'a> {
    inner: &'a mut dyn Pilot,
    p: f64,
    instead: Decision,
    rng: rand_chacha::ChaCha8Rng,
    name: String,
    /// Moves replaced so far.
    pub replaced: u64,
}

impl<'a> Lapses<'a> {
    /// 5 m forward, level, straight: `98 49 49`.
    pub const CRUISE: Decision = Decision { bins: ActionBins { forward: 98, down: 49, yaw: 49 }, land: false };

    /// `inner` with a share `p` (0..=1) of its moves replaced by `instead`, drawn
    /// from a ChaCha stream seeded with `seed`.
    pub fn new(inner: &'a mut dyn Pilot, p: f64, instead: Decision, seed: u64) -> Result<Self, String> {
        if !(0.0..=1.0).contains(&p) {
            return Err(format!("the lapse probability must be within 0..=1, got {p}"));
        }
        if instead.is_stop() {
            return Err("a lapse replaces a move by another move, not by a stop".into());
        }
        let name = format!("{}+lapses({p})", inner.name());
        Ok(Lapses { inner, p, instead, rng: rand::SeedableRng::seed_from_u64(seed), name, replaced: 0 })
    }
}

impl Pilot for Lapses<'_> {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, episode: &Episode) {
        self.inner.reset(episode);
    }

    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        let d = self.inner.decide(ep)?;
        if !d.is_stop() && rand::Rng::gen_bool(&mut self.rng, self.p) {
            self.replaced += 1;
            return Ok(self.instead);
        }
        Ok(d)
    }
}

impl Pilot for GreedyDirection {
    fn name(&self) -> &str {
        "greedy-direction"
    }

    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        if ep.distance_to_target() < SUCCESS_RADIUS_M - 0.5 {
            return Ok(LAND);
        }
        let yaw = match ep.hint() {
            DirectionHint::StraightAhead | DirectionHint::Here => 0.0,
            DirectionHint::ForwardRight => 0.4,
            DirectionHint::ForwardLeft => -0.4,
            DirectionHint::Right | DirectionHint::RightRear => 1.1,
            DirectionHint::Left | DirectionHint::LeftRear => -1.1,
        };
        let pose = ep.pose();
        let off = ep.route().target - pose.position;
        let down = if off.horizontal_norm() < 40.0 { (off.down - 3.0).clamp(-5.0, 5.0) } else { 0.0 };
        let a = if yaw == 0.0 {
            Action { forward_m: 5.0, down_m: down, yaw_rad: 0.0 }
        } else {
            Action { forward_m: 0.0, down_m: 0.0, yaw_rad: yaw }
        };
        Ok(Decision::from_action(&a, false)?)
    }
}
