//! World primitives: axis-aligned boxes, vertical cylinders and spheres, with
//! their materials, analytic ray intersection and exact point distance.
//!
//! Geometry inside the world uses a z-up frame, `V3 { x: north, y: east, z: up }`
//! (metres), so that heights read naturally; [`to_v3`] and [`to_ned`] convert at
//! the public API, which speaks NED like the rest of the project.

use aerodpo_core::Ned;
use serde::{Deserialize, Serialize};

/// A 3-vector in the world's z-up frame (x north, y east, z up), metres.
pub type V3 = parry3d::math::Vector;

/// NED → z-up.
pub fn to_v3(n: Ned) -> V3 {
    V3::new(n.north, n.east, -n.down)
}

/// z-up → NED.
pub fn to_ned(v: V3) -> Ned {
    Ned::new(v.x, v.y, -v.z)
}

/// The solid shape of one primitive.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// An axis-aligned box between two corners (z-up frame).
    Box {
        /// Minimum corner.
        min: [f32; 3],
        /// Maximum corner.
        max: [f32; 3],
    },
    /// A vertical cylinder with flat caps.
    Cylinder {
        /// Axis position (north, east), m.
        center: [f32; 2],
        /// Radius, m.
        radius: f32,
        /// Bottom height, m.
        z0: f32,
        /// Top height, m.
        z1: f32,
    },
    /// A sphere.
    Sphere {
        /// Centre (z-up frame).
        center: [f32; 3],
        /// Radius, m.
        radius: f32,
    },
}

/// How a surface is textured by the renderer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Texture {
    /// Uniform colour.
    Plain,
    /// Facade with a grid of windows (window colour is darker/bluish).
    Facade,
    /// Leafy noise for canopies.
    Foliage,
    /// Horizontal stripes (metal towers, tanks).
    Stripes,
    /// Fine checker (crates, brick).
    Checker,
}

/// What a primitive is, for maps, plots and tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Kind {
    /// A building body or roof structure.
    Building,
    /// A tree trunk.
    Trunk,
    /// A tree canopy.
    Canopy,
    /// A pole, mast, chimney or tower.
    Pole,
    /// A wall or fence.
    Wall,
    /// A bridge, skybridge, arch, jib or pipe bridge (something one may pass under).
    Overhang,
    /// A storage tank or similar bulky cylinder.
    Tank,
    /// The route's target object.
    Target,
    /// A distractor object of another category.
    Distractor,
}

/// One solid primitive with its look.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Primitive {
    /// The shape.
    pub shape: Shape,
    /// Base colour, sRGB.
    pub color: [u8; 3],
    /// Texture.
    pub texture: Texture,
    /// What it is.
    pub kind: Kind,
}

/// An axis-aligned bounding box (z-up frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Minimum corner.
    pub min: V3,
    /// Maximum corner.
    pub max: V3,
}

impl Shape {
    /// A box from its footprint and height range.
    pub fn boxed(x0: f32, y0: f32, z0: f32, x1: f32, y1: f32, z1: f32) -> Shape {
        Shape::Box { min: [x0.min(x1), y0.min(y1), z0.min(z1)], max: [x0.max(x1), y0.max(y1), z0.max(z1)] }
    }

    /// Bounding box.
    pub fn aabb(&self) -> Aabb {
        match *self {
            Shape::Box { min, max } => Aabb { min: V3::from(min), max: V3::from(max) },
            Shape::Cylinder { center, radius, z0, z1 } => Aabb {
                min: V3::new(center[0] - radius, center[1] - radius, z0),
                max: V3::new(center[0] + radius, center[1] + radius, z1),
            },
            Shape::Sphere { center, radius } => {
                let c = V3::from(center);
                Aabb { min: c - V3::splat(radius), max: c + V3::splat(radius) }
            }
        }
    }

    /// Exact Euclidean distance from a point to the solid (0 inside).
    pub fn distance(&self, p: V3) -> f32 {
        match *self {
            Shape::Box { min, max } => {
                let dx = (min[0] - p.x).max(0.0).max(p.x - max[0]);
                let dy = (min[1] - p.y).max(0.0).max(p.y - max[1]);
                let dz = (min[2] - p.z).max(0.0).max(p.z - max[2]);
                (dx * dx + dy * dy + dz * dz).sqrt()
            }
            Shape::Cylinder { center, radius, z0, z1 } => {
                let r = ((p.x - center[0]).powi(2) + (p.y - center[1]).powi(2)).sqrt();
                let dr = (r - radius).max(0.0);
                let dz = (z0 - p.z).max(0.0).max(p.z - z1);
                (dr * dr + dz * dz).sqrt()
            }
            Shape::Sphere { center, radius } => ((p - V3::from(center)).length() - radius).max(0.0),
        }
    }

    /// Nearest ray hit `t` in `(t_min, t_max)` with the outward normal, for the ray
    /// `o + t·d` (`d` need not be unit length).
    #[inline]
    pub fn ray_hit(&self, o: V3, d: V3, t_min: f32, t_max: f32) -> Option<(f32, V3)> {
        match *self {
            Shape::Box { min, max } => ray_box(o, d, V3::from(min), V3::from(max), t_min, t_max),
            Shape::Cylinder { center, radius, z0, z1 } => ray_cylinder(o, d, center, radius, z0, z1, t_min, t_max),
            Shape::Sphere { center, radius } => ray_sphere(o, d, V3::from(center), radius, t_min, t_max),
        }
    }
}

