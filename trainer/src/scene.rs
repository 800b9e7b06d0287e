//! Training-only heads on the model's internal states, and the privileged
//! scene task that trains the vision tower to see geometry.
//!
//! A [`LinearHead`] is a linear layer with its own AdamW, saved in a run's
//! checkpoint for `--resume` and never exported: the deployed model is the
//! same architecture with or without it. Two use one:
//!
//! * the stop probe ([`crate::sft::StopProbe`]) on the decoder's answer state;
//! * the [`SceneHead`] on the image embeddings the decoder reads (the
//!   projector's output, one per patch), trained against the recorded
//!   [`SceneCells`] of each sample: how near the patch's surfaces are, and how
//!   much of the patch is the target. The action loss alone lets a from-scratch
//!   tower forget what it sees (a linear readout of "the teacher climbs" from
//!   the image embeddings falls from 0.76 at init to 0.68 after SFT); a dense,
//!   privileged target asks every patch to keep "how near is it" and "is this
//!   the described object" where a linear layer can read them.

use crate::config::ModelConfig;
use crate::demos::{Sample, SceneCells, SCENE_CELL_PX};
use crate::optim::{AdamW, AdamWParams};
use aerodpo_core::ImageFit;
use candle_core::{DType, Device, Tensor};
use std::path::Path;

/// A linear layer `x·W + b` with its own AdamW moments, outside the model.
pub struct LinearHead {
    varmap: candle_nn::VarMap,
    w: Tensor,
    b: Tensor,
    opt: AdamW,
}

impl LinearHead {
    /// A zero head `input → output` whose weights are named `{name}.weight` / `{name}.bias`.
    pub fn new(name: &str, input: usize, output: usize, dev: &Device) -> candle_core::Result<Self> {
        let varmap = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, dev);
        let w = vb.get_with_hints((input, output), &format!("{name}.weight"), candle_nn::Init::Const(0.0))?;
        let b = vb.get_with_hints(output, &format!("{name}.bias"), candle_nn::Init::Const(0.0))?;
        let opt = AdamW::new(&varmap)?;
        Ok(LinearHead { varmap, w, b, opt })
    }

    /// `x·W + b` for `x` of shape `(…, input)`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims().to_vec();
        let input = *dims.last().unwrap_or(&0);
        let rows = x.elem_count() / input.max(1);
        let y = x.reshape((rows, input))?.matmul(&self.w)?.broadcast_add(&self.b)?;
        let mut out = dims;
        if let Some(l) = out.last_mut() {
            *l = self.w.dim(1)?;
        }
        y.reshape(out)
    }

    /// One AdamW step of the head's weights from `grads` (the same schedule as the model's).
    pub fn step(
        &mut self,
        grads: &candle_core::backprop::GradStore,
        o: impl Into<AdamWParams>,
        lr: f64,
        t: u64,
    ) -> candle_core::Result<f32> {
        self.opt.step(grads, o, lr, t)
    }

    /// Writes the weights and the moments to `path` (safetensors).
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        let mut named: Vec<(String, Tensor)> = {
            let data = self.varmap.data().lock().expect("varmap lock");
            data.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect()
        };
        named.extend(self.opt.state());
        crate::optim::write_tensors(path, &named)
    }

    /// Reads what [`LinearHead::save`] wrote.
    pub fn load(&mut self, path: &Path, dev: &Device) -> Result<(), String> {
        self.varmap.load(path).map_err(|e| format!("{}: {e}", path.display()))?;
        self.opt.load_state(path, dev)
    }
}

/// Checkpoint file of the [`SceneHead`].
pub const SCENE_HEAD_FILE: &str = "scene_head.safetensors";

/// Inverse depth (1/m) at and above which a patch's depth target is 1: a surface
/// this near, or nearer, fills the scale (1 at 5 m, 0.25 at 20 m, 0.05 at 100 m).
pub const SCENE_NEAR_INV_M: f32 = 0.2;

