//! The privileged [`ReactiveExpert`]: a local potential field over the exact
//! geometry, with no plan and no memory.

use super::base::{Pilot, LAND};
use super::expert::EXPERT_LAND_RADIUS_M;
use crate::episode::Episode;
use crate::geometry::{to_v3, V3};
use aerodpo_core::{wrap_angle, Action, Decision, DirectionHint, SUCCESS_RADIUS_M, YAW_TRANSLATE_THRESHOLD_RAD};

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