#[inline]
fn ray_box(o: V3, d: V3, min: V3, max: V3, t_min: f32, t_max: f32) -> Option<(f32, V3)> {
    let mut t0 = t_min;
    let mut t1 = t_max;
    let mut axis = 3usize;
    let mut sign = 0.0f32;
    for a in 0..3 {
        let (oa, da, lo, hi) = (o[a], d[a], min[a], max[a]);
        if da.abs() < 1e-12 {
            if oa < lo || oa > hi {
                return None;
            }
            continue;
        }
        let inv = 1.0 / da;
        let (mut n, mut f) = ((lo - oa) * inv, (hi - oa) * inv);
        let mut s = -1.0;
        if n > f {
            std::mem::swap(&mut n, &mut f);
            s = 1.0;
        }
        if n > t0 {
            t0 = n;
            axis = a;
            sign = s;
        }
        if f < t1 {
            t1 = f;
        }
        if t0 > t1 {
            return None;
        }
    }
    if axis == 3 {
        // The origin is inside the box (or on its surface): report an immediate hit.
        return Some((t_min, -d.normalize_or_zero()));
    }
    let mut nrm = V3::ZERO;
    nrm[axis] = sign;
    Some((t0, nrm))
}

#[allow(clippy::too_many_arguments)]
#[inline]
fn ray_cylinder(o: V3, d: V3, c: [f32; 2], r: f32, z0: f32, z1: f32, t_min: f32, t_max: f32) -> Option<(f32, V3)> {
    let (ox, oy) = (o.x - c[0], o.y - c[1]);
    let a = d.x * d.x + d.y * d.y;
    let mut best: Option<(f32, V3)> = None;
    if a > 1e-12 {
        let b = ox * d.x + oy * d.y;
        let cc = ox * ox + oy * oy - r * r;
        let disc = b * b - a * cc;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            if t > t_min && t < t_max {
                let z = o.z + t * d.z;
                if z >= z0 && z <= z1 {
                    let nx = (ox + t * d.x) / r;
                    let ny = (oy + t * d.y) / r;
                    best = Some((t, V3::new(nx, ny, 0.0)));
                }
            }
        } else {
            return None;
        }
    } else if ox * ox + oy * oy > r * r {
        return None;
    }
    if d.z.abs() > 1e-12 {
        for (zc, nz) in [(z1, 1.0f32), (z0, -1.0f32)] {
            // Only the cap that faces the ray can be entered.
            if (nz > 0.0 && d.z >= 0.0) || (nz < 0.0 && d.z <= 0.0) {
                continue;
            }
            let t = (zc - o.z) / d.z;
            let lim = best.map_or(t_max, |b| b.0);
            if t > t_min && t < lim {
                let (px, py) = (ox + t * d.x, oy + t * d.y);
                if px * px + py * py <= r * r {
                    best = Some((t, V3::new(0.0, 0.0, nz)));
                }
            }
        }
    }
    best
}

#[inline]
fn ray_sphere(o: V3, d: V3, c: V3, r: f32, t_min: f32, t_max: f32) -> Option<(f32, V3)> {
    let oc = o - c;
    let a = d.dot(d);
    let b = oc.dot(d);
    let cc = oc.dot(oc) - r * r;
    let disc = b * b - a * cc;
    if disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    if t > t_min && t < t_max {
        Some((t, (oc + d * t) / r))
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_hits_box_cylinder_sphere() {
        let b = Shape::boxed(10.0, -1.0, 0.0, 12.0, 1.0, 5.0);
        let (t, n) = b.ray_hit(V3::new(0.0, 0.0, 2.0), V3::new(1.0, 0.0, 0.0), 0.0, 100.0).unwrap();
        assert!((t - 10.0).abs() < 1e-5 && n == V3::new(-1.0, 0.0, 0.0));
        assert!(b.ray_hit(V3::new(0.0, 0.0, 6.0), V3::new(1.0, 0.0, 0.0), 0.0, 100.0).is_none());
        let c = Shape::Cylinder { center: [5.0, 0.0], radius: 1.0, z0: 0.0, z1: 3.0 };
        let (t, n) = c.ray_hit(V3::new(0.0, 0.0, 1.0), V3::new(1.0, 0.0, 0.0), 0.0, 100.0).unwrap();
        assert!((t - 4.0).abs() < 1e-5 && (n.x + 1.0).abs() < 1e-5);
        // From above onto the cap.
        let (t, n) = c.ray_hit(V3::new(5.0, 0.0, 10.0), V3::new(0.0, 0.0, -1.0), 0.0, 100.0).unwrap();
        assert!((t - 7.0).abs() < 1e-5 && n.z == 1.0);
        let s = Shape::Sphere { center: [0.0, 5.0, 0.0], radius: 2.0 };
        let (t, _) = s.ray_hit(V3::ZERO, V3::new(0.0, 2.0, 0.0), 0.0, 100.0).unwrap();
        assert!((t - 1.5).abs() < 1e-5, "t is in units of |d|");
    }

    #[test]
    fn distances_are_exact() {
        let b = Shape::boxed(0.0, 0.0, 0.0, 1.0, 1.0, 1.0);
        assert!((b.distance(V3::new(4.0, 5.0, 0.5)) - 5.0).abs() < 1e-6);
        assert_eq!(b.distance(V3::new(0.5, 0.5, 0.5)), 0.0);
        let c = Shape::Cylinder { center: [0.0, 0.0], radius: 1.0, z0: 0.0, z1: 2.0 };
        assert!((c.distance(V3::new(4.0, 0.0, 6.0)) - 5.0).abs() < 1e-6);
        let s = Shape::Sphere { center: [0.0, 0.0, 0.0], radius: 1.0 };
        assert!((s.distance(V3::new(0.0, 3.0, 0.0)) - 2.0).abs() < 1e-6);
    }
}
