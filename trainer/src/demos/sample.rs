//! One recorded sample, and the privileged per-cell scene labels it may carry.

use super::error::DataError;
use aerodpo_core::{DirectionHint, UserTurn};
use image::ImageEncoder;
use std::path::PathBuf;

/// One recorded sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// The mosaic (front over down) as PNG bytes.
    pub png: Vec<u8>,
    /// Direction hint shown in the prompt.
    pub hint: DirectionHint,
    /// Object description shown in the prompt.
    pub description: String,
    /// The expert's action text (`FF DD YY` or `FF DD YY LAND`).
    pub action: String,
    /// Split of the route.
    pub split: String,
    /// Route index.
    pub route: u32,
    /// Step of the episode at which the state was recorded.
    pub step: u32,
    /// Whether the state is a perturbed (recovery) state.
    pub perturbed: bool,
    /// Where the target is seen from the vehicle, body frame: metres forward,
    /// right and down (privileged; for auxiliary training tasks). `None` in
    /// shards recorded before these columns existed.
    pub target_frd_m: Option<[f32; 3]>,
    /// What the mosaic shows, cell by cell (privileged; for auxiliary training
    /// tasks): recorded with [`DemoOptions::scene_cells`], `None` otherwise.
    pub scene: Option<SceneCells>,
}

/// Side of a [`SceneCells`] cell, px.
pub const SCENE_CELL_PX: u32 = 8;

/// Planar depth is clamped to at least this before it is inverted, m.
pub const SCENE_MIN_DEPTH_M: f32 = 0.5;

/// Privileged per-cell labels of a mosaic: the mosaic cut into
/// [`SCENE_CELL_PX`]-px square cells, row-major (`view / 8` wide, `2·view / 8`
/// tall, the front view's cells first). They say what a camera cannot: how far
/// each part of the image is and where the described object is.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneCells {
    /// Mean inverse planar depth of the cell's pixels, 1/m (depth clamped to at
    /// least [`SCENE_MIN_DEPTH_M`]; sky counts as [`aerodpo_sim::FAR_M`]).
    pub inv_depth: Vec<f32>,
    /// Share of the cell's pixels that show the route's target, 0..1.
    pub target: Vec<f32>,
}

impl SceneCells {
    /// Pools per-pixel planar depth (m) and route-object labels (1: the target)
    /// of a `view × 2·view` mosaic into cells; `view` must be a multiple of
    /// [`SCENE_CELL_PX`].
    pub fn pool(view: u32, depth: &[f32], objects: &[u16]) -> Result<Self, String> {
        let (c, w, h) = (SCENE_CELL_PX as usize, view as usize, 2 * view as usize);
        if view == 0 || !view.is_multiple_of(SCENE_CELL_PX) {
            return Err(format!("scene cells need a view size that is a multiple of {SCENE_CELL_PX} px, got {view}"));
        }
        if depth.len() != w * h || objects.len() != w * h {
            return Err(format!("{} depth and {} label values for a {w} x {h} mosaic", depth.len(), objects.len()));
        }
        let (cw, ch) = (w / c, h / c);
        let mut inv_depth = vec![0f32; cw * ch];
        let mut target = vec![0f32; cw * ch];
        for y in 0..h {
            for x in 0..w {
                let k = (y / c) * cw + x / c;
                inv_depth[k] += 1.0 / depth[y * w + x].max(SCENE_MIN_DEPTH_M);
                target[k] += f32::from(u8::from(objects[y * w + x] == 1));
            }
        }
        let n = (c * c) as f32;
        inv_depth.iter_mut().chain(target.iter_mut()).for_each(|v| *v /= n);
        Ok(SceneCells { inv_depth, target })
    }

    /// Cells across and down for a `view`-px view size.
    pub fn grid(view: u32) -> (usize, usize) {
        ((view / SCENE_CELL_PX) as usize, (2 * view / SCENE_CELL_PX) as usize)
    }
}

impl Sample {
    /// The user-turn text of the prompt (without the chat template).
    pub fn prompt(&self) -> String {
        UserTurn::new(self.hint, &self.description).map(|t| t.text()).unwrap_or_default()
    }

    /// Whether the label is a landing (` LAND`).
    pub fn is_landing(&self) -> bool {
        self.action.ends_with(aerodpo_core::action::LAND_SUFFIX)
    }

    /// The recorded 3-D distance to the target, m (`None` for older shards).
    pub fn target_distance_m(&self) -> Option<f32> {
        self.target_frd_m.map(|[f, r, d]| (f * f + r * r + d * d).sqrt())
    }

    /// Decodes the mosaic to RGB8 `(rgb, width, height)`.
    pub fn decode_rgb(&self) -> Result<(Vec<u8>, usize, usize), DataError> {
        let img = image::load_from_memory_with_format(&self.png, image::ImageFormat::Png)
            .map_err(|e| DataError::Corrupt { path: PathBuf::new(), message: format!("image: {e}") })?
            .to_rgb8();
        let (w, h) = img.dimensions();
        Ok((img.into_raw(), w as usize, h as usize))
    }
}

/// The index of `h` in [`DirectionHint::ALL`] (the `hint` column).
pub fn hint_index(h: DirectionHint) -> u8 {
    DirectionHint::ALL.iter().position(|&x| x == h).unwrap_or(0) as u8
}

pub(crate) fn png_of(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>, String> {
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(rgb, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|e| e.to_string())?;
    Ok(buf)
}
