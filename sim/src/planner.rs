//! The privileged planner: weighted A* on a 3-D occupancy grid inflated by a
//! clearance, then shortcut-smoothed with parry3d sweeps so every segment of the
//! final path keeps [`SAFE_RADIUS_M`] from all geometry.

use crate::geometry::{Primitive, V3};
pub use crate::occupancy::{Occupancy, CEILING_M, INFLATE_M, VOXEL_M};
use crate::world::World;
use std::cell::RefCell;
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashSet};

/// Radius of the ball swept along every smoothed segment, m (body 0.4 m + margin).
pub const SAFE_RADIUS_M: f32 = 1.3;
/// Give up after this many node expansions.
const MAX_EXPANSIONS: usize = 1_500_000;
/// Heuristic weight (> 1 trades optimality for speed; paths are smoothed anyway).
const HEURISTIC_WEIGHT: f32 = 1.25;
/// Extra cost factor of the vertical part of a move (climbs are slower per step).
const VERTICAL_COST: f32 = 1.3;

/// Why no path was found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// No free voxel near the start.
    #[error("no free space within 8 m of the start ({0:?})")]
    StartBlocked([f32; 3]),
    /// No free voxel near the goal.
    #[error("no free space within 8 m of the goal ({0:?})")]
    GoalBlocked([f32; 3]),
    /// The search exhausted its budget or the free space.
    #[error("no path found after {expansions} expansions")]
    NoPath {
        /// Nodes expanded.
        expansions: usize,
    },
}

struct Scratch {
    g: Vec<f32>,
    parent: Vec<u32>,
    stamp: Vec<u32>,
    closed: Vec<u32>,
    generation: u32,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> =
        const { RefCell::new(Scratch { g: Vec::new(), parent: Vec::new(), stamp: Vec::new(), closed: Vec::new(), generation: 0 }) };
}

/// A planned path: polyline (z-up frame) and its length.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Vertices from the start to the goal.
    pub points: Vec<V3>,
    /// Polyline length, m.
    pub length_m: f32,
}

/// Plans a path from `start` to `goal` in `world` avoiding `extra` objects too.
pub fn plan(world: &World, extra: &[Primitive], start: V3, goal: V3) -> Result<Plan, PlanError> {
    let occ = Occupancy::of(world);
    let occ = &*occ;
    let mut extra_blocked: HashSet<usize> = HashSet::new();
    for p in extra {
        extra_blocked.extend(occ.covered(p));
    }
    let free = |idx: usize| !occ.blocked(idx) && !extra_blocked.contains(&idx);
    let s = nearest_free(world, extra, occ, &free, start).ok_or(PlanError::StartBlocked(start.into()))?;
    let t = nearest_free(world, extra, occ, &free, goal).ok_or(PlanError::GoalBlocked(goal.into()))?;
    let cells = astar(occ, &free, s, t)?;
    let mut raw = Vec::with_capacity(cells.len() + 2);
    raw.push(start);
    raw.extend(cells.iter().map(|&c| occ.center_idx(c)));
    raw.push(goal);
    let points = smooth(world, extra, &raw);
    let length_m = polyline_length(&points);
    Ok(Plan { points, length_m })
}

/// Length of a polyline, m.
pub fn polyline_length(points: &[V3]) -> f32 {
    points.windows(2).map(|w| (w[1] - w[0]).length()).sum()
}

fn nearest_free(
    world: &World,
    extra: &[Primitive],
    occ: &Occupancy,
    free: &impl Fn(usize) -> bool,
    p: V3,
) -> Option<usize> {
    let (ci, cj, ck) = occ.cell_of_clamped(p);
    let r = 4i64;
    let mut cands: Vec<(f32, usize)> = Vec::new();
    for di in -r..=r {
        for dj in -r..=r {
            for dk in -r..=r {
                let (i, j, k) = (ci as i64 + di, cj as i64 + dj, ck as i64 + dk);
                if i < 0 || j < 0 || k < 0 || i >= occ.nx as i64 || j >= occ.nx as i64 || k >= occ.nz as i64 {
                    continue;
                }
                let idx = occ.index(i as usize, j as usize, k as usize);
                if free(idx) {
                    cands.push(((occ.center_idx(idx) - p).length(), idx));
                }
            }
        }
    }
    cands.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    cands.into_iter().take(24).find(|&(_, idx)| world.sweep(p, occ.center_idx(idx), 0.6, extra).is_none()).map(|c| c.1)
}

