//! Routes and splits, all deterministic functions of documented seeds.
//!
//! | split | routes | maps | target categories | seed |
//! |---|---|---|---|---|
//! | `train` | 2000 | downtown/suburb/industrial seeds 1–8 (24 maps, families interleaved) | seen | [`Split::seed`] |
//! | `seen` | 300 | the same 24 maps | seen | |
//! | `unseen-object` | 300 | the same 24 maps | unseen | |
//! | `unseen-map` | 300 | old-town seeds 1–6 (held-out family) | seen | |
//!
//! Route `i` of a split lives on map `i mod maps`; its start, target and
//! distractors are drawn from a generator seeded by `(split seed, i)` alone, so
//! any route can be built without the others. Even routes aim for a straight-line
//! distance of 50–200 m, odd ones 270–420 m; Easy/Hard is decided afterwards by the
//! reference path (≤ / > 250 m), so both are present in every split.

use crate::catalog::Category;
use crate::geometry::{to_ned, Kind, Primitive, V3};
use crate::mapgen::{MapFamily, MapId};
use crate::planner::{self, PlanError};
use crate::world::World;
use aerodpo_core::{Ned, Pose};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fmt;
use std::str::FromStr;
use std::sync::{Arc, Mutex, OnceLock};

/// Easy/Hard threshold on the reference path length, m.
pub const HARD_THRESHOLD_M: f32 = 250.0;
/// Height of the expert's goal above the target's top, m.
pub const GOAL_ABOVE_TARGET_M: f32 = 4.0;

/// A dataset split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Split {
    /// Training routes.
    #[serde(rename = "train")]
    Train,
    /// Test: seen maps, seen objects.
    #[serde(rename = "seen")]
    Seen,
    /// Test: seen maps, unseen object categories.
    #[serde(rename = "unseen-object")]
    UnseenObject,
    /// Test: a held-out map family.
    #[serde(rename = "unseen-map")]
    UnseenMap,
}

/// An unknown split name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown split {0:?}; valid splits: train, seen, unseen-object, unseen-map")]
pub struct UnknownSplit(pub String);

impl Split {
    /// Every split.
    pub const ALL: [Split; 4] = [Split::Train, Split::Seen, Split::UnseenObject, Split::UnseenMap];
    /// The test splits.
    pub const TEST: [Split; 3] = [Split::Seen, Split::UnseenObject, Split::UnseenMap];

    /// Name in text and JSON.
    pub const fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Seen => "seen",
            Split::UnseenObject => "unseen-object",
            Split::UnseenMap => "unseen-map",
        }
    }

    /// Number of routes.
    pub const fn len(self) -> u32 {
        match self {
            Split::Train => 2000,
            _ => 300,
        }
    }

    /// Always false: every split has routes.
    pub const fn is_empty(self) -> bool {
        false
    }

    /// The documented seed of the split's route generator.
    pub const fn seed(self) -> u64 {
        match self {
            Split::Train => 0x7EA1_2026,
            Split::Seen => 0x5EE7_2026,
            Split::UnseenObject => 0x0B7E_2026,
            Split::UnseenMap => 0x3A9E_2026,
        }
    }

    /// The maps of the split, in route order.
    pub fn maps(self) -> Vec<MapId> {
        match self {
            Split::UnseenMap => (1..=6).map(|seed| MapId { family: MapFamily::OldTown, seed }).collect(),
            // Families interleaved, so any prefix of the split covers all three.
            _ => (1..=8).flat_map(|seed| MapFamily::SEEN.iter().map(move |&family| MapId { family, seed })).collect(),
        }
    }

    /// The target categories of the split.
    pub fn categories(self) -> Vec<Category> {
        match self {
            Split::UnseenObject => Category::unseen(),
            _ => Category::seen(),
        }
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Split {
    type Err = UnknownSplit;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Split::ALL.into_iter().find(|x| x.name() == s).ok_or_else(|| UnknownSplit(s.to_string()))
    }
}

