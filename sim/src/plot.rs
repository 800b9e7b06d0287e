//! Top-down pictures: the map (footprints shaded by height), the reference path,
//! flown trajectories, start and target. Used by `aerodpo-sim render` / `fly --plot`
//! and by anyone who wants to look at an episode.

use crate::episode::{EndReason, EpisodeResult};
use crate::geometry::{Kind, Primitive, Shape};
use crate::routes::Route;
use crate::world::World;
use aerodpo_core::{Ned, Pose};
use image::{Rgb, RgbImage};
use std::path::Path;

/// Why a picture could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The size is 0 or above 8192 px.
    #[error("plot size {0} px is out of range 1..=8192")]
    Size(u32),
    /// Encoding or writing the PNG failed.
    #[error("cannot write {path}: {source}")]
    Write {
        /// Destination.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
}

/// A top-down canvas over a world.
pub struct TopDown {
    img: RgbImage,
    half: f32,
}

impl TopDown {
    /// Draws the map of `world` (and route objects) at `size × size` px.
    pub fn new(world: &World, objects: &[Primitive], size: u32) -> Result<TopDown, PlotError> {
        if size == 0 || size > 8192 {
            return Err(PlotError::Size(size));
        }
        let g = world.palette().ground;
        let mut t = TopDown { img: RgbImage::from_pixel(size, size, Rgb(g)), half: world.half_size() };
        let mut prims: Vec<&Primitive> = world.primitives().iter().chain(objects.iter()).collect();
        // Lower tops first so that taller things stay visible.
        prims.sort_by(|a, b| a.shape.aabb().max.z.total_cmp(&b.shape.aabb().max.z));
        let top = world.max_top().max(1.0);
        for p in prims {
            let h = p.shape.aabb().max.z;
            let k = 0.35 + 0.65 * (h / top).min(1.0);
            let c = match p.kind {
                Kind::Canopy => [40, (90.0 + 100.0 * k) as u8, 40],
                Kind::Target => [255, 0, 255],
                Kind::Distractor => [255, 170, 0],
                Kind::Overhang => [120, 120, (200.0 * k) as u8 + 55],
                _ => {
                    let v = (255.0 * (1.0 - 0.75 * k)) as u8;
                    [v, v, v]
                }
            };
            t.fill(&p.shape, c);
        }
        Ok(t)
    }

    fn px(&self, n: f32, e: f32) -> (f32, f32) {
        // North up, east right.
        let s = self.img.width() as f32 / (2.0 * self.half);
        ((e + self.half) * s, (self.half - n) * s)
    }

    fn fill(&mut self, s: &Shape, c: [u8; 3]) {
        let b = s.aabb();
        let (x0, y0) = self.px(b.max.x, b.min.y);
        let (x1, y1) = self.px(b.min.x, b.max.y);
        let (w, h) = (self.img.width() as i64, self.img.height() as i64);
        let (ix0, iy0) = ((x0.floor() as i64).max(0), (y0.floor() as i64).max(0));
        let (ix1, iy1) = ((x1.ceil() as i64).min(w - 1), (y1.ceil() as i64).min(h - 1));
        let round = !matches!(s, Shape::Box { .. });
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let r = ((x1 - x0) / 2.0).max(0.5);
        for y in iy0..=iy1 {
            for x in ix0..=ix1 {
                if round && ((x as f32 + 0.5 - cx).powi(2) + (y as f32 + 0.5 - cy).powi(2)) > r * r {
                    continue;
                }
                self.img.put_pixel(x as u32, y as u32, Rgb(c));
            }
        }
    }

    /// Draws a polyline (NED points) `width` px wide.
    pub fn polyline(&mut self, pts: &[Ned], c: [u8; 3], width: u32) {
        for w in pts.windows(2) {
            let (a, b) = (self.px(w[0].north, w[0].east), self.px(w[1].north, w[1].east));
            let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
            for i in 0..=n {
                let t = i as f32 / n as f32;
                self.dot(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, width as f32 / 2.0, c);
            }
        }
    }

    /// Draws a trajectory of poses.
    pub fn trajectory(&mut self, poses: &[Pose], c: [u8; 3]) {
        let pts: Vec<Ned> = poses.iter().map(|p| p.position).collect();
        self.polyline(&pts, c, 2);
    }

    /// Draws a filled disc of radius `r` px at a NED point.
    pub fn marker(&mut self, p: Ned, r: f32, c: [u8; 3]) {
        let (x, y) = self.px(p.north, p.east);
        self.dot(x, y, r, c);
    }

    fn dot(&mut self, x: f32, y: f32, r: f32, c: [u8; 3]) {
        let r = r.max(0.5);
        let (w, h) = (self.img.width() as i64, self.img.height() as i64);
        for yy in ((y - r).floor() as i64)..=((y + r).ceil() as i64) {
            for xx in ((x - r).floor() as i64)..=((x + r).ceil() as i64) {
                if xx >= 0
                    && yy >= 0
                    && xx < w
                    && yy < h
                    && ((xx as f32 + 0.5 - x).powi(2) + (yy as f32 + 0.5 - y).powi(2)) <= r * r
                {
                    self.img.put_pixel(xx as u32, yy as u32, Rgb(c));
                }
            }
        }
    }

    /// Draws a route: reference path (blue), start (green), target (magenta ring).
    pub fn route(&mut self, route: &Route) {
        self.polyline(&route.reference, [30, 90, 255], 3);
        self.marker(route.start.position, 5.0, [0, 200, 0]);
        self.marker(route.target, 6.0, [255, 0, 255]);
    }

    /// The image.
    pub fn image(&self) -> &RgbImage {
        &self.img
    }

    /// Writes the PNG atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), PlotError> {
        save_png(path, |tmp| self.img.save_with_format(tmp, image::ImageFormat::Png))
    }
}

/// Writes a PNG through `write` into a temporary sibling, then renames it into place,
/// so an existing file is never left half-written.
pub fn save_png(path: &Path, write: impl FnOnce(&Path) -> image::ImageResult<()>) -> Result<(), PlotError> {
    let err = |source: std::io::Error| PlotError::Write { path: path.display().to_string(), source };
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    write(&tmp).map_err(|e| match e {
        image::ImageError::IoError(io) => err(io),
        other => err(std::io::Error::other(other.to_string())),
    })?;
    std::fs::rename(&tmp, path).map_err(err)
}

/// The colour of a trajectory by how its episode ended: green success, red collision, orange otherwise.
pub fn end_colour(end: Option<EndReason>) -> [u8; 3] {
    match end {
        Some(EndReason::Success) => [20, 200, 20],
        Some(EndReason::Collision) => [255, 0, 0],
        _ => [255, 140, 0],
    }
}

/// Draws one flown episode — map, reference path, trajectory coloured by its end —
/// into `dir/<split>_<route>.png` (800 px) and returns the path written.
pub fn plot_episode(
    world: &World,
    route: &Route,
    trajectory: &[Pose],
    result: &EpisodeResult,
    dir: &Path,
) -> Result<std::path::PathBuf, PlotError> {
    let mut map = TopDown::new(world, &route.objects, 800)?;
    map.route(route);
    map.trajectory(trajectory, end_colour(result.end));
    let path = dir.join(format!("{}_{:04}.png", route.split, route.id));
    map.save(&path)?;
    Ok(path)
}
