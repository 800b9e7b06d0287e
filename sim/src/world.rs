//! The immutable geometry of one map: primitives, a uniform render grid, the
//! palette, and (built on first use) the parry3d collision shape. The planner's
//! occupancy grid is the planner's own ([`crate::occupancy::Occupancy::of`]).

use crate::geometry::{Aabb, Kind, Primitive, Shape, V3};
use crate::map_id::MapId;
use parry3d::math::{Pose as PPose, Rot3};
use parry3d::query::{self, ShapeCastOptions};
use parry3d::shape::{Ball, Compound, HalfSpace, SharedShape};
use std::sync::OnceLock;

/// Side of one render-grid cell, m.
pub const RENDER_CELL_M: f32 = 8.0;

/// Colours and light of a map family.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Palette {
    /// Sky colour straight up.
    pub sky_zenith: [u8; 3],
    /// Sky colour at the horizon (also the fog colour).
    pub sky_horizon: [u8; 3],
    /// Ground colour of open land.
    pub ground: [u8; 3],
    /// Ground colour of streets (or paving).
    pub road: [u8; 3],
    /// Colour of the 10 m ground lines (parallax cue).
    pub line: [u8; 3],
    /// Fog length, m: contrast falls to 1/e at this distance (depth cue).
    pub fog_m: f32,
    /// Direction towards the sun (z-up frame, unit).
    pub sun: [f32; 3],
}

/// Street layout used to paint the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Streets {
    /// A regular grid: a street of `width` every `pitch` metres from `origin`.
    Grid {
        /// Distance between street centre lines, m.
        pitch: f32,
        /// Street width, m.
        width: f32,
        /// Coordinate of a street centre line, m (both axes).
        origin: f32,
    },
    /// No street grid: paving everywhere (irregular towns).
    Paved,
}

/// One contact of the vehicle's body with the world.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Contact {
    /// Fraction of the swept segment travelled when contact happens (0..=1).
    pub fraction: f32,
    /// What was hit.
    pub kind: ContactKind,
}

/// What the body touched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ContactKind {
    /// The ground plane.
    Ground,
    /// A map primitive of this kind.
    Object(Kind),
}

impl ContactKind {
    /// Lowercase name for reports: `ground`, `building`, `canopy`, `pole`, ...
    pub const fn name(self) -> &'static str {
        match self {
            ContactKind::Ground => "ground",
            ContactKind::Object(k) => match k {
                Kind::Building => "building",
                Kind::Trunk => "trunk",
                Kind::Canopy => "canopy",
                Kind::Pole => "pole",
                Kind::Wall => "wall",
                Kind::Overhang => "overhang",
                Kind::Tank => "tank",
                Kind::Target => "target",
                Kind::Distractor => "distractor",
            },
        }
    }
}

/// The lazily built parry3d collision model of a world.
struct Collider {
    compound: Option<Compound>,
    kinds: Vec<Kind>,
}

/// The immutable geometry of one map. Share it with `Arc<World>`.
pub struct World {
    map: Option<MapId>,
    half_size: f32,
    prims: Vec<Primitive>,
    grid: RenderGrid,
    palette: Palette,
    streets: Streets,
    max_top: f32,
    collider: OnceLock<Collider>,
}

impl std::fmt::Debug for World {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("World")
            .field("map", &self.map)
            .field("half_size", &self.half_size)
            .field("primitives", &self.prims.len())
            .finish()
    }
}

/// A uniform 2-D grid over the map holding, per cell, the primitives whose
/// footprint overlaps it and their highest top (so rays above it skip the cell).
pub(crate) struct RenderGrid {
    pub(crate) x0: f32,
    pub(crate) y0: f32,
    pub(crate) n: usize,
    pub(crate) cell: f32,
    pub(crate) start: Vec<u32>,
    pub(crate) items: Vec<u32>,
    pub(crate) top: Vec<f32>,
}

