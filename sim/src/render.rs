//! Ray-cast cameras: front and down, 90° FOV, square views stacked front over down
//! into one mosaic (RGB8 row-major + optional f32 planar depth in metres), written
//! straight into a caller's buffer in the `aerodpo_core::FrameLayout::mosaic` layout.
//!
//! Rays walk a uniform 2-D grid of the map (DDA), skipping cells whose tallest
//! primitive is below the ray; every pixel is a pure function of the scene and the
//! pose, so the bytes do not depend on how rows are spread over threads.

use crate::geometry::{Primitive, Texture, V3};
use crate::world::{Streets, World};
use aerodpo_core::apf::DepthCamera;
use aerodpo_core::{FrameError, FrameLayout, Pose};
use rayon::prelude::*;

/// Depth written where no surface is hit within range (sky), m.
pub const FAR_M: f32 = 300.0;

/// Why a mosaic could not be rendered.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RenderError {
    /// The view size is 0 or larger than the frame layout allows.
    #[error("bad view size: {0}")]
    Layout(#[from] FrameError),
    /// The RGB buffer has the wrong length.
    #[error("RGB buffer holds {got} bytes, the {size}-px mosaic needs {need}")]
    RgbLen {
        /// View size.
        size: u32,
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        need: usize,
    },
    /// The depth buffer has the wrong length.
    #[error("depth buffer holds {got} values, the {size}-px mosaic needs {need}")]
    DepthLen {
        /// View size.
        size: u32,
        /// Values given.
        got: usize,
        /// Values needed.
        need: usize,
    },
    /// The label buffer of [`render_mosaic_labelled`] has the wrong length.
    #[error("label buffer holds {got} values, the {size}-px mosaic needs {need}")]
    LabelLen {
        /// View size.
        size: u32,
        /// Values given.
        got: usize,
        /// Values needed.
        need: usize,
    },
}

#[derive(Clone, Copy)]
enum What {
    Sky,
    Ground,
    Prim(u32),
    Extra(u32),
}

struct Cam {
    o: V3,
    axis: V3,
    right: V3,
    up: V3,
}

/// The two cameras at a pose: front (optical axis along the heading, image up = up)
/// and down (axis straight down, image up = the heading). Both: pinhole, 90° FOV,
/// focal length `size / 2` px, principal point at the view centre.
fn cameras(pose: &Pose) -> [Cam; 2] {
    let (sn, cs) = pose.yaw_rad.sin_cos();
    let o = crate::geometry::to_v3(pose.position);
    let fwd = V3::new(cs, sn, 0.0);
    let right = V3::new(-sn, cs, 0.0);
    let up = V3::Z;
    [Cam { o, axis: fwd, right, up }, Cam { o, axis: -up, right, up: fwd }]
}

/// One of the benchmark's five depth cameras at a pose (pinhole, 90° FOV like the
/// mosaic's): front and down as the mosaic's views; left, right and rear level, looking
/// to the side of or behind the heading, image up = up.
fn depth_camera(pose: &Pose, which: DepthCamera) -> Cam {
    let [front, down] = cameras(pose);
    let (o, fwd, right, up) = (front.o, front.axis, front.right, front.up);
    match which {
        DepthCamera::Front => front,
        DepthCamera::Down => down,
        DepthCamera::Left => Cam { o, axis: -right, right: fwd, up },
        DepthCamera::Right => Cam { o, axis: right, right: -fwd, up },
        DepthCamera::Rear => Cam { o, axis: -fwd, right: -right, up },
    }
}

/// Renders the planar depth (m; sky [`FAR_M`]) one of the five depth cameras sees from
/// `pose` into `out` (`view_size²` values, row-major, row 0 at the top): the cameras
/// the benchmark's collision check and the flywheel's warning read, beyond the two
/// the policy sees.
pub fn render_depth(
    world: &World,
    extras: &[Primitive],
    pose: &Pose,
    which: DepthCamera,
    view_size: u32,
    out: &mut [f32],
) -> Result<(), RenderError> {
    let s = view_size as usize;
    if view_size == 0 || out.len() != s * s {
        return Err(RenderError::DepthLen { size: view_size, got: out.len(), need: s * s });
    }
    let cam = depth_camera(pose, which);
    out.par_chunks_mut(s).enumerate().for_each(|(y, row)| {
        let b = 1.0 - (y as f32 + 0.5) * 2.0 / s as f32;
        for (x, d) in row.iter_mut().enumerate() {
            let a = (x as f32 + 0.5) * 2.0 / s as f32 - 1.0;
            let dir = cam.axis + cam.right * a + cam.up * b;
            *d = trace(world, extras, cam.o, dir, FAR_M).0;
        }
    });
    Ok(())
}