/// A batch's scene targets, per image token.
#[derive(Debug, Clone)]
pub struct SceneTargets {
    /// `(B, N)` depth targets, 0..1 ([`SceneCells::inv_depth`] / [`SCENE_NEAR_INV_M`], clamped).
    pub near: Tensor,
    /// `(B, N)` the target's share of each patch, 0..1.
    pub object: Tensor,
    /// `(B, N)` 1 where the patch lies in the mosaic and the sample has scene cells.
    pub mask: Tensor,
    /// Patches with `mask` 1.
    pub count: usize,
}

/// `(cells across, cells down)`.
type CellGrid = (usize, usize);
/// For each image token, the cells it covers.
type PatchCells = Vec<Vec<usize>>;

/// The patch grid's relation to the cells: for each image token, the cells it
/// covers (empty: padding, outside the mosaic).
pub fn patch_cells(cfg: &ModelConfig, grid: CellGrid) -> Result<PatchCells, String> {
    let (cw, ch) = grid;
    let c = SCENE_CELL_PX as usize;
    let (s, p) = (cfg.vision.image_size, cfg.vision.patch_size);
    let (w, h) = (cw * c, ch * c);
    if w == 0 || h == 0 || w > s || h > s {
        return Err(format!("scene cells of a {w} x {h} mosaic do not fit the {s}-px image"));
    }
    // Where the mosaic lies in the square and how much each of its pixels is repeated.
    let (kx, ky, ox, oy) = match cfg.mosaic.fit {
        ImageFit::Pad => (1, 1, (s - w) / 2, (s - h) / 2),
        ImageFit::Stretch if s.is_multiple_of(w) && s.is_multiple_of(h) => (s / w, s / h, 0, 0),
        ImageFit::Stretch => return Err(format!("a {w} x {h} mosaic does not stretch to the {s}-px image")),
    };
    // One patch covers `pw × ph` mosaic pixels.
    let (pw, ph) = (p / kx, p / ky);
    let whole = |n: usize, d: usize| n.is_multiple_of(d);
    if !(whole(p, kx) && whole(p, ky) && whole(pw, c) && whole(ph, c) && whole(ox, c) && whole(oy, c)) {
        return Err(format!(
            "the {p}-px patches of the {s}-px image (mosaic at {ox}, {oy}, pixels repeated {kx} x {ky}) \
             are not made of whole {c}-px scene cells"
        ));
    }
    let g = s / p;
    let (ncx, ncy) = (pw / c, ph / c);
    let mut out = vec![Vec::new(); g * g];
    for gy in 0..g {
        for gx in 0..g {
            let (x0, y0) = (gx * p, gy * p);
            if x0 < ox || y0 < oy || x0 + p > ox + w * kx || y0 + p > oy + h * ky {
                continue;
            }
            let (cx0, cy0) = ((x0 - ox) / kx / c, (y0 - oy) / ky / c);
            out[gy * g + gx] = (0..ncy).flat_map(|dy| (0..ncx).map(move |dx| (cy0 + dy) * cw + cx0 + dx)).collect();
        }
    }
    Ok(out)
}

/// The scene targets of `samples[idx]` for `cfg`'s patch grid; samples without
/// scene cells are masked out. `None` when none of them has cells.
pub fn scene_targets(
    cfg: &ModelConfig,
    samples: &[Sample],
    idx: &[usize],
    dev: &Device,
) -> Result<Option<SceneTargets>, String> {
    let n = cfg.image_tokens();
    let (mut near, mut object, mut mask) =
        (vec![0f32; idx.len() * n], vec![0f32; idx.len() * n], vec![0f32; idx.len() * n]);
    let mut count = 0;
    // The patch → cells map of the last grid seen (one grid per dataset in practice).
    let mut map: Option<(CellGrid, PatchCells)> = None;
    for (j, &i) in idx.iter().enumerate() {
        let Some(sc) = &samples[i].scene else { continue };
        let grid = cells_grid(sc).ok_or_else(|| {
            format!(
                "sample {i} (route {}): {} scene cells are not a view x 2 view grid",
                samples[i].route,
                sc.inv_depth.len()
            )
        })?;
        if map.as_ref().map(|m| m.0) != Some(grid) {
            map = Some((grid, patch_cells(cfg, grid)?));
        }
        let cells = &map.as_ref().expect("set above").1;
        for (t, cs) in cells.iter().enumerate() {
            if cs.is_empty() {
                continue;
            }
            let k = cs.len() as f32;
            let inv = cs.iter().map(|&c| sc.inv_depth[c]).sum::<f32>() / k;
            near[j * n + t] = (inv / SCENE_NEAR_INV_M).min(1.0);
            object[j * n + t] = cs.iter().map(|&c| sc.target[c]).sum::<f32>() / k;
            mask[j * n + t] = 1.0;
            count += 1;
        }
    }
    if count == 0 {
        return Ok(None);
    }
    let t = |v: Vec<f32>| Tensor::from_vec(v, (idx.len(), n), dev).map_err(|e| e.to_string());
    Ok(Some(SceneTargets { near: t(near)?, object: t(object)?, mask: t(mask)?, count }))
}

