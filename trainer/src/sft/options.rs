//! The options of an SFT run (`aerodpo-train sft`), their defaults and their checks.

use super::error::SftError;
use crate::demos::Sample;
use aerodpo_core::DirectionHint;
use serde::{Deserialize, Serialize};

/// Hyper-parameters of a run (stored in the checkpoint; a resume must match).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SftOptions {
    /// Optimiser steps.
    pub steps: u64,
    /// Samples per step.
    pub batch_size: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Final learning rate of the cosine.
    pub min_lr: f64,
    /// Linear warmup steps.
    pub warmup_steps: u64,
    /// AdamW β1.
    pub beta1: f64,
    /// AdamW β2.
    pub beta2: f64,
    /// AdamW ε.
    pub eps: f64,
    /// Decoupled weight decay (matrices only).
    pub weight_decay: f64,
    /// Global gradient-norm clip.
    pub grad_clip: f64,
    /// Seed of the initialisation and the sample order.
    pub seed: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Every `val_every_route`-th route (route % n == n − 1) is held out for validation (0: none).
    pub val_every_route: u32,
    /// At most this many validation samples.
    pub val_max: usize,
    /// Each training sample whose action ends the flight (` LAND`) is used this
    /// many times per epoch (1: once). A route has one stop among ~60 moves, and
    /// a policy that never stops cannot succeed.
    #[serde(default = "one")]
    pub land_repeat: usize,
    /// Probability that a training sample is shown without its direction hint
    /// (modality dropout, see [`hint_dropped`]); 0 keeps every hint. Validation
    /// samples always keep theirs.
    #[serde(default)]
    pub hint_dropout: f64,
    /// Probability that a training sample with a recorded target offset is
    /// turned into an auxiliary target-location question (see [`Shown::AuxTarget`]);
    /// 0: never.
    #[serde(default)]
    pub aux_target: f64,
    /// Keep the vision encoder (every `v.*` weight) at its initial values and
    /// train only the projector and the decoder.
    #[serde(default)]
    pub freeze_vision: bool,
    /// Weight of the stop probe's loss (see [`StopProbe`]); 0: no probe.
    #[serde(default)]
    pub stop_probe: f64,
    /// Put the instruction before the image in the prompt (an experiment on
    /// the order; the model contract, and every exported model, has the image
    /// first). Samples of a step are then batched by the length of the prompt
    /// before the image ([`crate::train::PrefixGroups`]).
    #[serde(default)]
    pub text_first: bool,
    /// After [`SftOptions::land_repeat`], repeat the moves of each direction hint
    /// until that hint's share of stops is no larger than the whole mix's: the
    /// stop must not be predictable from the hint alone (see [`balance_stops_by_hint`]).
    #[serde(default)]
    pub balance_hints: bool,
    /// [`SftOptions::land_repeat`] for relabelled stops (`perturbed`: learner,
    /// near-target and perturbed states) instead of the expert's own landings;
    /// `None`: the same. A learner hovering near a target collects many stop
    /// labels in poses the expert never lands from.
    #[serde(default)]
    pub relabelled_land_repeat: Option<usize>,
    /// Leave out relabelled samples (`perturbed`: learner, near-target and
    /// perturbed states) closer than this to the target (3-D, from the recorded
    /// target offset; samples without one are kept), m. 0: keep all. A learner's
    /// flight then corrects its moves far from the target without moving the
    /// stop, which stays the expert's own landings.
    #[serde(default)]
    pub relabelled_min_target_m: f32,
    /// Keep only the stops recorded with one of these hints (`None`: all). At
    /// the target the hint points anywhere: an expert passing just beside it
    /// lands with a rear hint, and a hint rare among the moves then predicts a
    /// stop (a policy lands at its first step when the target is behind it).
    #[serde(default)]
    pub stop_hints: Option<Vec<DirectionHint>>,
    /// Each training move that climbs at least [`CLIMB_REPEAT_MIN_M`] is used
    /// this many times per epoch (1: once). A cloned policy answers the state
    /// before an obstacle with the common level cruise: its crashes are climbs it
    /// did not take.
    #[serde(default = "one")]
    pub climb_repeat: usize,
    /// Weight of the scene task on the image embeddings (see
    /// [`crate::scene::SceneHead`]: nearness and the target's share per patch,
    /// from demos recorded with `--scene-cells`); 0: off.
    #[serde(default)]
    pub scene_aux: f64,
    /// Strength of the photometric augmentation of training mosaics (see
    /// [`crate::augment`]: channel order, gains, contrast, brightness, grey);
    /// 0: off. Validation samples are shown as recorded.
    #[serde(default)]
    pub colour_jitter: f64,
    /// Log-range of the gain per channel of [`SftOptions::colour_jitter`] at
    /// strength 1 ([`crate::augment::DEFAULT_TINT`] unless set).
    #[serde(default = "default_tint")]
    pub jitter_tint: f64,
    /// Keep the colour word of a description whose image the jitter shuffled
    /// or turned grey (an ablation; by default it is taken out).
    #[serde(default)]
    pub jitter_keep_colour_words: bool,
}