fn astar(occ: &Occupancy, free: &impl Fn(usize) -> bool, s: usize, t: usize) -> Result<Vec<usize>, PlanError> {
    SCRATCH.with(|cell| {
        let mut sc = cell.borrow_mut();
        let n = occ.len();
        if sc.g.len() < n {
            sc.g = vec![0.0; n];
            sc.parent = vec![0; n];
            sc.stamp = vec![0; n];
            sc.closed = vec![0; n];
            sc.generation = 0;
        }
        sc.generation = sc.generation.wrapping_add(1);
        if sc.generation == 0 {
            sc.stamp.iter_mut().for_each(|v| *v = 0);
            sc.closed.iter_mut().for_each(|v| *v = 0);
            sc.generation = 1;
        }
        let gen = sc.generation;
        let goal = occ.center_idx(t);
        let h = |idx: usize| (occ.center_idx(idx) - goal).length() * HEURISTIC_WEIGHT;
        let mut heap = BinaryHeap::new();
        sc.g[s] = 0.0;
        sc.stamp[s] = gen;
        sc.parent[s] = s as u32;
        heap.push(Reverse((h(s).to_bits(), s as u32)));
        let mut expansions = 0usize;
        let mut offsets = Vec::with_capacity(26);
        for di in -1i64..=1 {
            for dj in -1i64..=1 {
                for dk in -1i64..=1 {
                    if (di, dj, dk) != (0, 0, 0) {
                        let cost = ((di * di + dj * dj) as f32 + (dk * dk) as f32 * VERTICAL_COST * VERTICAL_COST)
                            .sqrt()
                            * VOXEL_M;
                        offsets.push((di, dj, dk, cost));
                    }
                }
            }
        }
        while let Some(Reverse((_, u))) = heap.pop() {
            let u = u as usize;
            if sc.closed[u] == gen {
                continue;
            }
            sc.closed[u] = gen;
            if u == t {
                let mut path = vec![t];
                let mut c = t;
                while c != s {
                    c = sc.parent[c] as usize;
                    path.push(c);
                }
                path.reverse();
                return Ok(path);
            }
            expansions += 1;
            if expansions > MAX_EXPANSIONS {
                break;
            }
            let (i, j, k) = occ.unindex(u);
            let gu = sc.g[u];
            for &(di, dj, dk, cost) in &offsets {
                let (a, b, c) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
                if a < 0 || b < 0 || c < 0 || a >= occ.nx as i64 || b >= occ.nx as i64 || c >= occ.nz as i64 {
                    continue;
                }
                let v = occ.index(a as usize, b as usize, c as usize);
                if sc.closed[v] == gen || !free(v) {
                    continue;
                }
                let gv = gu + cost;
                if sc.stamp[v] != gen || gv < sc.g[v] {
                    sc.stamp[v] = gen;
                    sc.g[v] = gv;
                    sc.parent[v] = u as u32;
                    heap.push(Reverse(((gv + h(v)).to_bits(), v as u32)));
                }
            }
        }
        Err(PlanError::NoPath { expansions })
    })
}

/// Greedy shortcutting: from each kept vertex jump to the farthest later vertex
/// reachable by a segment the safety ball can sweep without contact.
fn smooth(world: &World, extra: &[Primitive], raw: &[V3]) -> Vec<V3> {
    let mut out = vec![raw[0]];
    let mut i = 0;
    while i + 1 < raw.len() {
        let mut best = i + 1;
        // Exponential then linear probing keeps the number of sweeps small.
        let mut step = 1;
        let mut j = i + 1;
        while j < raw.len() {
            if world.sweep(raw[i], raw[j], SAFE_RADIUS_M, extra).is_none() {
                best = j;
                j += step;
                step *= 2;
            } else {
                break;
            }
        }
        // Refine between best and the failing probe.
        let hi = j.min(raw.len());
        let mut k = best + 1;
        while k < hi {
            if world.sweep(raw[i], raw[k], SAFE_RADIUS_M, extra).is_none() {
                best = k;
                k += 1;
            } else {
                break;
            }
        }
        out.push(raw[best]);
        i = best;
    }
    out
}