/// Which view of the mosaic a row belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    /// The front camera (top half).
    Front,
    /// The down camera (bottom half).
    Down,
}

/// The world point (NED) seen at mosaic pixel `(x, y)` (`y` counts rows of the whole
/// mosaic) at planar depth `depth_m`, for a mosaic rendered from `pose` — what a
/// depth-based planner (e.g. an artificial potential field) needs. `None` outside the
/// mosaic, or for a non-finite depth.
pub fn back_project(pose: &Pose, view_size: u32, x: u32, y: u32, depth_m: f32) -> Option<(View, aerodpo_core::Ned)> {
    if view_size == 0 || x >= view_size || y >= 2 * view_size || !depth_m.is_finite() {
        return None;
    }
    let cams = cameras(pose);
    let s = view_size as f32;
    let (view, cam, vy) =
        if y < view_size { (View::Front, &cams[0], y) } else { (View::Down, &cams[1], y - view_size) };
    let a = (x as f32 + 0.5) * 2.0 / s - 1.0;
    let b = 1.0 - (vy as f32 + 0.5) * 2.0 / s;
    let d = cam.axis + cam.right * a + cam.up * b;
    Some((view, crate::geometry::to_ned(cam.o + d * depth_m)))
}

/// Renders the mosaic seen from `pose` into `rgb` (and `depth`), in parallel over rows.
pub fn render_mosaic(
    world: &World,
    extras: &[Primitive],
    pose: &Pose,
    view_size: u32,
    rgb: &mut [u8],
    depth: Option<&mut [f32]>,
) -> Result<(), RenderError> {
    render_mosaic_labelled(world, extras, pose, view_size, rgb, depth, None)
}

/// [`render_mosaic`], and in `extra` (one value per pixel, the layout of the
/// depth plane) which of `extras` each pixel shows: `i + 1` for `extras[i]`, 0
/// for the world, the ground or the sky. A privileged label (e.g. where the
/// route's target is in view), never part of what a camera gives.
pub fn render_mosaic_labelled(
    world: &World,
    extras: &[Primitive],
    pose: &Pose,
    view_size: u32,
    rgb: &mut [u8],
    depth: Option<&mut [f32]>,
    extra: Option<&mut [u16]>,
) -> Result<(), RenderError> {
    let layout = FrameLayout::mosaic(view_size, depth.is_some())?;
    if rgb.len() != layout.rgb_len() {
        return Err(RenderError::RgbLen { size: view_size, got: rgb.len(), need: layout.rgb_len() });
    }
    let need = layout.pixels();
    if let Some(got) = depth.as_ref().map(|d| d.len()).filter(|&n| n != need) {
        return Err(RenderError::DepthLen { size: view_size, got, need });
    }
    if let Some(got) = extra.as_ref().map(|e| e.len()).filter(|&n| n != need) {
        return Err(RenderError::LabelLen { size: view_size, got, need });
    }
    let s = view_size as usize;
    let cams = cameras(pose);
    let row = |y: usize, rgb_row: &mut [u8], mut depth_row: Option<&mut [f32]>, mut extra_row: Option<&mut [u16]>| {
        let (cam, vy) = if y < s { (&cams[0], y) } else { (&cams[1], y - s) };
        let b = 1.0 - (vy as f32 + 0.5) * 2.0 / s as f32;
        for x in 0..s {
            let a = (x as f32 + 0.5) * 2.0 / s as f32 - 1.0;
            let d = cam.axis + cam.right * a + cam.up * b;
            let (c, t, what) = shade_ray(world, extras, cam.o, d);
            rgb_row[x * 3..x * 3 + 3].copy_from_slice(&c);
            if let Some(dr) = depth_row.as_deref_mut() {
                dr[x] = t;
            }
            if let Some(er) = extra_row.as_deref_mut() {
                er[x] = match what {
                    What::Extra(i) => (i + 1).min(u16::MAX as u32) as u16,
                    _ => 0,
                };
            }
        }
    };
    let rows = rgb.par_chunks_mut(s * 3).enumerate();
    match (depth, extra) {
        (Some(dep), Some(ext)) => rows
            .zip(dep.par_chunks_mut(s))
            .zip(ext.par_chunks_mut(s))
            .for_each(|(((y, r), d), e)| row(y, r, Some(d), Some(e))),
        (Some(dep), None) => rows.zip(dep.par_chunks_mut(s)).for_each(|((y, r), d)| row(y, r, Some(d), None)),
        (None, Some(ext)) => rows.zip(ext.par_chunks_mut(s)).for_each(|((y, r), e)| row(y, r, None, Some(e))),
        (None, None) => rows.for_each(|(y, r)| row(y, r, None, None)),
    }
    Ok(())
}

