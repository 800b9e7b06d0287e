//! The occupancy grid the privileged planner searches: a world's primitives
//! rasterized into voxels, inflated by a clearance. Built from the geometry
//! alone; [`Occupancy::of`] keeps one per generated map (the world itself knows
//! nothing of planning).

use crate::geometry::{Primitive, V3};
use crate::map_id::MapId;
use crate::world::World;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

/// The grids of generated maps, each built once and shared. A map's world is a pure
/// function of its [`MapId`], so is its grid: the cache is never invalidated.
static GRIDS: Mutex<Option<HashMap<MapId, GridCell>>> = Mutex::new(None);

/// One map's grid, built once.
type GridCell = Arc<OnceLock<Arc<Occupancy>>>;

/// Horizontal and vertical voxel side, m.
pub const VOXEL_M: f32 = 2.0;
/// Voxel centres closer than this to any geometry (ground included) are blocked, m.
pub const INFLATE_M: f32 = 2.5;
/// The planner never climbs above this altitude, m.
pub const CEILING_M: f32 = 110.0;

/// A blocked/free voxel grid of one world.
pub struct Occupancy {
    x0: f32,
    y0: f32,
    pub(crate) nx: usize,
    pub(crate) nz: usize,
    bits: Vec<u64>,
}

impl Occupancy {
    /// The grid of `world`: shared per generated map (built on first use, by one thread
    /// while others wait for that map only); a hand-built world (no map id) gets a fresh one.
    pub fn of(world: &World) -> Arc<Occupancy> {
        let build = || Arc::new(Occupancy::build(world.half_size(), world.max_top(), world.primitives()));
        let Some(map) = world.map() else { return build() };
        let cell = GRIDS
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get_or_insert_with(HashMap::new)
            .entry(map)
            .or_default()
            .clone();
        cell.get_or_init(build).clone()
    }

    /// Rasterizes a world's primitives inflated by [`INFLATE_M`] (exact
    /// distances): a square map of half side `half` m, its highest top `max_top` m.
    pub fn build(half: f32, max_top: f32, primitives: &[Primitive]) -> Occupancy {
        let nx = ((2.0 * half) / VOXEL_M).ceil() as usize;
        let top = (max_top + 16.0).min(CEILING_M);
        let nz = (top / VOXEL_M).ceil() as usize;
        let total = nx * nx * nz;
        let mut occ = Occupancy { x0: -half, y0: -half, nx, nz, bits: vec![0; total.div_ceil(64)] };
        for k in 0..nz {
            if occ.center(0, 0, k).z < INFLATE_M {
                for i in 0..nx {
                    for j in 0..nx {
                        occ.set(occ.index(i, j, k));
                    }
                }
            }
        }
        for p in primitives {
            occ.rasterize(p);
        }
        occ
    }

    pub(crate) fn rasterize(&mut self, p: &Primitive) {
        for idx in self.covered(p) {
            self.set(idx);
        }
    }

    /// Voxels whose centre lies within [`INFLATE_M`] of the primitive.
    pub(crate) fn covered(&self, p: &Primitive) -> Vec<usize> {
        let b = p.shape.aabb();
        let lo = b.min - V3::splat(INFLATE_M);
        let hi = b.max + V3::splat(INFLATE_M);
        let (i0, j0, k0) = self.cell_of_clamped(lo);
        let (i1, j1, k1) = self.cell_of_clamped(hi);
        let mut out = Vec::new();
        for i in i0..=i1 {
            for j in j0..=j1 {
                for k in k0..=k1 {
                    if p.shape.distance(self.center(i, j, k)) < INFLATE_M {
                        out.push(self.index(i, j, k));
                    }
                }
            }
        }
        out
    }

    #[inline]
    pub(crate) fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.nx + j) * self.nz + k
    }
    #[inline]
    pub(crate) fn unindex(&self, idx: usize) -> (usize, usize, usize) {
        let k = idx % self.nz;
        let ij = idx / self.nz;
        (ij / self.nx, ij % self.nx, k)
    }
    #[inline]
    pub(crate) fn set(&mut self, idx: usize) {
        self.bits[idx / 64] |= 1 << (idx % 64);
    }
    /// True when the voxel is blocked.
    #[inline]
    pub fn blocked(&self, idx: usize) -> bool {
        self.bits[idx / 64] >> (idx % 64) & 1 == 1
    }
    /// Centre of a voxel (z-up frame).
    pub fn center(&self, i: usize, j: usize, k: usize) -> V3 {
        V3::new(self.x0 + (i as f32 + 0.5) * VOXEL_M, self.y0 + (j as f32 + 0.5) * VOXEL_M, (k as f32 + 0.5) * VOXEL_M)
    }
    pub(crate) fn center_idx(&self, idx: usize) -> V3 {
        let (i, j, k) = self.unindex(idx);
        self.center(i, j, k)
    }
    pub(crate) fn cell_of_clamped(&self, p: V3) -> (usize, usize, usize) {
        let c = |v: f32, o: f32, n: usize| (((v - o) / VOXEL_M).floor() as i64).clamp(0, n as i64 - 1) as usize;
        (c(p.x, self.x0, self.nx), c(p.y, self.y0, self.nx), c(p.z, 0.0, self.nz))
    }
    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.nx * self.nx * self.nz
    }
    /// True for an empty grid.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Fraction of blocked voxels.
    pub fn blocked_fraction(&self) -> f64 {
        let n: u64 = self.bits.iter().map(|w| w.count_ones() as u64).sum();
        n as f64 / self.len() as f64
    }
}