fn default_tint() -> f64 {
    crate::augment::DEFAULT_TINT
}

/// The climb (m) from which a move counts for [`SftOptions::climb_repeat`].
pub const CLIMB_REPEAT_MIN_M: f32 = 1.0;

/// Whether a sample's action is a move climbing at least [`CLIMB_REPEAT_MIN_M`]
/// (a stop or an unparsable action is not).
pub fn is_climb(s: &Sample) -> bool {
    match aerodpo_core::Decision::parse(&s.action) {
        Ok(d) => !d.is_stop() && d.action().climb_m() >= CLIMB_REPEAT_MIN_M,
        Err(_) => false,
    }
}

fn one() -> usize {
    1
}

impl Default for SftOptions {
    fn default() -> Self {
        SftOptions {
            steps: 1000,
            batch_size: 8,
            lr: 1e-3,
            min_lr: 5e-5,
            warmup_steps: 50,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 0.01,
            grad_clip: 1.0,
            seed: 0,
            checkpoint_every: 100,
            val_every_route: 10,
            val_max: 64,
            land_repeat: 1,
            hint_dropout: 0.0,
            aux_target: 0.0,
            freeze_vision: false,
            stop_probe: 0.0,
            text_first: false,
            balance_hints: false,
            relabelled_land_repeat: None,
            relabelled_min_target_m: 0.0,
            stop_hints: None,
            climb_repeat: 1,
            scene_aux: 0.0,
            colour_jitter: 0.0,
            jitter_tint: crate::augment::DEFAULT_TINT,
            jitter_keep_colour_words: false,
        }
    }
}

impl SftOptions {
    /// Learning rate at `step` (0-based): linear warmup, then cosine to `min_lr`.
    pub fn lr_at(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = self.steps.saturating_sub(self.warmup_steps).max(1) as f64;
        let t = ((step - self.warmup_steps) as f64 / span).min(1.0);
        self.min_lr + 0.5 * (self.lr - self.min_lr) * (1.0 + (std::f64::consts::PI * t).cos())
    }

    pub(crate) fn validate(&self) -> Result<(), SftError> {
        let bad = |m: &str| Err(SftError::Options(m.to_string()));
        if self.steps == 0 || self.batch_size == 0 {
            return bad("--steps and --batch-size must be at least 1");
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) || self.min_lr < 0.0 || self.min_lr > self.lr {
            return bad("--lr must be > 0 and 0 ≤ --min-lr ≤ --lr");
        }
        if self.grad_clip.is_nan() || self.grad_clip <= 0.0 || self.checkpoint_every == 0 {
            return bad("--grad-clip must be > 0 and --checkpoint-every ≥ 1");
        }
        if !(0.0..1.0).contains(&self.hint_dropout) {
            return bad("--hint-dropout must be in [0, 1)");
        }
        if !(0.0..1.0).contains(&self.aux_target) {
            return bad("--aux-target must be in [0, 1)");
        }
        if !(self.stop_probe >= 0.0 && self.stop_probe.is_finite()) {
            return bad("--stop-probe must be a finite weight ≥ 0");
        }
        if self.stop_hints.as_ref().is_some_and(|h| h.is_empty()) {
            return bad("--stop-hints needs at least one hint (a policy that never stops cannot succeed)");
        }
        if !(self.relabelled_min_target_m >= 0.0 && self.relabelled_min_target_m.is_finite()) {
            return bad("--relabelled-min-target must be a finite distance ≥ 0");
        }
        if !(self.scene_aux >= 0.0 && self.scene_aux.is_finite()) {
            return bad("--scene-aux must be a finite weight ≥ 0");
        }
        if !(0.0..=1.0).contains(&self.colour_jitter) {
            return bad("--colour-jitter must be a strength in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.jitter_tint) {
            return bad("--jitter-tint must be a log-range in [0, 1]");
        }
        if self.text_first && (self.stop_probe > 0.0 || self.scene_aux > 0.0) {
            return bad("--stop-probe and --scene-aux are not available with --text-first");
        }
        Ok(())
    }
}