/// Casts one ray (`d` has unit component along the optical axis, so `t` is planar
/// depth) and returns its colour, its depth and what it hit.
#[inline]
fn shade_ray(world: &World, extras: &[Primitive], o: V3, d: V3) -> ([u8; 3], f32, What) {
    let (t, n, what) = trace(world, extras, o, d, FAR_M);
    let pal = world.palette();
    let dist = t * d.length();
    let horizon = rgbf(pal.sky_horizon);
    if let What::Sky = what {
        let e = (d.z / d.length()).max(0.0);
        let c = lerp3(horizon, rgbf(pal.sky_zenith), e.sqrt());
        return (to_u8(c), FAR_M, what);
    }
    let p = o + d * t;
    let (base, tex, nrm) = match what {
        What::Ground => (ground_colour(world, p), 1.0, V3::Z),
        What::Prim(i) => {
            let pr = &world.primitives()[i as usize];
            (rgbf(pr.color), texture(pr.texture, p, n), n)
        }
        What::Extra(i) => {
            let pr = &extras[i as usize];
            (rgbf(pr.color), texture(pr.texture, p, n), n)
        }
        What::Sky => unreachable!("handled above"),
    };
    let sun = V3::from(pal.sun);
    let light = 0.42 + 0.58 * nrm.dot(sun).max(0.0);
    let c = base * (light * tex);
    let f = (-dist / pal.fog_m).exp();
    (to_u8(c * f + horizon * (1.0 - f)), t, what)
}

#[inline]
fn rgbf(c: [u8; 3]) -> V3 {
    V3::new(c[0] as f32, c[1] as f32, c[2] as f32)
}
#[inline]
fn lerp3(a: V3, b: V3, t: f32) -> V3 {
    a + (b - a) * t
}
#[inline]
fn to_u8(c: V3) -> [u8; 3] {
    [c.x.clamp(0.0, 255.0) as u8, c.y.clamp(0.0, 255.0) as u8, c.z.clamp(0.0, 255.0) as u8]
}

#[inline]
fn hash3(x: i32, y: i32, z: i32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ (z as u32).wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^ (h >> 15)
}

#[inline]
fn frac(v: f32) -> f32 {
    v - v.floor()
}

/// Brightness factor of a texture at a surface point.
#[inline]
fn texture(t: Texture, p: V3, n: V3) -> f32 {
    match t {
        Texture::Plain => 1.0,
        Texture::Facade => {
            if n.z.abs() > 0.5 {
                // Roofs: a coarse checker of roofing panels.
                if ((p.x * 0.5).floor() as i32 + (p.y * 0.5).floor() as i32) & 1 == 0 {
                    0.82
                } else {
                    0.9
                }
            } else {
                let u = if n.x.abs() > n.y.abs() { p.y } else { p.x };
                let (fu, fv) = (frac(u / 3.0), frac(p.z / 3.5));
                if fu > 0.25 && fu < 0.75 && fv > 0.3 && fv < 0.8 && p.z > 1.0 {
                    0.45
                } else {
                    1.0
                }
            }
        }
        Texture::Foliage => {
            let h = hash3((p.x * 1.5).floor() as i32, (p.y * 1.5).floor() as i32, (p.z * 1.5).floor() as i32);
            0.7 + (h & 0xff) as f32 / 255.0 * 0.4
        }
        Texture::Stripes => {
            if (p.z.floor() as i32) & 1 == 0 {
                1.0
            } else {
                0.78
            }
        }
        Texture::Checker => {
            if ((p.x * 2.0).floor() as i32 + (p.y * 2.0).floor() as i32 + (p.z * 2.0).floor() as i32) & 1 == 0 {
                1.0
            } else {
                0.85
            }
        }
    }
}