/// Easy (reference path ≤ 250 m) or Hard.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Difficulty {
    /// Reference path ≤ 250 m.
    Easy,
    /// Reference path > 250 m.
    Hard,
}

/// One route: where to start, what to find, and the expert's reference path.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    /// Index in its split.
    pub id: u32,
    /// The split.
    pub split: Split,
    /// The map.
    pub map: MapId,
    /// Start pose (NED), at rest.
    pub start: Pose,
    /// Target position: the centre of the target object (NED).
    pub target: Ned,
    /// Target category.
    pub category: Category,
    /// True when the target stands on a rooftop.
    pub on_roof: bool,
    /// Natural-language description of the target.
    pub description: String,
    /// Route objects: the target first, then distractors (z-up primitives).
    pub objects: Vec<Primitive>,
    /// The reference path (NED), from the start to the goal above the target.
    pub reference: Vec<Ned>,
    /// Length of the reference path, m.
    pub reference_length_m: f32,
    /// Easy/Hard by reference length.
    pub difficulty: Difficulty,
}

impl Route {
    /// The end of the reference path (the expert's goal above the target).
    pub fn reference_end(&self) -> Ned {
        *self.reference.last().unwrap_or(&self.target)
    }

    /// Which evasions the reference path makes in `world` (its map).
    pub fn evasions(&self, world: &World) -> Evasions {
        let pts: Vec<V3> = self.reference.iter().map(|&n| crate::geometry::to_v3(n)).collect();
        let (Some(&a), Some(&b)) = (pts.first(), pts.last()) else { return Evasions::default() };
        let top = pts.iter().map(|p| p.z).fold(f32::NEG_INFINITY, f32::max);
        let ab = V3::new(b.x - a.x, b.y - a.y, 0.0);
        let lateral = |p: V3| {
            let l = ab.length();
            if l < 1e-3 {
                0.0
            } else {
                ((p.x - a.x) * ab.y - (p.y - a.y) * ab.x).abs() / l
            }
        };
        let mut under = false;
        let mut max_lateral = 0.0f32;
        let mut ids = Vec::new();
        for w in pts.windows(2) {
            let n = ((w[1] - w[0]).length() / 2.0).ceil().max(1.0) as usize;
            for i in 0..=n {
                let p = w[0] + (w[1] - w[0]) * (i as f32 / n as f32);
                max_lateral = max_lateral.max(lateral(p));
                world.near(p.x, p.y, 0.0, &mut ids);
                under |= ids.iter().any(|&k| {
                    let q = &world.primitives()[k as usize];
                    let bb = q.shape.aabb();
                    q.kind == Kind::Overhang
                        && bb.min.z > p.z
                        && (bb.min.x..=bb.max.x).contains(&p.x)
                        && (bb.min.y..=bb.max.y).contains(&p.y)
                });
            }
        }
        Evasions { climb: top > a.z.max(b.z) + 3.0, turn: max_lateral > 5.0, under }
    }
}

/// Evasive manoeuvres of a reference path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Evasions {
    /// Climbs more than 3 m above both its ends (over something).
    pub climb: bool,
    /// Strays more than 5 m sideways from the straight line (around something).
    pub turn: bool,
    /// Passes below an overhang, bridge, arch or jib.
    pub under: bool,
}

/// Why a route could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RouteError {
    /// The index is past the end of the split.
    #[error("route {index} does not exist in split {split} (it has {len} routes: 0..{len})")]
    OutOfRange {
        /// The split.
        split: Split,
        /// The index asked for.
        index: u32,
        /// Routes in the split.
        len: u32,
    },
    /// No feasible start/target pair was found (never expected for the shipped splits).
    #[error("route {index} of split {split}: no feasible placement after {attempts} attempts ({last})")]
    Infeasible {
        /// The split.
        split: Split,
        /// The route index.
        index: u32,
        /// Attempts made.
        attempts: u32,
        /// The last planning error.
        last: String,
    },
}

/// One lazily built route (or the reason it could not be built).
type RouteCell = Arc<OnceLock<Result<Arc<Route>, RouteError>>>;

