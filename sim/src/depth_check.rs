//! The benchmark's end-of-step collision check from depth (TravelUAV as the paper's
//! evaluation code runs it, `Assist::check_collision_by_depth`): a step ends in a
//! collision when more than 10 % of the pixels of any of five depth cameras — front,
//! left, right, rear, down — hold an 8-bit depth of at most 1, i.e. are nearer than
//! 2/255 · 100 m ≈ 0.78 m. The first camera in that order that trips is the warning's
//! source, which tells the flywheel's filter which axis to correct.
//!
//! Our world judges collisions by continuous contact of the body instead; the two can
//! disagree (a thin pole hit by the body fills few pixels; a wall passed at 0.5 m fills
//! half a side view without contact), so both are recorded where both are needed.

use crate::geometry::Primitive;
use crate::render::{render_depth, RenderError};
use crate::world::World;
use aerodpo_core::apf::{ApfConfig, DepthCamera};
use aerodpo_core::Pose;

/// The check's constants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthCheck {
    /// Side of each depth view, px.
    pub view_size: u32,
    /// Pixels at or below this 8-bit depth count as contact (the benchmark's 1).
    pub max_level: u32,
    /// A camera trips when more than this share of its pixels count (the benchmark's 0.1).
    pub share: f32,
    /// The 8-bit encoding: 0..`depth_max_m` in `depth_levels` steps (100 m, 255).
    pub depth_max_m: f32,
    /// See [`DepthCheck::depth_max_m`].
    pub depth_levels: u32,
}

impl Default for DepthCheck {
    fn default() -> Self {
        let apf = ApfConfig::default();
        DepthCheck {
            view_size: 96,
            max_level: 1,
            share: 0.1,
            depth_max_m: apf.depth_max_m,
            depth_levels: apf.depth_levels,
        }
    }
}

/// What the check saw at one pose.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DepthVerdict {
    /// The first camera (benchmark order) that tripped, if any.
    pub source: Option<DepthCamera>,
    /// Per camera ([`DepthCamera::ALL`] order), the share of its pixels that count.
    pub shares: [f32; 5],
}

impl DepthVerdict {
    /// Whether the step ends in a collision by this check.
    pub fn collided(&self) -> bool {
        self.source.is_some()
    }
}

impl DepthCheck {
    /// The depth (m) below which a pixel counts: `(max_level + 1)` steps of the encoding.
    pub fn threshold_m(&self) -> f32 {
        (self.max_level + 1) as f32 / self.depth_levels.max(1) as f32 * self.depth_max_m
    }

    /// Whether a depth counts as contact (its 8-bit level at most `max_level`).
    pub fn counts(&self, d: f32) -> bool {
        let d = if d.is_nan() { self.depth_max_m } else { d.clamp(0.0, self.depth_max_m) };
        ((d / self.depth_max_m * self.depth_levels as f32).floor() as u32) <= self.max_level
    }

    /// The share of a view's pixels that count.
    pub fn share_of(&self, depth: &[f32]) -> f32 {
        if depth.is_empty() {
            return 0.0;
        }
        depth.iter().filter(|&&d| self.counts(d)).count() as f32 / depth.len() as f32
    }

    /// Renders the five depth cameras at `pose` and judges them.
    pub fn judge(&self, world: &World, extras: &[Primitive], pose: &Pose) -> Result<DepthVerdict, RenderError> {
        let n = (self.view_size as usize).pow(2);
        let mut buf = vec![0f32; n];
        let mut shares = [0f32; 5];
        let mut source = None;
        for (i, cam) in DepthCamera::ALL.into_iter().enumerate() {
            render_depth(world, extras, pose, cam, self.view_size, &mut buf)?;
            shares[i] = self.share_of(&buf);
            if source.is_none() && shares[i] > self.share {
                source = Some(cam);
            }
        }
        Ok(DepthVerdict { source, shares })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pixel_counts_below_two_steps_of_the_eight_bit_encoding() {
        let c = DepthCheck::default();
        assert!((c.threshold_m() - 0.784_313_7).abs() < 1e-6);
        assert!(c.counts(0.0) && c.counts(0.78) && !c.counts(0.79) && !c.counts(300.0));
        assert!(!c.counts(f32::NAN), "a missing depth is far, not contact");
        let mut v = vec![10.0; 100];
        v[..10].fill(0.5);
        assert_eq!(c.share_of(&v), 0.1);
        v[10] = 0.5;
        assert!(c.share_of(&v) > c.share);
    }
}
