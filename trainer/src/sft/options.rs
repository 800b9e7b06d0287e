//! The options of an SFT run (`aerodpo-train sft`), their defaults and their checks.

use super::error::SftError;
use crate::demos::Sample;
use aerodpo_core::DirectionHint;
use serde::{Deserialize, Serialize};

/// Hyper-parameters of a run (stored in the checkpoint; a resume must match), and the
/// flags of `aerodpo-train sft` that set them (one definition: the command flattens it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
pub struct SftOptions {
    /// Optimiser steps.
    #[arg(long, default_value_t = 1000, help = "Optimiser steps")]
    pub steps: u64,
    /// Samples per step.
    #[arg(long, default_value_t = 8, help = "Samples per step")]
    pub batch_size: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3, help = "Peak learning rate")]
    pub lr: f64,
    /// Final learning rate of the cosine.
    #[arg(long, default_value_t = 5e-5, help = "Final learning rate of the cosine decay")]
    pub min_lr: f64,
    /// Linear warmup steps.
    #[arg(long = "warmup", value_name = "STEPS", default_value_t = 50, help = "Linear warmup steps")]
    pub warmup_steps: u64,
    /// AdamW β1.
    #[arg(long, default_value_t = 0.9, help = "AdamW β1")]
    pub beta1: f64,
    /// AdamW β2.
    #[arg(long, default_value_t = 0.95, help = "AdamW β2")]
    pub beta2: f64,
    /// AdamW ε.
    #[arg(long, default_value_t = 1e-8, help = "AdamW ε")]
    pub eps: f64,
    /// Decoupled weight decay (matrices only).
    #[arg(long, default_value_t = 0.01, help = "AdamW weight decay (matrices only)")]
    pub weight_decay: f64,
    /// Global gradient-norm clip.
    #[arg(long, default_value_t = 1.0, help = "Global gradient-norm clip")]
    pub grad_clip: f64,
    /// Seed of the initialisation and the sample order.
    #[arg(long, default_value_t = 0, help = "Seed of the init and of the sample order")]
    pub seed: u64,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 100, help = "Steps between checkpoints (and validation losses)")]
    pub checkpoint_every: u64,
    /// Every `val_every_route`-th route (route % n == n − 1) is held out for validation (0: none).
    #[arg(long, default_value_t = 10, help = "Hold out every n-th route for validation (0: none)")]
    pub val_every_route: u32,
    /// At most this many validation samples.
    #[arg(long, default_value_t = 64, help = "At most this many validation samples")]
    pub val_max: usize,
    /// Each training sample whose action ends the flight (` LAND`) is used this
    /// many times per epoch (1: once). A route has one stop among ~60 moves, and
    /// a policy that never stops cannot succeed.
    #[serde(default = "one")]
    #[arg(
        long,
        default_value_t = 1,
        help = "Use every training sample whose action is a stop (LAND) this many times per epoch"
    )]
    pub land_repeat: usize,
    /// Probability that a training sample is shown without its direction hint
    /// (modality dropout, see [`hint_dropped`]); 0 keeps every hint. Validation
    /// samples always keep theirs.
    #[serde(default)]
    #[arg(
        long,
        default_value_t = 0.0,
        help = "Show each training sample without its direction hint with this probability (modality dropout; seeded, resumable). The label stays the expert's, so the model must find the target in the image"
    )]
    pub hint_dropout: f64,
    /// Probability that a training sample with a recorded target offset is
    /// turned into an auxiliary target-location question (see [`Shown::AuxTarget`]);
    /// 0: never.
    #[serde(default)]
    #[arg(
        long,
        default_value_t = 0.0,
        help = "Turn each training sample that has a recorded target offset into an auxiliary target-location question with this probability (co-training: no hint, \"<object> Where is it?\", answered with distance, height and bearing bins; seeded, resumable)"
    )]
    pub aux_target: f64,
    /// Keep the vision encoder (every `v.*` weight) at its initial values and
    /// train only the projector and the decoder.
    #[serde(default)]
    #[arg(
        long,
        help = "Keep the vision encoder at its initial weights (the seeded init or --init's); only the projector and the decoder train"
    )]
    pub freeze_vision: bool,
    /// Weight of the stop probe's loss (see [`StopProbe`]); 0: no probe.
    #[serde(default)]
    #[arg(
        long,
        default_value_t = 0.0,
        help = "Weight of a training-only linear stop probe on the decoder's hidden state at the answer position (binary cross-entropy against \"the action is a stop\"); the probe is not exported. 0: off"
    )]
    pub stop_probe: f64,
    /// Put the instruction before the image in the prompt (an experiment on
    /// the order; the model contract, and every exported model, has the image
    /// first). Samples of a step are then batched by the length of the prompt
    /// before the image ([`crate::train::PrefixGroups`]).
    #[serde(default)]
    #[arg(
        long,
        help = "Experiment: put the instruction before the image in the training prompt. The runtime builds image-first prompts (the model contract), so the exported model is for offline scoring only"
    )]
    pub text_first: bool,
    /// After [`SftOptions::land_repeat`], repeat the moves of each direction hint
    /// until that hint's share of stops is no larger than the whole mix's: the
    /// stop must not be predictable from the hint alone (see [`balance_stops_by_hint`]).
    #[serde(default)]
    #[arg(
        long,
        help = "After --land-repeat, repeat each direction hint's moves until no hint predicts a stop more than the whole mix does (stops happen at the target with any hint; side and rear moves are rare)"
    )]
    pub balance_hints: bool,
    /// [`SftOptions::land_repeat`] for relabelled stops (`perturbed`: learner,
    /// near-target and perturbed states) instead of the expert's own landings;
    /// `None`: the same. A learner hovering near a target collects many stop
    /// labels in poses the expert never lands from.
    #[serde(default)]
    #[arg(
        long,
        help = "--land-repeat for relabelled stops (learner, near-target and perturbed states); default: the same as --land-repeat"
    )]
    pub relabelled_land_repeat: Option<usize>,
    /// Leave out relabelled samples (`perturbed`: learner, near-target and
    /// perturbed states) closer than this to the target (3-D, from the recorded
    /// target offset; samples without one are kept), m. 0: keep all. A learner's
    /// flight then corrects its moves far from the target without moving the
    /// stop, which stays the expert's own landings.
    #[serde(default)]
    #[arg(
        long = "relabelled-min-target",
        default_value_t = 0.0,
        help = "Leave out relabelled samples (learner, near-target and perturbed states) closer than this to the target, m (0: keep all): a learner's flight then corrects the moves without moving the stop"
    )]
    pub relabelled_min_target_m: f32,
    /// Keep only the stops recorded with one of these hints (`None`: all). At
    /// the target the hint points anywhere: an expert passing just beside it
    /// lands with a rear hint, and a hint rare among the moves then predicts a
    /// stop (a policy lands at its first step when the target is behind it).
    #[serde(default)]
    #[arg(
        long,
        value_delimiter = ',',
        help = "Keep only the stops recorded with one of these direction hints (comma-separated: straight-ahead, forward-right, right, right-rear, forward-left, left, left-rear, here; default: all). At the target the hint points anywhere, and a hint rare among the moves then predicts a stop"
    )]
    pub stop_hints: Option<Vec<DirectionHint>>,
    /// Each training move that climbs at least [`CLIMB_REPEAT_MIN_M`] is used
    /// this many times per epoch (1: once). A cloned policy answers the state
    /// before an obstacle with the common level cruise: its crashes are climbs it
    /// did not take.
    #[serde(default = "one")]
    #[arg(
        long,
        default_value_t = 1,
        help = "Use every training move that climbs at least 1 m this many times per epoch: a cloned policy's crashes are climbs it answered with a level cruise"
    )]
    pub climb_repeat: usize,
    /// Weight of the scene task on the image embeddings (see
    /// [`crate::scene::SceneHead`]: nearness and the target's share per patch,
    /// from demos recorded with `--scene-cells`); 0: off.
    #[serde(default)]
    #[arg(
        long,
        default_value_t = 0.0,
        help = "Weight of a training-only scene task on the image embeddings: a linear head per patch predicts how near its surfaces are and how much of it is the target, from demos recorded with `demos --scene-cells` (samples without them are left out of it); the head is not exported. 0: off"
    )]
    pub scene_aux: f64,
    /// Strength of the photometric augmentation of training mosaics (see
    /// [`crate::augment`]: channel order, gains, contrast, brightness, grey);
    /// 0: off. Validation samples are shown as recorded.
    #[serde(default)]
    #[arg(
        long,
        default_value_t = 0.0,
        help = "Strength in [0, 1] of the photometric augmentation of training mosaics: channel order, gain per channel, contrast, brightness, grey, drawn per sample and step from the seed (the geometry, the scene cells and the label are kept). Validation is shown as recorded. 0: off"
    )]
    pub colour_jitter: f64,
    /// Log-range of the gain per channel of [`SftOptions::colour_jitter`] at
    /// strength 1 ([`crate::augment::DEFAULT_TINT`] unless set).
    #[serde(default = "default_tint")]
    #[arg(long, default_value_t = crate::augment::DEFAULT_TINT, help = "Log-range of the jitter's gain per channel at strength 1 (a tint)")]
    pub jitter_tint: f64,
    /// Keep the colour word of a description whose image the jitter shuffled
    /// or turned grey (an ablation; by default it is taken out).
    #[serde(default)]
    #[arg(
        long,
        help = "Ablation: keep the colour word of a description whose image the jitter shuffled or turned grey (by default it is taken out, so the prompt stays true)"
    )]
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        opts: SftOptions,
    }

    #[test]
    fn the_flags_defaults_are_the_options_defaults_and_each_flag_sets_its_field() {
        assert_eq!(Cli::try_parse_from(["sft"]).unwrap().opts, SftOptions::default());
        let o = Cli::try_parse_from([
            "sft",
            "--warmup",
            "7",
            "--relabelled-min-target",
            "3.5",
            "--stop-hints",
            "here,left",
            "--freeze-vision",
            "--beta2",
            "0.99",
        ])
        .unwrap()
        .opts;
        assert_eq!((o.warmup_steps, o.relabelled_min_target_m, o.beta2, o.freeze_vision), (7, 3.5, 0.99, true));
        assert_eq!(o.stop_hints, Some(vec![DirectionHint::Here, DirectionHint::Left]));
        let e = Cli::try_parse_from(["sft", "--stop-hints", "up"]).err().expect("an unknown hint is refused");
        assert!(e.to_string().contains("up"), "{e}");
    }
}