impl RenderGrid {
    fn build(half: f32, prims: &[Primitive]) -> Self {
        let cell = RENDER_CELL_M;
        let n = ((2.0 * half) / cell).ceil().max(1.0) as usize;
        let (x0, y0) = (-half, -half);
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); n * n];
        let mut top = vec![f32::NEG_INFINITY; n * n];
        for (i, p) in prims.iter().enumerate() {
            let b = p.shape.aabb();
            let (i0, j0) = Self::clamp_cell(x0, y0, cell, n, b.min.x, b.min.y);
            let (i1, j1) = Self::clamp_cell(x0, y0, cell, n, b.max.x, b.max.y);
            for ix in i0..=i1 {
                for iy in j0..=j1 {
                    let c = ix * n + iy;
                    lists[c].push(i as u32);
                    top[c] = top[c].max(b.max.z);
                }
            }
        }
        let mut start = Vec::with_capacity(n * n + 1);
        let mut items = Vec::new();
        for l in &lists {
            start.push(items.len() as u32);
            items.extend_from_slice(l);
        }
        start.push(items.len() as u32);
        RenderGrid { x0, y0, n, cell, start, items, top }
    }

    fn clamp_cell(x0: f32, y0: f32, cell: f32, n: usize, x: f32, y: f32) -> (usize, usize) {
        let i = (((x - x0) / cell).floor() as i64).clamp(0, n as i64 - 1) as usize;
        let j = (((y - y0) / cell).floor() as i64).clamp(0, n as i64 - 1) as usize;
        (i, j)
    }

    #[inline]
    pub(crate) fn cell_items(&self, c: usize) -> &[u32] {
        &self.items[self.start[c] as usize..self.start[c + 1] as usize]
    }
}

impl World {
    /// A world from explicit primitives over the square `[-half_size, half_size]²`
    /// (hand-built scenes for tests and tools). Primitives outside the square are kept for
    /// collision but clamped into the border cells for rendering.
    pub fn from_primitives(half_size: f32, prims: Vec<Primitive>, palette: Palette, streets: Streets) -> World {
        Self::build(None, half_size, prims, palette, streets)
    }

    pub(crate) fn build(
        map: Option<MapId>,
        half_size: f32,
        prims: Vec<Primitive>,
        palette: Palette,
        streets: Streets,
    ) -> World {
        let grid = RenderGrid::build(half_size, &prims);
        let max_top = prims.iter().map(|p| p.shape.aabb().max.z).fold(0.0f32, f32::max);
        World { map, half_size, prims, grid, palette, streets, max_top, collider: OnceLock::new() }
    }

    /// The map this world was generated from (None for hand-built scenes).
    pub fn map(&self) -> Option<MapId> {
        self.map
    }
    /// Half the side of the square map, m (the map spans `[-h, h]` north and east).
    pub fn half_size(&self) -> f32 {
        self.half_size
    }
    /// All primitives.
    pub fn primitives(&self) -> &[Primitive] {
        &self.prims
    }
    /// The palette.
    pub fn palette(&self) -> &Palette {
        &self.palette
    }
    /// The street layout.
    pub fn streets(&self) -> Streets {
        self.streets
    }
    /// The highest point of any primitive, m above ground.
    pub fn max_top(&self) -> f32 {
        self.max_top
    }
    pub(crate) fn grid(&self) -> &RenderGrid {
        &self.grid
    }

    /// Primitive indices whose footprint overlaps the horizontal square around `(x, y)`.
    pub(crate) fn near(&self, x: f32, y: f32, r: f32, out: &mut Vec<u32>) {
        out.clear();
        let g = &self.grid;
        let (i0, j0) = RenderGrid::clamp_cell(g.x0, g.y0, g.cell, g.n, x - r, y - r);
        let (i1, j1) = RenderGrid::clamp_cell(g.x0, g.y0, g.cell, g.n, x + r, y + r);
        for ix in i0..=i1 {
            for iy in j0..=j1 {
                out.extend_from_slice(g.cell_items(ix * g.n + iy));
            }
        }
        out.sort_unstable();
        out.dedup();
    }

    /// Distance from a point to the nearest primitive or the ground, capped at `cap`
    /// (exact below the cap). Cheap: searches only the render cells within `cap`.
    pub fn clearance(&self, p: V3, cap: f32) -> f32 {
        let mut ids = Vec::new();
        self.near(p.x, p.y, cap, &mut ids);
        let mut d = p.z.min(cap);
        for &i in &ids {
            d = d.min(self.prims[i as usize].shape.distance(p));
        }
        d
    }

    /// Height of the highest primitive top whose footprint covers `(x, y)` (0 = open ground).
    pub fn surface_height(&self, x: f32, y: f32) -> f32 {
        let mut ids = Vec::new();
        self.near(x, y, 0.0, &mut ids);
        let mut h = 0.0f32;
        for &i in &ids {
            let s = &self.prims[i as usize].shape;
            if s.distance(V3::new(x, y, s.aabb().max.z)) <= 1e-4 {
                h = h.max(s.aabb().max.z);
            }
        }
        h
    }

