//! The [`Pilot`] trait, the stop and hover decisions, the non-learning baseline and
//! the diagnostic wrappers around another pilot.

use crate::episode::Episode;
use aerodpo_core::{Action, ActionBins, Decision, DirectionHint, SUCCESS_RADIUS_M};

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