/// A cache of worlds and routes. Building a world takes milliseconds, planning a
/// route tens of milliseconds; both are done once per catalog.
#[derive(Default)]
pub struct Catalog {
    worlds: Mutex<HashMap<MapId, Arc<OnceLock<Arc<World>>>>>,
    routes: Mutex<HashMap<(Split, u32), RouteCell>>,
}

impl fmt::Debug for Catalog {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Catalog").finish_non_exhaustive()
    }
}

impl Catalog {
    /// An empty catalog.
    pub fn new() -> Self {
        Self::default()
    }

    /// The world of a map (generated on first use, then shared).
    pub fn world(&self, map: MapId) -> Arc<World> {
        let cell = self.worlds.lock().unwrap_or_else(|e| e.into_inner()).entry(map).or_default().clone();
        cell.get_or_init(|| {
            let w = map.generate();
            tracing::debug!(%map, primitives = w.primitives().len(), "world generated");
            Arc::new(w)
        })
        .clone()
    }

    /// Route `index` of `split` (placed and planned on first use, then cached).
    pub fn route(&self, split: Split, index: u32) -> Result<Arc<Route>, RouteError> {
        if index >= split.len() {
            return Err(RouteError::OutOfRange { split, index, len: split.len() });
        }
        let cell = self.routes.lock().unwrap_or_else(|e| e.into_inner()).entry((split, index)).or_default().clone();
        cell.get_or_init(|| build_route(self, split, index).map(Arc::new)).clone()
    }
}

impl Catalog {
    /// Routes `range` of `split` in order, built in parallel (rayon) on first use.
    pub fn routes(&self, split: Split, range: std::ops::Range<u32>) -> Result<Vec<Arc<Route>>, RouteError> {
        use rayon::prelude::*;
        range.into_par_iter().map(|i| self.route(split, i)).collect()
    }

    /// Every route of `split`.
    pub fn all_routes(&self, split: Split) -> Result<Vec<Arc<Route>>, RouteError> {
        self.routes(split, 0..split.len())
    }
}

fn route_rng(split: Split, index: u32) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(
        split.seed().wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (index as u64).wrapping_mul(0xD1B5_4A32_D192_ED03),
    )
}

fn build_route(cat: &Catalog, split: Split, index: u32) -> Result<Route, RouteError> {
    let maps = split.maps();
    let map = maps[index as usize % maps.len()];
    let world = cat.world(map);
    let mut rng = route_rng(split, index);
    let cats = split.categories();
    let easy_aim = index.is_multiple_of(2);
    let mut last = String::from("no candidate");
    const ATTEMPTS: u32 = 60;
    for _ in 0..ATTEMPTS {
        let Some((start, yaw)) = sample_start(&world, map.family, &mut rng) else { continue };
        let far = (2.0 * (world.half_size() - 15.0)).min(420.0);
        let d = if easy_aim { rng.gen_range(50.0..200.0) } else { rng.gen_range(260.0..far) };
        // Aim roughly across the map centre so long routes stay inside it.
        let to_centre = (-start.y).atan2(-start.x);
        let a: f32 = to_centre + rng.gen_range(-1.0..1.0);
        let (tx, ty) = (start.x + d * a.cos(), start.y + d * a.sin());
        let margin = 15.0;
        if tx.abs() > world.half_size() - margin || ty.abs() > world.half_size() - margin {
            continue;
        }
        let category = cats[rng.gen_range(0..cats.len())];
        let Some(target) = place_object(&world, &[], &category, tx, ty, Kind::Target) else { continue };
        let mut objects = vec![target];
        let n_distractors = rng.gen_range(3..=5);
        for _ in 0..n_distractors * 4 {
            if objects.len() > n_distractors {
                break;
            }
            let c = Category::from_id(rng.gen_range(0..crate::catalog::CATEGORY_COUNT));
            if c == category {
                continue;
            }
            let r = rng.gen_range(10.0..60.0);
            let b: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
            if let Some(p) = place_object(&world, &objects, &c, tx + r * b.cos(), ty + r * b.sin(), Kind::Distractor) {
                objects.push(p);
            }
        }
        let tb = target.shape.aabb();
        let center = (tb.min + tb.max) * 0.5;
        let on_roof = tb.min.z > 0.5;
        let goal = V3::new(center.x, center.y, tb.max.z + GOAL_ABOVE_TARGET_M);
        match planner::plan(&world, &objects, start, goal) {
            Ok(plan) => {
                tracing::debug!(%split, index, %map, length_m = plan.length_m, "route planned");
                let difficulty = if plan.length_m > HARD_THRESHOLD_M { Difficulty::Hard } else { Difficulty::Easy };
                return Ok(Route {
                    id: index,
                    split,
                    map,
                    start: Pose { position: to_ned(start), yaw_rad: yaw },
                    target: to_ned(center),
                    category,
                    on_roof,
                    description: category.describe(on_roof),
                    objects,
                    reference: plan.points.iter().map(|&p| to_ned(p)).collect(),
                    reference_length_m: plan.length_m,
                    difficulty,
                });
            }
            Err(e @ (PlanError::StartBlocked(_) | PlanError::GoalBlocked(_) | PlanError::NoPath { .. })) => {
                tracing::debug!(%split, index, error = %e, "placement rejected, drawing another");
                last = e.to_string();
            }
        }
    }
    Err(RouteError::Infeasible { split, index, attempts: ATTEMPTS, last })
}