    fn collider(&self) -> &Collider {
        self.collider.get_or_init(|| {
            let shapes: Vec<(PPose, SharedShape)> = self.prims.iter().map(|p| parry_shape(&p.shape)).collect();
            let kinds = self.prims.iter().map(|p| p.kind).collect();
            Collider { compound: if shapes.is_empty() { None } else { Some(Compound::new(shapes)) }, kinds }
        })
    }

    /// Builds the parry3d collision model now (it is otherwise built on first use).
    pub fn prepare_collision(&self) {
        let _ = self.collider();
    }

    /// Sweeps a ball of `radius` from `from` to `to` against the ground, the map and
    /// `extra` (route objects) with parry3d shape casts; the first contact, if any.
    pub fn sweep(&self, from: V3, to: V3, radius: f32, extra: &[Primitive]) -> Option<Contact> {
        let ball = Ball::new(radius);
        let pose = PPose::from_translation(from);
        let vel = to - from;
        let opts = ShapeCastOptions { max_time_of_impact: 1.0, ..Default::default() };
        let mut best: Option<Contact> = None;
        let mut consider = |toi: f32, kind: ContactKind| {
            if best.is_none_or(|b| toi < b.fraction) {
                best = Some(Contact { fraction: toi.clamp(0.0, 1.0), kind });
            }
        };
        let ground = HalfSpace::new(V3::Z);
        if let Ok(Some(hit)) = query::cast_shapes(&pose, vel, &ball, &PPose::IDENTITY, V3::ZERO, &ground, opts) {
            consider(hit.time_of_impact, ContactKind::Ground);
        }
        let col = self.collider();
        if let Some(c) = &col.compound {
            if let Ok(Some(hit)) = query::cast_shapes(&pose, vel, &ball, &PPose::IDENTITY, V3::ZERO, c, opts) {
                consider(hit.time_of_impact, ContactKind::Object(col.kinds[hit.subshape2 as usize]));
            }
        }
        for p in extra {
            let (ppose, shape) = parry_shape(&p.shape);
            if let Ok(Some(hit)) = query::cast_shapes(&pose, vel, &ball, &ppose, V3::ZERO, &*shape.0, opts) {
                consider(hit.time_of_impact, ContactKind::Object(p.kind));
            }
        }
        best
    }

    /// Exact distance (parry3d) from a point to the ground, the map and `extra`.
    pub fn distance(&self, p: V3, extra: &[Primitive]) -> f32 {
        let ball = Ball::new(1e-3);
        let pose = PPose::from_translation(p);
        let mut d = p.z;
        if let Some(c) = &self.collider().compound {
            if let Ok(r) = query::distance(&pose, &ball, &PPose::IDENTITY, c) {
                d = d.min(r.distance + 1e-3);
            }
        }
        for e in extra {
            d = d.min(e.shape.distance(p));
        }
        d
    }

    /// A bounding box of the whole map (ground to highest top).
    pub fn bounds(&self) -> Aabb {
        Aabb {
            min: V3::new(-self.half_size, -self.half_size, 0.0),
            max: V3::new(self.half_size, self.half_size, self.max_top),
        }
    }
}

/// The parry3d shape of a primitive and where it sits.
pub(crate) fn parry_shape(s: &Shape) -> (PPose, SharedShape) {
    match *s {
        Shape::Box { min, max } => {
            let (mn, mx) = (V3::from(min), V3::from(max));
            let h = (mx - mn) * 0.5;
            (PPose::from_translation((mn + mx) * 0.5), SharedShape::cuboid(h.x, h.y, h.z))
        }
        Shape::Cylinder { center, radius, z0, z1 } => {
            // parry's cylinders stand on their y axis; turn y onto z.
            let rot = Rot3::from_rotation_x(std::f32::consts::FRAC_PI_2);
            let c = V3::new(center[0], center[1], 0.5 * (z0 + z1));
            (PPose::from_parts(c, rot), SharedShape::cylinder(0.5 * (z1 - z0), radius))
        }
        Shape::Sphere { center, radius } => (PPose::from_translation(V3::from(center)), SharedShape::ball(radius)),
    }
}