/// The ground colour at a point: streets (dashed centre lines) or open land, a 2 m
/// checker and 10 m lines so that motion over the ground is visible.
fn ground_colour(world: &World, p: V3) -> V3 {
    let pal = world.palette();
    let checker = if ((p.x * 0.5).floor() as i32 + (p.y * 0.5).floor() as i32) & 1 == 0 { 1.0 } else { 0.9 };
    let grid10 = frac(p.x / 10.0) < 0.04 || frac(p.y / 10.0) < 0.04;
    match world.streets() {
        Streets::Grid { pitch, width, origin } => {
            let dx = ((p.x - origin) / pitch).round() * pitch + origin - p.x;
            let dy = ((p.y - origin) / pitch).round() * pitch + origin - p.y;
            let on_x = dx.abs() < width / 2.0;
            let on_y = dy.abs() < width / 2.0;
            if on_x || on_y {
                // Dashed centre line along each street.
                let centre = (on_x && dx.abs() < 0.15 && frac(p.y / 6.0) < 0.5)
                    || (on_y && dy.abs() < 0.15 && frac(p.x / 6.0) < 0.5);
                if centre && !(on_x && on_y) {
                    rgbf(pal.line)
                } else {
                    rgbf(pal.road) * checker
                }
            } else if grid10 {
                rgbf(pal.ground) * 0.8
            } else {
                rgbf(pal.ground) * checker
            }
        }
        Streets::Paved => {
            let h = hash3(p.x.floor() as i32, p.y.floor() as i32, 7);
            let tile = 0.85 + (h & 0x3f) as f32 / 63.0 * 0.2;
            let joint = frac(p.x) < 0.06 || frac(p.y) < 0.06;
            if grid10 {
                rgbf(pal.line)
            } else if joint {
                rgbf(pal.road) * 0.75
            } else {
                rgbf(pal.road) * tile
            }
        }
    }
}