/// `(cells across, cells down)` of a `view × 2·view` mosaic's cells.
fn cells_grid(sc: &SceneCells) -> Option<CellGrid> {
    let n = sc.inv_depth.len();
    let cw = ((n / 2) as f64).sqrt().round() as usize;
    (cw > 0 && 2 * cw * cw == n && sc.target.len() == n).then_some((cw, 2 * cw))
}

/// A linear head on each image embedding `(B, N, D)` → (nearness, target logit).
pub struct SceneHead {
    /// The layer (`D → 2`).
    pub head: LinearHead,
}

/// The two parts of the scene loss of a batch.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct SceneLoss {
    /// Mean squared error of the nearness.
    pub near_mse: f32,
    /// Mean binary cross-entropy of the target's share.
    pub object_bce: f32,
}

impl SceneHead {
    /// A zero head over `hidden`-wide image embeddings.
    pub fn new(hidden: usize, dev: &Device) -> candle_core::Result<Self> {
        Ok(SceneHead { head: LinearHead::new("scene_head", hidden, 2, dev)? })
    }

    /// The head saved in a checkpoint's [`SCENE_HEAD_FILE`].
    pub fn from_file(path: &Path, hidden: usize, dev: &Device) -> Result<Self, String> {
        let mut h = SceneHead::new(hidden, dev).map_err(|e| e.to_string())?;
        h.head.load(path, dev)?;
        Ok(h)
    }

    /// `(B, N, 2)`: nearness (linear) and the target's logit per image token.
    pub fn forward(&self, image: &Tensor) -> candle_core::Result<Tensor> {
        self.head.forward(image)
    }

