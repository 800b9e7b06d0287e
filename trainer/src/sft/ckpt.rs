//! A run's checkpoints: written aside and swapped in by renames, with the optimiser's
//! moments and the run's state.

use super::error::*;
use super::options::*;
use crate::checkpoint;
use crate::config::ModelConfig;
pub use crate::optim::{AdamW, AdamWParams};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The persistent part of a run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunState {
    /// Options of the run.
    pub options: SftOptions,
    /// Optimiser steps done.
    pub step: u64,
    /// Training samples (after the validation hold-out).
    pub train_samples: usize,
    /// Loss of every step so far.
    pub losses: Vec<f32>,
    /// (step, validation loss) at each checkpoint.
    pub val_losses: Vec<(u64, f32)>,
    /// Wall seconds spent in steps so far (for reports only; it never steers training).
    pub train_seconds: f64,
    /// The scene task's loss at every step (with [`SftOptions::scene_aux`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub scene_losses: Vec<crate::scene::SceneLoss>,
}

/// Directory names inside a run.
pub const CKPT_DIR: &str = "ckpt";
const CKPT_TMP: &str = "ckpt.tmp";
const CKPT_OLD: &str = "ckpt.old";
/// Optimiser state file inside a checkpoint.
pub const OPTIM_FILE: &str = "optim.safetensors";
/// Run state file inside a checkpoint.
pub const STATE_FILE: &str = "state.json";

/// The checkpoint to resume from in `out`, if any (`ckpt/`, else a `ckpt.old/` left by a kill mid-swap).
pub fn latest_checkpoint(out: &Path) -> Option<PathBuf> {
    [CKPT_DIR, CKPT_OLD].iter().map(|d| out.join(d)).find(|d| d.join(STATE_FILE).is_file())
}

/// Writes named tensors as one safetensors file (atomically).
pub(crate) fn write_tensors(path: &Path, named: &[(String, Tensor)]) -> Result<(), SftError> {
    crate::optim::write_tensors(path, named).map_err(|e| io(path, e))
}

impl From<&SftOptions> for AdamWParams {
    fn from(o: &SftOptions) -> Self {
        AdamWParams { beta1: o.beta1, beta2: o.beta2, eps: o.eps, weight_decay: o.weight_decay, grad_clip: o.grad_clip }
    }
}

pub(crate) fn save_checkpoint(
    out: &Path,
    cfg: &ModelConfig,
    varmap: &candle_nn::VarMap,
    opt: &AdamW,
    heads: &[(&str, &crate::scene::LinearHead)],
    state: &RunState,
) -> Result<(), SftError> {
    let tmp = out.join(CKPT_TMP);
    let _ = std::fs::remove_dir_all(&tmp);
    checkpoint::save(&tmp, cfg, varmap)?;
    for (file, h) in heads {
        let path = tmp.join(file);
        h.save(&path).map_err(|e| io(&path, e))?;
    }
    write_tensors(&tmp.join(OPTIM_FILE), &opt.state())?;
    let spath = tmp.join(STATE_FILE);
    let js = serde_json::to_vec(state).map_err(|e| io(&spath, e))?;
    crate::fsutil::write_atomic(&spath, &js).map_err(|e| io(&spath, e))?;
    let (cur, old) = (out.join(CKPT_DIR), out.join(CKPT_OLD));
    let _ = std::fs::remove_dir_all(&old);
    if cur.exists() {
        std::fs::rename(&cur, &old).map_err(|e| io(&cur, e))?;
    }
    std::fs::rename(&tmp, &cur).map_err(|e| io(&cur, e))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}