fn sample_start(world: &World, family: MapFamily, rng: &mut ChaCha8Rng) -> Option<(V3, f32)> {
    let h = world.half_size() - 20.0;
    let (a0, a1) = family.start_altitude();
    for _ in 0..50 {
        let p = V3::new(rng.gen_range(-h..h), rng.gen_range(-h..h), rng.gen_range(a0..a1));
        let yaw = rng.gen_range(-std::f32::consts::PI..std::f32::consts::PI);
        if world.clearance(p, 8.0) < 4.0 {
            continue;
        }
        // A free column above lets the expert (and a policy) climb out.
        let top = world.max_top() + 6.0;
        let mut z = p.z;
        let mut ok = true;
        while z < top {
            if world.clearance(V3::new(p.x, p.y, z), 4.0) < 3.2 {
                ok = false;
                break;
            }
            z += 3.0;
        }
        if ok {
            return Some((p, yaw));
        }
    }
    None
}

/// Places an object of `cat` on the surface at `(x, y)` if it stands flat, touches
/// nothing else, and has a free approach column of 30 m above it.
fn place_object(world: &World, others: &[Primitive], cat: &Category, x: f32, y: f32, kind: Kind) -> Option<Primitive> {
    let r = cat.half_footprint();
    if x.abs() > world.half_size() - 5.0 || y.abs() > world.half_size() - 5.0 {
        return None;
    }
    let base = world.surface_height(x, y);
    for (dx, dy) in [(-r, -r), (-r, r), (r, -r), (r, r)] {
        if (world.surface_height(x + dx, y + dy) - base).abs() > 1e-3 {
            return None;
        }
    }
    let p = cat.primitive(x, y, base, kind);
    let b = p.shape.aabb();
    let mut ids = Vec::new();
    world.near(x, y, r + 2.0, &mut ids);
    let overlaps = |o: &crate::geometry::Aabb| {
        b.min.x < o.max.x + 1.0
            && b.max.x > o.min.x - 1.0
            && b.min.y < o.max.y + 1.0
            && b.max.y > o.min.y - 1.0
            && b.min.z + 0.05 < o.max.z
            && b.max.z > o.min.z
    };
    if ids.iter().any(|&i| overlaps(&world.primitives()[i as usize].shape.aabb())) {
        return None;
    }
    if others.iter().any(|o| overlaps(&o.shape.aabb()) || (o.shape.aabb().min - b.min).length() < 4.0) {
        return None;
    }
    let mut z = b.max.z + 3.0;
    while z < b.max.z + 30.0 {
        if world.clearance(V3::new(x, y, z), 5.0) < 3.5 {
            return None;
        }
        z += 3.0;
    }
    // Roof edges: keep it off the parapet so the approach is clean.
    if base > 0.0 && world.clearance(V3::new(x, y, base + 0.5 * (b.max.z - base)), 3.0) < 0.4 {
        return None;
    }
    Some(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_names_round_trip_and_errors_list_valid_names() {
        for s in Split::ALL {
            assert_eq!(s.name().parse::<Split>().unwrap(), s);
            assert_eq!(serde_json::to_string(&s).unwrap(), format!("\"{}\"", s.name()));
        }
        let e = "val".parse::<Split>().unwrap_err().to_string();
        for s in Split::ALL {
            assert!(e.contains(s.name()), "{e}");
        }
    }

    #[test]
    fn routes_are_deterministic_and_planned() {
        let a = Catalog::new();
        let b = Catalog::new();
        for (split, i) in [(Split::Seen, 0), (Split::UnseenMap, 1), (Split::UnseenObject, 2)] {
            let ra = a.route(split, i).unwrap();
            let rb = b.route(split, i).unwrap();
            assert_eq!(*ra, *rb);
            assert!(ra.reference_length_m >= (ra.reference_end() - ra.start.position).norm() - 1e-3);
            assert_eq!(ra.objects[0].kind, Kind::Target);
            assert!(ra.description.contains(ra.category.colour_name()));
            if split == Split::UnseenObject {
                assert!(ra.category.is_unseen());
            } else {
                assert!(!ra.category.is_unseen());
            }
            assert!((ra.target - ra.reference_end()).norm() < 10.0);
        }
        assert!(matches!(a.route(Split::Seen, 300), Err(RouteError::OutOfRange { .. })));
    }

    #[test]
    fn evasions_are_classified() {
        use crate::geometry::{Shape, Texture};
        let slab = Primitive {
            shape: Shape::boxed(20.0, -5.0, 12.0, 24.0, 5.0, 13.0),
            color: [0; 3],
            texture: Texture::Plain,
            kind: Kind::Overhang,
        };
        let pal = crate::world::Palette {
            sky_zenith: [0; 3],
            sky_horizon: [0; 3],
            ground: [0; 3],
            road: [0; 3],
            line: [0; 3],
            fog_m: 100.0,
            sun: [0.0, 0.0, 1.0],
        };
        let world = World::from_primitives(60.0, vec![slab], pal, crate::world::Streets::Paved);
        let mut r = Catalog::new().route(Split::Seen, 0).unwrap().as_ref().clone();
        let ned = |n: f32, e: f32, alt: f32| Ned::new(n, e, -alt);
        r.reference = vec![ned(0.0, 0.0, 10.0), ned(40.0, 0.0, 10.0)];
        assert_eq!(r.evasions(&world), Evasions { climb: false, turn: false, under: true });
        r.reference = vec![ned(0.0, 0.0, 10.0), ned(20.0, 8.0, 16.0), ned(40.0, 0.0, 10.0)];
        assert_eq!(r.evasions(&world), Evasions { climb: true, turn: true, under: false });
    }

    #[test]
    fn every_test_split_has_its_routes_and_both_difficulties() {
        assert!(Split::Train.len() >= 2000);
        let cat = Catalog::new();
        for split in Split::TEST {
            assert!(split.len() >= 300);
            let routes = cat.all_routes(split).unwrap();
            let easy = routes.iter().filter(|r| r.difficulty == Difficulty::Easy).count();
            assert!(easy > 0 && easy < routes.len(), "{split}: {easy} easy of {}", routes.len());
            for r in &routes {
                assert_eq!(r.difficulty == Difficulty::Hard, r.reference_length_m > HARD_THRESHOLD_M);
                assert_eq!(r.category.is_unseen(), split == Split::UnseenObject);
                assert_eq!(r.map.family == MapFamily::OldTown, split == Split::UnseenMap);
            }
        }
    }
}