    /// The differentiable scene loss (MSE of the nearness + BCE of the target's
    /// share, each a mean over the masked patches) and its two parts.
    pub fn loss(&self, image: &Tensor, t: &SceneTargets) -> candle_core::Result<(Tensor, SceneLoss)> {
        let y = self.forward(image)?;
        let near = y.narrow(2, 0, 1)?.squeeze(2)?;
        let z = y.narrow(2, 1, 1)?.squeeze(2)?;
        let n = t.count.max(1) as f64;
        let mse = ((((near - &t.near)?.sqr()? * &t.mask)?.sum_all()?) / n)?;
        let bce = ((((crate::optim::softplus(&z)? - (&t.object * &z)?)? * &t.mask)?.sum_all()?) / n)?;
        let parts = SceneLoss { near_mse: mse.to_scalar()?, object_bce: bce.to_scalar()? };
        Ok(((mse + bce)?, parts))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ModelConfig {
        ModelConfig::from_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/small.toml")).unwrap()
    }

    #[test]
    fn patches_cover_the_mosaic_and_nothing_else() {
        // 96 x 192 mosaic in a 192-px image of 16-px patches: 3 padding columns on each side.
        let cells = patch_cells(&cfg(), (12, 24)).unwrap();
        assert_eq!(cells.len(), 144);
        let inside: Vec<usize> = (0..144).filter(|&t| !cells[t].is_empty()).collect();
        assert_eq!(inside.len(), 72);
        assert!(inside.iter().all(|&t| (3..9).contains(&(t % 12))));
        // Patch (row 0, column 3) is the front view's top-left 2 x 2 cells.
        assert_eq!(cells[3], vec![0, 1, 12, 13]);
        // Patch (row 6, column 3) starts the down view (cell row 12).
        assert_eq!(cells[6 * 12 + 3], vec![144, 145, 156, 157]);
        // Every cell is in exactly one patch.
        let mut all: Vec<usize> = cells.concat();
        all.sort();
        assert_eq!(all, (0..288).collect::<Vec<_>>());
        // A grid that does not fit is refused by name.
        assert!(patch_cells(&cfg(), (30, 60)).unwrap_err().contains("do not fit"));
    }

    #[test]
    fn stretched_patches_cover_one_cell_across_and_two_down() {
        let mut cfg = cfg();
        cfg.mosaic.fit = ImageFit::Stretch;
        let cells = patch_cells(&cfg, (12, 24)).unwrap();
        assert_eq!(cells.len(), 144);
        // Every patch sees the mosaic: column gx is cell column gx, row gy cell rows 2gy, 2gy + 1.
        for gy in 0..12 {
            for gx in 0..12 {
                assert_eq!(cells[gy * 12 + gx], vec![2 * gy * 12 + gx, (2 * gy + 1) * 12 + gx], "({gx}, {gy})");
            }
        }
        let mut all: Vec<usize> = cells.concat();
        all.sort();
        assert_eq!(all, (0..288).collect::<Vec<_>>());
        // A grid whose mosaic does not divide the square is refused by name.
        assert!(patch_cells(&cfg, (10, 20)).unwrap_err().contains("does not stretch"));
    }

    #[test]
    fn targets_pool_the_cells_and_mask_samples_without_them() {
        let dev = Device::Cpu;
        let mut inv_depth = vec![0.01f32; 288];
        let mut target = vec![0f32; 288];
        // The front view's top-left patch: 2 m away (inverse depth 0.5: nearness 1), half target.
        for c in [0, 1, 12, 13] {
            inv_depth[c] = 0.5;
        }
        target[0] = 1.0;
        target[13] = 1.0;
        let with = Sample {
            png: Vec::new(),
            hint: aerodpo_core::DirectionHint::StraightAhead,
            description: "a red car".into(),
            action: "98 49 49".into(),
            split: "train".into(),
            route: 0,
            step: 0,
            perturbed: false,
            target_frd_m: None,
            scene: Some(SceneCells { inv_depth, target }),
        };
        let without = Sample { scene: None, ..with.clone() };
        let t = scene_targets(&cfg(), &[with.clone(), without.clone()], &[1, 0], &dev).unwrap().unwrap();
        assert_eq!(t.count, 72);
        let near = t.near.to_vec2::<f32>().unwrap();
        let object = t.object.to_vec2::<f32>().unwrap();
        let mask = t.mask.to_vec2::<f32>().unwrap();
        assert!(mask[0].iter().all(|&m| m == 0.0), "the sample without cells is masked");
        assert_eq!((near[1][3], object[1][3], mask[1][3]), (1.0, 0.5, 1.0));
        assert!((near[1][4] - 0.05).abs() < 1e-6, "{}", near[1][4]);
        assert_eq!(mask[1][0], 0.0, "padding");
        assert!(scene_targets(&cfg(), &[without], &[0], &dev).unwrap().is_none());
        // A zero head: nearness 0 everywhere, target logit 0 (BCE ln 2).
        let h = SceneHead::new(cfg().text.hidden_size, &dev).unwrap();
        let img = Tensor::zeros((2, 144, cfg().text.hidden_size), DType::F32, &dev).unwrap();
        let (_, parts) = h.loss(&img, &t).unwrap();
        let want_mse = (1.0 + 71.0 * 0.05f32 * 0.05) / 72.0;
        assert!((parts.near_mse - want_mse).abs() < 1e-5, "{parts:?}");
        assert!((parts.object_bce - std::f32::consts::LN_2).abs() < 1e-5, "{parts:?}");
    }
}