/// Nearest hit along `o + t·d` for `t ∈ (0, t_far)`.
fn trace(world: &World, extras: &[Primitive], o: V3, d: V3, t_far: f32) -> (f32, V3, What) {
    let mut best_t = t_far;
    let mut best_n = V3::Z;
    let mut what = What::Sky;
    const T_MIN: f32 = 1e-4;
    if d.z < 0.0 {
        let tg = -o.z / d.z;
        if tg > 0.0 && tg < best_t {
            best_t = tg;
            what = What::Ground;
        }
    }
    for (i, p) in extras.iter().enumerate() {
        if let Some((t, n)) = p.shape.ray_hit(o, d, T_MIN, best_t) {
            best_t = t;
            best_n = n;
            what = What::Extra(i as u32);
        }
    }
    let g = world.grid();
    let max_top = world.max_top();
    if d.z >= 0.0 && o.z > max_top {
        return (best_t, best_n, what);
    }
    let size = g.cell * g.n as f32;
    // Clip the ray to the grid's square.
    let mut t0 = 0.0f32;
    let mut t1 = best_t;
    for (oa, da, lo) in [(o.x, d.x, g.x0), (o.y, d.y, g.y0)] {
        let hi = lo + size;
        if da.abs() < 1e-12 {
            if oa < lo || oa >= hi {
                return (best_t, best_n, what);
            }
        } else {
            let (mut a, mut b) = ((lo - oa) / da, (hi - oa) / da);
            if a > b {
                std::mem::swap(&mut a, &mut b);
            }
            t0 = t0.max(a);
            t1 = t1.min(b);
        }
    }
    if t0 >= t1 {
        return (best_t, best_n, what);
    }
    let px = o.x + d.x * t0;
    let py = o.y + d.y * t0;
    let n = g.n as i64;
    let mut ix = (((px - g.x0) / g.cell).floor() as i64).clamp(0, n - 1);
    let mut iy = (((py - g.y0) / g.cell).floor() as i64).clamp(0, n - 1);
    let (sx, sy) = (if d.x > 0.0 { 1 } else { -1 }, if d.y > 0.0 { 1 } else { -1 });
    let inv_x = if d.x.abs() > 1e-12 { 1.0 / d.x.abs() } else { f32::INFINITY };
    let inv_y = if d.y.abs() > 1e-12 { 1.0 / d.y.abs() } else { f32::INFINITY };
    let next_edge = |i: i64, s: i64, lo: f32| lo + (i + if s > 0 { 1 } else { 0 }) as f32 * g.cell;
    let mut tx = if inv_x.is_finite() { (next_edge(ix, sx, g.x0) - o.x) / d.x } else { f32::INFINITY };
    let mut ty = if inv_y.is_finite() { (next_edge(iy, sy, g.y0) - o.y) / d.y } else { f32::INFINITY };
    let (dtx, dty) = (g.cell * inv_x, g.cell * inv_y);
    let prims = world.primitives();
    let mut t_cur = t0;
    loop {
        let t_exit = tx.min(ty).min(t1);
        let c = (ix as usize) * g.n + iy as usize;
        let z_lo = (o.z + d.z * t_cur).min(o.z + d.z * t_exit);
        if z_lo <= g.top[c] {
            for &pi in g.cell_items(c) {
                if let Some((t, nn)) = prims[pi as usize].shape.ray_hit(o, d, T_MIN, best_t) {
                    best_t = t;
                    best_n = nn;
                    what = What::Prim(pi);
                }
            }
        }
        if best_t <= t_exit || t_exit >= t1 {
            break;
        }
        if d.z > 0.0 && o.z + d.z * t_exit > max_top {
            break;
        }
        t_cur = t_exit;
        if tx < ty {
            ix += sx;
            tx += dtx;
            if ix < 0 || ix >= n {
                break;
            }
        } else {
            iy += sy;
            ty += dty;
            if iy < 0 || iy >= n {
                break;
            }
        }
    }
    (best_t, best_n, what)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Kind, Shape};
    use crate::world::Palette;
    use aerodpo_core::Ned;

    fn pal() -> Palette {
        Palette {
            sky_zenith: [0, 0, 255],
            sky_horizon: [200, 200, 255],
            ground: [0, 200, 0],
            road: [50, 50, 50],
            line: [255, 255, 255],
            fog_m: 1e9,
            sun: [0.0, 0.0, 1.0],
        }
    }

    #[test]
    fn labels_mark_the_extras_and_leave_the_image_unchanged() {
        // A post 15 m ahead (extra 1 of 2), another far to the left out of view.
        let post = |x: f32, y: f32| Primitive {
            shape: Shape::boxed(x - 1.0, y - 1.0, 0.0, x + 1.0, y + 1.0, 12.0),
            color: [255, 0, 0],
            texture: Texture::Plain,
            kind: Kind::Target,
        };
        let extras = [post(-40.0, -40.0), post(15.0, 0.0)];
        let w = World::from_primitives(60.0, vec![], pal(), Streets::Paved);
        let s = 32u32;
        let layout = FrameLayout::mosaic(s, true).unwrap();
        let pose = Pose { position: Ned::new(0.0, 0.0, -10.0), yaw_rad: 0.0 };
        let (mut rgb, mut rgb2) = (vec![0u8; layout.rgb_len()], vec![0u8; layout.rgb_len()]);
        let mut depth = vec![0f32; layout.pixels()];
        let mut labels = vec![9u16; layout.pixels()];
        render_mosaic(&w, &extras, &pose, s, &mut rgb, None).unwrap();
        render_mosaic_labelled(&w, &extras, &pose, s, &mut rgb2, Some(&mut depth), Some(&mut labels)).unwrap();
        assert_eq!(rgb, rgb2, "labels change nothing in the image");
        let n = s as usize;
        // The post fills the middle of the front view, at its planar depth (14 m to its face).
        let mid = (n / 2) * n + n / 2;
        assert_eq!(labels[mid], 2);
        assert!((depth[mid] - 14.0).abs() < 1e-3, "{}", depth[mid]);
        // The front view's corners (sky, ground) and the whole down view are not the post.
        assert_eq!(labels[0], 0);
        assert_eq!(labels[(n - 1) * n], 0);
        assert!(labels[n * n..].iter().all(|&l| l == 0));
        assert!(!labels.contains(&1), "the other extra is out of view");
        let on_post = labels[..n * n].iter().filter(|&&l| l == 2).count();
        assert!(on_post > 8 && on_post < n * n / 2, "{on_post}");
        // A wrong-sized label buffer is refused by name.
        let mut short = vec![0u16; 3];
        let e = render_mosaic_labelled(&w, &extras, &pose, s, &mut rgb2, None, Some(&mut short)).unwrap_err();
        assert!(matches!(e, RenderError::LabelLen { got: 3, .. }), "{e}");
    }

    #[test]
    fn depth_is_planar_and_views_look_the_right_way() {
        // A wall 20 m north of the origin, 30 m tall, and open ground.
        let wall = Primitive {
            shape: Shape::boxed(20.0, -50.0, 0.0, 22.0, 50.0, 30.0),
            color: [255, 0, 0],
            texture: Texture::Plain,
            kind: Kind::Wall,
        };
        let w = World::from_primitives(60.0, vec![wall], pal(), Streets::Paved);
        let s = 16u32;
        let layout = FrameLayout::mosaic(s, true).unwrap();
        let mut rgb = vec![0u8; layout.rgb_len()];
        let mut depth = vec![0f32; layout.pixels()];
        let pose = Pose { position: Ned::new(0.0, 0.0, -10.0), yaw_rad: 0.0 };
        render_mosaic(&w, &[], &pose, s, &mut rgb, Some(&mut depth)).unwrap();
        // Front view: every pixel above the horizon that hits the wall is at planar depth 20.
        for y in 0..(s as usize / 2) {
            for x in 0..s as usize {
                assert!((depth[y * s as usize + x] - 20.0).abs() < 1e-3, "({x},{y}) {}", depth[y * s as usize + x]);
                assert!(rgb[(y * s as usize + x) * 3] > 100, "the wall is red");
            }
        }
        // Down view: the ground 10 m below, planar depth 10 everywhere.
        for d in &depth[(s * s) as usize..] {
            assert!((d - 10.0).abs() < 1e-3);
        }
        // Back-projecting any wall pixel lands on the wall's face (north = 20).
        let (view, p) = back_project(&pose, s, 3, 2, depth[2 * s as usize + 3]).unwrap();
        assert_eq!(view, View::Front);
        assert!((p.north - 20.0).abs() < 1e-3 && p.east < 0.0 && p.down < -10.0, "{p:?}");
        let (view, p) = back_project(&pose, s, 15, s + 15, depth[(s * s + 15 * s + 15) as usize]).unwrap();
        assert_eq!(view, View::Down);
        assert!(
            p.down.abs() < 1e-3 && p.north < 0.0 && p.east > 0.0,
            "bottom-right of the down view is behind-right: {p:?}"
        );
        assert!(back_project(&pose, s, s, 0, 1.0).is_none());
        // Turning to face south: the wall is behind; the top of the view is sky.
        let back = Pose { yaw_rad: std::f32::consts::PI, ..pose };
        render_mosaic(&w, &[], &back, s, &mut rgb, Some(&mut depth)).unwrap();
        assert_eq!(depth[0], FAR_M);
    }

    #[test]
    fn bad_buffers_are_errors() {
        let w = World::from_primitives(10.0, vec![], pal(), Streets::Paved);
        let p = Pose::default();
        assert!(matches!(render_mosaic(&w, &[], &p, 0, &mut [], None), Err(RenderError::Layout(_))));
        assert!(matches!(render_mosaic(&w, &[], &p, 100_000, &mut [], None), Err(RenderError::Layout(_))));
        let mut rgb = vec![0u8; 10];
        assert!(matches!(render_mosaic(&w, &[], &p, 4, &mut rgb, None), Err(RenderError::RgbLen { .. })));
        let mut rgb = vec![0u8; 4 * 8 * 3];
        let mut d = vec![0f32; 3];
        assert!(matches!(render_mosaic(&w, &[], &p, 4, &mut rgb, Some(&mut d)), Err(RenderError::DepthLen { .. })));
    }
}
