//! Supervised fine-tuning (behaviour cloning) on expert demonstrations.
//!
//! Loss: mean NLL of the action tokens only (the prompt and image positions are
//! masked, as the paper's SFT), see [`crate::train::action_loss`]. Optimiser:
//! AdamW (decoupled weight decay on matrices only; norms and biases are not
//! decayed) with linear warmup then cosine decay to `min_lr`, and global-norm
//! gradient clipping. The optimiser is written here rather than taken from
//! candle-nn because its moments must be saved and restored for `--resume`.
//!
//! **Order of samples.** Epoch `e` visits the training samples in a permutation
//! drawn from `ChaCha8(seed, e)`; step `s` takes positions `s·B .. (s+1)·B` of the
//! concatenated epochs. The order is thus a pure function of the seed, and a run
//! resumed from a checkpoint at step `s` sees exactly the samples an uninterrupted
//! run would have seen from there: none lost, none repeated.
//!
//! **Checkpoints.** `OUT/ckpt/` holds the weights (`model.safetensors`,
//! `config.toml`), the AdamW moments (`optim.safetensors`) and `state.json` (step,
//! loss history, options). It is written into `OUT/ckpt.tmp/` and swapped in by
//! renames, so a kill at any moment leaves a whole checkpoint (`ckpt/`, or
//! `ckpt.old/` during the swap).

use crate::augment::{jitter_at, ColourJitter};
use crate::checkpoint;
use crate::config::ModelConfig;
use crate::demos::{DataError, Sample};
use crate::llama::{Observation, Tokenizer};
pub use crate::optim::{softplus, AdamW, AdamWParams};
use crate::train::{action_loss, ActionBatch};
use aerodpo_core::DirectionHint;
use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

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

    fn validate(&self) -> Result<(), SftError> {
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

/// Why SFT failed.
#[derive(Debug, thiserror::Error)]
pub enum SftError {
    /// The options are unusable.
    #[error("invalid SFT options: {0}")]
    Options(String),
    /// The demonstrations could not be read.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A demonstration does not fit the model (e.g. mosaic size).
    #[error("demonstration {index} (route {route}, step {step}) does not fit the model: {message}")]
    Sample {
        /// Sample index.
        index: usize,
        /// Route.
        route: u32,
        /// Step.
        step: u32,
        /// What is wrong.
        message: String,
    },
    /// The checkpoint to resume from is unusable or does not match.
    #[error("cannot resume from {path}: {message}")]
    Resume {
        /// The checkpoint directory.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Loading a checkpoint failed.
    #[error(transparent)]
    Load(#[from] checkpoint::LoadError),
    /// Saving a checkpoint failed.
    #[error(transparent)]
    Save(#[from] checkpoint::SaveError),
    /// The vocabulary could not be loaded.
    #[error(transparent)]
    Llama(#[from] crate::llama::LlamaError),
    /// A batch could not be built.
    #[error(transparent)]
    Infer(#[from] crate::infer::InferError),
    /// A tensor operation failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// A file could not be written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// The loss became NaN or infinite.
    #[error("the loss diverged (non-finite) at step {0}; lower --lr")]
    Diverged(u64),
}

fn io(path: &Path, e: impl std::fmt::Display) -> SftError {
    SftError::Io { path: path.to_path_buf(), message: e.to_string() }
}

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

/// File of the stop probe (weights and their AdamW moments) inside a checkpoint.
pub const STOP_PROBE_FILE: &str = "stop_probe.safetensors";

/// A training-only linear probe on the decoder's final hidden state at the
/// answer position (the row that predicts the first action token): `σ(h·w + b)`
/// is trained, by binary cross-entropy weighted with
/// [`SftOptions::stop_probe`], to say whether the sample's action is a stop.
/// Its gradient asks the decoder to carry the stop to the position the answer
/// is read from; the probe itself is not part of the model or its export
/// (it is saved in the checkpoint, [`STOP_PROBE_FILE`], for `--resume`).
pub struct StopProbe {
    head: crate::scene::LinearHead,
}

impl StopProbe {
    /// A zero probe over `hidden`-wide states.
    pub fn new(hidden: usize, dev: &Device) -> candle_core::Result<Self> {
        Ok(StopProbe { head: crate::scene::LinearHead::new("stop_probe", hidden, 1, dev)? })
    }

    /// Mean binary cross-entropy of the probe on `answer` `(B, D)` against
    /// `stop` (1/0), over the samples whose `mask` is 1.
    pub fn loss(&self, answer: &Tensor, stop: &[f32], mask: &[f32]) -> candle_core::Result<Tensor> {
        let dev = answer.device();
        let z = self.logits(answer)?;
        let y = Tensor::new(stop, dev)?;
        let m = Tensor::new(mask, dev)?;
        let l = (softplus(&z)? - (&y * &z)?)?;
        let n = mask.iter().sum::<f32>().max(1.0) as f64;
        (l * m)?.sum_all()? / n
    }

    /// Probe logits `(B,)` of `answer` `(B, D)`.
    pub fn logits(&self, answer: &Tensor) -> candle_core::Result<Tensor> {
        self.head.forward(answer)?.squeeze(1)
    }

    /// The probe saved in a checkpoint's [`STOP_PROBE_FILE`] (weights and moments).
    pub fn from_file(path: &Path, hidden: usize, dev: &Device) -> Result<Self, String> {
        let mut p = StopProbe::new(hidden, dev).map_err(|e| e.to_string())?;
        p.head.load(path, dev)?;
        Ok(p)
    }
}

/// Splits samples into (train, validation) by route (see [`SftOptions::val_every_route`]).
pub fn split_samples(mut samples: Vec<Sample>, o: &SftOptions) -> (Vec<Sample>, Vec<Sample>) {
    if o.relabelled_min_target_m > 0.0 {
        let before = samples.len();
        samples.retain(|s| !s.perturbed || s.target_distance_m().is_none_or(|d| d >= o.relabelled_min_target_m));
        tracing::info!(before, after = samples.len(), "relabelled samples near the target left out");
    }
    if let Some(keep) = &o.stop_hints {
        let before = samples.len();
        samples.retain(|s| !s.is_landing() || keep.contains(&s.hint));
        tracing::info!(before, after = samples.len(), "stops with other hints left out");
    }
    let n = o.val_every_route;
    let (mut val, train): (Vec<Sample>, Vec<Sample>) = samples.into_iter().partition(|s| n > 0 && s.route % n == n - 1);
    // Validation on the expert's own states only, a fixed spread-out subset.
    val.retain(|s| !s.perturbed);
    if val.len() > o.val_max && o.val_max > 0 {
        let stride = val.len() as f64 / o.val_max as f64;
        val = (0..o.val_max).map(|i| val[(i as f64 * stride) as usize].clone()).collect();
    }
    let (mut train, val) = if train.is_empty() {
        // Too few routes to hold any out: train on everything.
        (val, Vec::new())
    } else {
        (train, val)
    };
    let relabelled = o.relabelled_land_repeat.unwrap_or(o.land_repeat).max(1);
    if o.land_repeat > 1 || relabelled > 1 {
        let extra: Vec<Sample> = train
            .iter()
            .filter(|s| s.is_landing())
            .flat_map(|s| {
                let k = if s.perturbed { relabelled } else { o.land_repeat.max(1) };
                std::iter::repeat_n(s.clone(), k - 1)
            })
            .collect();
        train.extend(extra);
    }
    if o.climb_repeat > 1 {
        let before = train.len();
        let extra: Vec<Sample> = train
            .iter()
            .filter(|s| is_climb(s))
            .flat_map(|s| std::iter::repeat_n(s.clone(), o.climb_repeat - 1))
            .collect();
        train.extend(extra);
        tracing::info!(before, after = train.len(), "climbing moves repeated");
    }
    if o.balance_hints {
        let before = train.len();
        let factor = balance_stops_by_hint(&mut train);
        tracing::info!(?factor, before, after = train.len(), "moves repeated per direction hint");
    }
    (train, val)
}

/// Repeats the moves (non-stop samples) of every direction hint whose share of
/// stops is above the whole set's, by the whole number of times that brings it
/// down to about that share.
///
/// Stops happen at the target, where the hint points anywhere; moves with a side
/// or rear hint are rare (a few turns at a route's start and after an
/// overshoot). Repeated stops ([`SftOptions::land_repeat`]) then make "to your
/// left rear" mean "land", and a policy stops at its first step. Returns the
/// repeat factor per hint (in [`aerodpo_core::DirectionHint::ALL`] order).
pub fn balance_stops_by_hint(train: &mut Vec<Sample>) -> [usize; 8] {
    let idx = |h| usize::from(crate::demos::hint_index(h));
    let (mut stops, mut moves) = ([0usize; 8], [0usize; 8]);
    for s in train.iter() {
        if s.is_landing() {
            stops[idx(s.hint)] += 1;
        } else {
            moves[idx(s.hint)] += 1;
        }
    }
    let (total_stops, total_moves): (usize, usize) = (stops.iter().sum(), moves.iter().sum());
    let mut factor = [1usize; 8];
    if total_stops == 0 || total_moves == 0 {
        return factor;
    }
    let ratio = total_stops as f64 / total_moves as f64;
    for h in 0..8 {
        if moves[h] > 0 {
            let want = stops[h] as f64 / ratio;
            factor[h] = ((want / moves[h] as f64).round() as usize).max(1);
        }
    }
    let extra: Vec<Sample> = train
        .iter()
        .filter(|s| !s.is_landing() && factor[idx(s.hint)] > 1)
        .flat_map(|s| std::iter::repeat_n(s.clone(), factor[idx(s.hint)] - 1))
        .collect();
    train.extend(extra);
    factor
}

/// Sample indices of step `step`: positions `step·B..(step+1)·B` of the seeded
/// epoch permutations of `n` samples.
pub fn batch_indices(n: usize, batch: usize, seed: u64, step: u64) -> Vec<usize> {
    let mut out = Vec::with_capacity(batch);
    let mut cached: Option<(u64, Vec<usize>)> = None;
    for p in step * batch as u64..(step + 1) * batch as u64 {
        let epoch = p / n as u64;
        if cached.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut perm: Vec<usize> = (0..n).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ epoch);
            perm.shuffle(&mut rng);
            cached = Some((epoch, perm));
        }
        out.push(cached.as_ref().map(|(_, p2)| p2[(p % n as u64) as usize]).unwrap_or(0));
    }
    out
}

/// How a training sample is shown to the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Shown {
    /// Prompt and label as recorded.
    #[default]
    AsRecorded,
    /// Without the direction hint (see [`hint_dropped`]); the label as recorded.
    WithoutHint,
    /// An auxiliary target-location question (co-training through the same text
    /// interface): no hint, the object description followed by
    /// [`AUX_QUESTION`], and as label the target's offset in the action format
    /// (see [`aux_answer`]). Only samples with a recorded offset can be shown so;
    /// others fall back to [`Shown::WithoutHint`].
    AuxTarget,
}

/// Appended to the object description of an auxiliary target-location sample.
pub const AUX_QUESTION: &str = "Where is it?";

/// The answer of an auxiliary target-location question for a body-frame
/// target offset (forward, right, down; m), in the action text's three bins:
/// horizontal distance in m (`00..=98`, saturating), height difference
/// `49 + down` m (target below the vehicle > 49, saturating), and the bearing
/// `(bearing + π) / 2π · 98` rounded (49 = straight ahead, 00/98 = behind).
pub fn aux_answer(frd: [f32; 3]) -> String {
    let bin = |v: f32| v.round().clamp(0.0, 98.0) as u32;
    let dist = (frd[0] * frd[0] + frd[1] * frd[1]).sqrt();
    let bearing = frd[1].atan2(frd[0]);
    let b = (bearing + std::f32::consts::PI) / std::f32::consts::TAU * 98.0;
    format!("{:02} {:02} {:02}", bin(dist), bin(49.0 + frd[2]), bin(b))
}

/// The observation and label of `s` shown as `shown` (what training sees).
pub fn shown_sample(s: &Sample, shown: Shown) -> Result<(Observation, String), DataError> {
    let (rgb, width, height) = s.decode_rgb()?;
    let here = aerodpo_core::DirectionHint::Here;
    let (hint, description, label) = match (shown, s.target_frd_m) {
        (Shown::AsRecorded, _) => (s.hint, s.description.clone(), s.action.clone()),
        (Shown::AuxTarget, Some(t)) => (here, format!("{} {AUX_QUESTION}", s.description), aux_answer(t)),
        (Shown::WithoutHint | Shown::AuxTarget, _) => (here, s.description.clone(), s.action.clone()),
    };
    Ok((Observation { rgb, width, height, hint, description }, label))
}

/// How each sample of step `step` is shown: [`hint_dropped`] decides the hint;
/// an independent stream `ChaCha8(seed, step)` then turns a sample into an
/// auxiliary question with probability `aux` (a pure function of seed and
/// step, so resuming shows the same).
pub fn shown_at(batch: usize, seed: u64, step: u64, hint_dropout: f64, aux: f64) -> Vec<Shown> {
    use rand::Rng;
    let drop = hint_dropped(batch, seed, step, hint_dropout);
    let mut rng =
        ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0xD1B5_4A32_D192_ED03) ^ step.rotate_left(29) ^ 0x61_75_78);
    drop.into_iter()
        .map(|d| {
            let a = aux > 0.0 && rng.gen::<f64>() < aux;
            match (a, d) {
                (true, _) => Shown::AuxTarget,
                (false, true) => Shown::WithoutHint,
                (false, false) => Shown::AsRecorded,
            }
        })
        .collect()
}

/// Which samples of step `step` lose their direction hint: position `j` of the
/// batch does when the `j`-th uniform draw of `ChaCha8(seed, step)` is below
/// `p`. A pure function of (seed, step), so a resumed run drops exactly the
/// hints an uninterrupted one would. The prompt then reads `Fly and find the
/// target. …` (the hint text of [`aerodpo_core::DirectionHint::Here`] is empty)
/// and the label stays the expert's: the model has to find the target in the
/// image instead of reading the direction off the text, which is what its stop
/// and its bearing need when the hint alone does not decide the action.
pub fn hint_dropped(batch: usize, seed: u64, step: u64, p: f64) -> Vec<bool> {
    use rand::Rng;
    if p <= 0.0 {
        return vec![false; batch];
    }
    let mut rng =
        ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step.rotate_left(17) ^ 0x68_69_6e_74);
    (0..batch).map(|_| rng.gen::<f64>() < p).collect()
}

/// Builds the batch of `idx`.
pub fn make_batch(
    model: &crate::TinyVla,
    tok: &Tokenizer,
    samples: &[Sample],
    idx: &[usize],
    dev: &Device,
) -> Result<ActionBatch, SftError> {
    make_batch_shown(model, tok, samples, idx, &[], &[], dev)
}

/// [`make_batch`] where `shown[j]` (missing: as recorded) says how the `j`-th
/// sample is shown and `jitter[j]` (missing: none) how its colours are changed.
pub fn make_batch_shown(
    model: &crate::TinyVla,
    tok: &Tokenizer,
    samples: &[Sample],
    idx: &[usize],
    shown: &[Shown],
    jitter: &[ColourJitter],
    dev: &Device,
) -> Result<ActionBatch, SftError> {
    let (obs, acts) = shown_inputs(samples, idx, shown, jitter)?;
    ActionBatch::new(model, tok, &obs, &acts, dev).map_err(|e| batch_error(e, samples, idx))
}

/// [`make_batch_shown`] for prompts whose part before the image varies in
/// length (`--text-first`): one batch per length.
pub fn make_groups_shown(
    model: &crate::TinyVla,
    tok: &Tokenizer,
    samples: &[Sample],
    idx: &[usize],
    shown: &[Shown],
    jitter: &[ColourJitter],
    dev: &Device,
) -> Result<crate::train::PrefixGroups, SftError> {
    let (obs, acts) = shown_inputs(samples, idx, shown, jitter)?;
    crate::train::PrefixGroups::new(model, tok, &obs, &acts, dev).map_err(|e| batch_error(e, samples, idx))
}

fn shown_inputs(
    samples: &[Sample],
    idx: &[usize],
    shown: &[Shown],
    jitter: &[ColourJitter],
) -> Result<(Vec<Observation>, Vec<String>), SftError> {
    let mut obs = Vec::with_capacity(idx.len());
    let mut acts = Vec::with_capacity(idx.len());
    for (j, &i) in idx.iter().enumerate() {
        let s = &samples[i];
        let (mut o, a) = shown_sample(s, shown.get(j).copied().unwrap_or_default()).map_err(|e| SftError::Sample {
            index: i,
            route: s.route,
            step: s.step,
            message: e.to_string(),
        })?;
        if let Some(jit) = jitter.get(j) {
            jit.apply(&mut o.rgb);
            o.description = jit.description(&o.description);
        }
        obs.push(o);
        acts.push(a);
    }
    Ok((obs, acts))
}

fn batch_error(e: crate::infer::InferError, samples: &[Sample], idx: &[usize]) -> SftError {
    match e {
        crate::infer::InferError::Mosaic(m) => SftError::Sample {
            index: idx[0],
            route: samples[idx[0]].route,
            step: samples[idx[0]].step,
            message: m.to_string(),
        },
        e => e.into(),
    }
}

/// Mean action loss over `samples` (no gradients), in batches of `batch`.
pub fn mean_loss(
    model: &crate::TinyVla,
    tok: &Tokenizer,
    samples: &[Sample],
    batch: usize,
    dev: &Device,
) -> Result<f32, SftError> {
    let (mut sum, mut n) = (0f64, 0usize);
    for chunk in (0..samples.len()).collect::<Vec<_>>().chunks(batch.max(1)) {
        let l = make_groups_shown(model, tok, samples, chunk, &[], &[], dev)?
            .action_loss(model)?
            .detach()
            .to_scalar::<f32>()?;
        sum += l as f64 * chunk.len() as f64;
        n += chunk.len();
    }
    Ok(if n == 0 { f32::NAN } else { (sum / n as f64) as f32 })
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

fn save_checkpoint(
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

/// Progress of one step, for the caller's progress bar.
#[derive(Debug, Clone, Copy)]
pub struct StepInfo {
    /// Steps done.
    pub step: u64,
    /// Total steps.
    pub steps: u64,
    /// Loss of this step.
    pub loss: f32,
    /// Learning rate used.
    pub lr: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f32,
    /// Seconds of this step.
    pub seconds: f64,
}

/// The result of a run.
#[derive(Debug, Clone, Serialize)]
pub struct SftReport {
    /// Final state (options, losses, …).
    pub state: RunState,
    /// Step the run started at (0, or the resumed step).
    pub resumed_from: u64,
    /// Validation samples.
    pub val_samples: usize,
    /// Final validation loss.
    pub final_val_loss: Option<f32>,
    /// Mean of the last 50 training losses.
    pub final_train_loss: f32,
    /// Mean seconds per step in this invocation.
    pub step_seconds: f64,
    /// Samples per second in this invocation.
    pub samples_per_second: f64,
}

/// Runs SFT: from `init` (a checkpoint) or a fresh seeded init of `cfg`, or from
/// the run's own checkpoint when `resume`. Writes checkpoints into `out`.
/// `on_step` returns `false` to stop after the current step (a checkpoint is
/// written first, as at an interruption the run is resumed from).
#[allow(clippy::too_many_arguments)]
pub fn run(
    cfg: &ModelConfig,
    samples: Vec<Sample>,
    out: &Path,
    o: &SftOptions,
    init: Option<&Path>,
    resume: bool,
    dev: &Device,
    mut on_step: impl FnMut(&StepInfo) -> bool,
) -> Result<(SftReport, crate::init::VarModel), SftError> {
    o.validate()?;
    if samples.is_empty() {
        return Err(SftError::Data(DataError::Empty(out.to_path_buf())));
    }
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let (train, val) = split_samples(samples, o);
    let mut tok = Tokenizer::for_config(cfg)?;
    tok.set_text_first(o.text_first);
    let (mut vm, mut opt, mut state) = match (resume, latest_checkpoint(out)) {
        (true, Some(ck)) => {
            let rerr = |m: String| SftError::Resume { path: ck.clone(), message: m };
            let ccfg = ModelConfig::from_file(&ck.join(checkpoint::CONFIG_FILE)).map_err(|e| rerr(e.to_string()))?;
            if &ccfg != cfg {
                return Err(rerr("the checkpoint's model config differs from --config".into()));
            }
            let (_, vm) = checkpoint::load(&ck, dev)?;
            let st: RunState = serde_json::from_slice(
                &std::fs::read(ck.join(STATE_FILE)).map_err(|e| rerr(format!("{STATE_FILE}: {e}")))?,
            )
            .map_err(|e| rerr(format!("{STATE_FILE}: {e}")))?;
            if st.options != *o {
                return Err(rerr(format!("the run was started with other options: {:?}", st.options)));
            }
            if st.train_samples != train.len() {
                return Err(rerr(format!(
                    "the run was started on {} training samples, the data now has {}",
                    st.train_samples,
                    train.len()
                )));
            }
            let mut opt = AdamW::new(&vm.varmap)?;
            opt.load_state(&ck.join(OPTIM_FILE), dev).map_err(rerr)?;
            (vm, opt, st)
        }
        (true, None) => {
            return Err(SftError::Resume { path: out.join(CKPT_DIR), message: "no checkpoint to resume from".into() })
        }
        (false, existing) => {
            if let Some(ck) = existing {
                return Err(SftError::Resume {
                    path: ck,
                    message: "the output already holds a run; pass --resume to continue it or choose another --out"
                        .into(),
                });
            }
            let vm = match init {
                Some(p) => {
                    let (icfg, vm) = checkpoint::load(p, dev)?;
                    if &icfg != cfg {
                        return Err(SftError::Options(format!("--init {} has another model config", p.display())));
                    }
                    vm
                }
                None => crate::init::init(cfg, o.seed, dev)?,
            };
            let opt = AdamW::new(&vm.varmap)?;
            let st = RunState {
                options: o.clone(),
                step: 0,
                train_samples: train.len(),
                losses: Vec::new(),
                val_losses: Vec::new(),
                train_seconds: 0.0,
                scene_losses: Vec::new(),
            };
            (vm, opt, st)
        }
    };
    vm.model.vision.set_frozen(o.freeze_vision);
    // Training-only heads, restored from the checkpoint on a resume.
    let resume_head = |h: &mut crate::scene::LinearHead, file: &str| -> Result<(), SftError> {
        match latest_checkpoint(out) {
            Some(ck) if state.step > 0 => {
                h.load(&ck.join(file), dev).map_err(|message| SftError::Resume { path: ck.clone(), message })
            }
            _ => Ok(()),
        }
    };
    let mut probe = if o.stop_probe > 0.0 {
        let mut p = StopProbe::new(cfg.text.hidden_size, dev)?;
        resume_head(&mut p.head, STOP_PROBE_FILE)?;
        Some(p)
    } else {
        None
    };
    let mut scene = if o.scene_aux > 0.0 {
        if !train.iter().any(|s| s.scene.is_some()) {
            return Err(SftError::Options(
                "--scene-aux needs demonstrations recorded with `demos --scene-cells`: no training sample has scene cells"
                    .into(),
            ));
        }
        let mut h = crate::scene::SceneHead::new(cfg.text.hidden_size, dev)?;
        resume_head(&mut h.head, crate::scene::SCENE_HEAD_FILE)?;
        Some(h)
    } else {
        None
    };
    // Fail early on a sample that does not fit the model rather than mid-run.
    make_batch(&vm.model, &tok, &train, &[0], dev)?;
    let resumed_from = state.step;
    let t_start = std::time::Instant::now();
    while state.step < o.steps {
        let t0 = std::time::Instant::now();
        let idx = batch_indices(train.len(), o.batch_size, o.seed, state.step);
        let shown = shown_at(idx.len(), o.seed, state.step, o.hint_dropout, o.aux_target);
        let jitter =
            jitter_at(idx.len(), o.seed, state.step, o.colour_jitter, o.jitter_tint, o.jitter_keep_colour_words);
        let loss = if probe.is_none() && scene.is_none() {
            if o.text_first {
                make_groups_shown(&vm.model, &tok, &train, &idx, &shown, &jitter, dev)?.action_loss(&vm.model)?
            } else {
                action_loss(&vm.model, &make_batch_shown(&vm.model, &tok, &train, &idx, &shown, &jitter, dev)?)?
            }
        } else {
            let batch = make_batch_shown(&vm.model, &tok, &train, &idx, &shown, &jitter, dev)?;
            let parts = crate::train::action_loss_parts(&vm.model, &batch)?;
            let mut loss = parts.loss;
            if let Some(p) = &probe {
                // The probe sees the samples shown as actions (not the auxiliary question).
                let mask: Vec<f32> = shown.iter().map(|s| f32::from(u8::from(*s != Shown::AuxTarget))).collect();
                let stop: Vec<f32> = idx.iter().map(|&i| f32::from(u8::from(train[i].is_landing()))).collect();
                loss = (loss + (p.loss(&parts.answer, &stop, &mask)? * o.stop_probe)?)?;
            }
            if let Some(h) = &scene {
                let targets = crate::scene::scene_targets(cfg, &train, &idx, dev).map_err(|message| {
                    SftError::Sample { index: idx[0], route: train[idx[0]].route, step: train[idx[0]].step, message }
                })?;
                let mut sl = crate::scene::SceneLoss::default();
                if let Some(t) = targets {
                    let (l, p) = h.loss(&parts.image, &t)?;
                    sl = p;
                    loss = (loss + (l * o.scene_aux)?)?;
                }
                state.scene_losses.push(sl);
            }
            loss
        };
        let lv = loss.to_scalar::<f32>()?;
        if !lv.is_finite() {
            return Err(SftError::Diverged(state.step));
        }
        let grads = loss.backward()?;
        let lr = o.lr_at(state.step);
        let grad_norm = opt.step(&grads, o, lr, state.step + 1)?;
        if let Some(p) = probe.as_mut() {
            p.head.step(&grads, o, lr, state.step + 1)?;
        }
        if let Some(h) = scene.as_mut() {
            h.head.step(&grads, o, lr, state.step + 1)?;
        }
        state.step += 1;
        state.losses.push(lv);
        let dt = t0.elapsed().as_secs_f64();
        state.train_seconds += dt;
        let go_on = on_step(&StepInfo { step: state.step, steps: o.steps, loss: lv, lr, grad_norm, seconds: dt });
        if !go_on || state.step % o.checkpoint_every == 0 || state.step == o.steps {
            if !val.is_empty() {
                let vl = mean_loss(&vm.model, &tok, &val, o.batch_size, dev)?;
                state.val_losses.push((state.step, vl));
            }
            let mut heads = Vec::new();
            if let Some(p) = &probe {
                heads.push((STOP_PROBE_FILE, &p.head));
            }
            if let Some(h) = &scene {
                heads.push((crate::scene::SCENE_HEAD_FILE, &h.head));
            }
            save_checkpoint(out, cfg, &vm.varmap, &opt, &heads, &state)?;
        }
        if !go_on {
            break;
        }
    }
    let done = state.step - resumed_from;
    let secs = t_start.elapsed().as_secs_f64();
    let tail = &state.losses[state.losses.len().saturating_sub(50)..];
    let report = SftReport {
        resumed_from,
        val_samples: val.len(),
        final_val_loss: state.val_losses.last().map(|x| x.1),
        final_train_loss: tail.iter().sum::<f32>() / tail.len().max(1) as f32,
        step_seconds: if done > 0 { secs / done as f64 } else { 0.0 },
        samples_per_second: if secs > 0.0 { (done as usize * o.batch_size) as f64 / secs } else { 0.0 },
        state,
    };
    Ok((report, vm))
}

/// Draws the loss curves (training loss, its moving average, validation points)
/// as a PNG, log-scaled in y.
pub fn plot_losses(path: &Path, losses: &[f32], val: &[(u64, f32)]) -> Result<(), SftError> {
    let (w, h) = (900u32, 450u32);
    let (ml, mr, mt, mb) = (50i64, 20i64, 20i64, 40i64);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let vals: Vec<f32> =
        losses.iter().chain(val.iter().map(|v| &v.1)).copied().filter(|v| v.is_finite() && *v > 0.0).collect();
    if vals.is_empty() {
        return Err(io(path, "no finite loss to plot"));
    }
    let lo = vals.iter().copied().fold(f32::INFINITY, f32::min).ln();
    let hi = vals.iter().copied().fold(f32::NEG_INFINITY, f32::max).ln().max(lo + 1e-3);
    let n = losses.len().max(1) as f64;
    let px = |i: f64| ml + ((i / n) * (w as i64 - ml - mr) as f64) as i64;
    let py = |v: f32| mt + (((hi - v.max(1e-12).ln()) / (hi - lo)) as f64 * (h as i64 - mt - mb) as f64) as i64;
    let mut put = |x: i64, y: i64, c: [u8; 3]| {
        if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
            img.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    };
    // Axes and decade grid lines (log scale).
    for x in ml..(w as i64 - mr) {
        put(x, h as i64 - mb, [0, 0, 0]);
    }
    for y in mt..=(h as i64 - mb) {
        put(ml, y, [0, 0, 0]);
    }
    let mut d = lo.exp().log10().floor() as i32;
    while (10f32.powi(d)).ln() <= hi {
        let y = py(10f32.powi(d));
        if y >= mt {
            for x in (ml..(w as i64 - mr)).step_by(4) {
                put(x, y, [200, 200, 200]);
            }
        }
        d += 1;
    }
    let mut line = |pts: &[(i64, i64)], c: [u8; 3]| {
        for p in pts.windows(2) {
            let (dx, dy) = (p[1].0 - p[0].0, p[1].1 - p[0].1);
            let k = dx.abs().max(dy.abs()).max(1);
            for t in 0..=k {
                put(p[0].0 + dx * t / k, p[0].1 + dy * t / k, c);
            }
        }
    };
    let raw: Vec<(i64, i64)> = losses.iter().enumerate().map(|(i, &l)| (px(i as f64), py(l))).collect();
    line(&raw, [170, 200, 255]);
    let mut ema = Vec::with_capacity(losses.len());
    let mut e = losses.first().copied().unwrap_or(0.0);
    for (i, &l) in losses.iter().enumerate() {
        e = 0.95 * e + 0.05 * l;
        ema.push((px(i as f64), py(e)));
    }
    line(&ema, [0, 60, 200]);
    let vpts: Vec<(i64, i64)> = val.iter().map(|&(s, l)| (px(s as f64), py(l))).collect();
    line(&vpts, [220, 80, 0]);
    for &(x, y) in &vpts {
        for dx in -3..=3 {
            for dy in -3..=3 {
                put(x + dx, y + dy, [220, 80, 0]);
            }
        }
    }
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png).map_err(|e| io(path, e))?;
    crate::fsutil::write_atomic(path, buf.get_ref()).map_err(|e| io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    #[test]
    fn schedule_warms_up_then_decays() {
        let o = SftOptions { steps: 100, warmup_steps: 10, lr: 1e-3, min_lr: 1e-5, ..Default::default() };
        assert!((o.lr_at(0) - 1e-4).abs() < 1e-12);
        assert!((o.lr_at(9) - 1e-3).abs() < 1e-12);
        assert!((o.lr_at(10) - 1e-3).abs() < 1e-12);
        assert!(o.lr_at(55) < o.lr_at(30));
        assert!((o.lr_at(100) - 1e-5).abs() < 1e-9);
    }

    /// A sample with no image: what the sample-mix functions look at.
    fn labelled(route: u32, hint: aerodpo_core::DirectionHint, action: &str) -> Sample {
        Sample {
            png: vec![],
            hint,
            description: "x".into(),
            action: action.into(),
            split: "train".into(),
            route,
            step: 0,
            perturbed: false,
            target_frd_m: None,
            scene: None,
        }
    }

    #[test]
    fn climbing_moves_are_repeated() {
        let mk = |action: &str| labelled(0, aerodpo_core::DirectionHint::StraightAhead, action);
        // Down bins: 00 = 5 m up, 39 ≈ 1 m up, 44 ≈ 0.5 m up, 49 level, 98 = 5 m down.
        let data = vec![mk("98 00 49"), mk("00 00 49"), mk("98 39 49"), mk("98 44 49"), mk("98 49 49"), mk("98 98 49")];
        let climbs: Vec<bool> = data.iter().map(is_climb).collect();
        assert_eq!(climbs, [true, true, true, false, false, false]);
        assert!(!is_climb(&mk("00 00 49 LAND")) && !is_climb(&mk("not an action")));
        let o = SftOptions { val_every_route: 0, climb_repeat: 3, ..Default::default() };
        let (train, _) = split_samples(data.clone(), &o);
        assert_eq!(train.len(), 6 + 3 * 2);
        assert_eq!(train.iter().filter(|s| s.action == "98 00 49").count(), 3);
        assert_eq!(train.iter().filter(|s| s.action == "98 49 49").count(), 1);
        let (once, _) = split_samples(data, &SftOptions { climb_repeat: 1, ..o });
        assert_eq!(once.len(), 6);
    }

    #[test]
    fn stops_are_repeated_and_validation_is_held_out_by_route() {
        let mk = |route: u32, action: &str| labelled(route, aerodpo_core::DirectionHint::Here, action);
        let data = vec![mk(0, "10 49 49"), mk(0, "00 49 49 LAND"), mk(1, "10 49 49"), mk(1, "00 49 49 LAND")];
        let o = SftOptions { val_every_route: 2, land_repeat: 3, ..Default::default() };
        let (train, val) = split_samples(data.clone(), &o);
        assert_eq!(val.len(), 2);
        assert!(val.iter().all(|s| s.route == 1));
        assert_eq!(train.len(), 4);
        assert_eq!(train.iter().filter(|s| s.action.ends_with("LAND")).count(), 3);
        let (train, val) = split_samples(data.clone(), &SftOptions { val_every_route: 0, land_repeat: 2, ..o.clone() });
        assert_eq!((train.len(), val.len()), (6, 0));
        // Relabelled stops can be repeated differently from the expert's own.
        let mut data = data;
        data[3].perturbed = true;
        let o2 = SftOptions { val_every_route: 0, land_repeat: 4, relabelled_land_repeat: Some(1), ..o };
        let (train, _) = split_samples(data, &o2);
        let stops = |p: bool| train.iter().filter(|s| s.action.ends_with("LAND") && s.perturbed == p).count();
        assert_eq!((stops(false), stops(true)), (4, 1));
    }

    #[test]
    fn relabelled_samples_near_the_target_can_be_left_out() {
        let at = |perturbed: bool, frd: Option<[f32; 3]>, action: &str| Sample {
            perturbed,
            target_frd_m: frd,
            scene: None,
            ..labelled(0, aerodpo_core::DirectionHint::StraightAhead, action)
        };
        let data = vec![
            at(false, Some([3.0, 0.0, 4.0]), "00 49 49 LAND"), // the expert's own landing, 5 m: kept
            at(true, Some([3.0, 0.0, 4.0]), "00 49 49 LAND"),  // relabelled, 5 m: out
            at(true, Some([0.0, 24.0, 7.0]), "40 49 49"),      // relabelled, 25 m: kept (not closer)
            at(true, Some([20.0, 0.0, 0.0]), "40 49 49"),      // relabelled, 20 m: out
            at(true, None, "00 49 49 LAND"),                   // no recorded offset: kept
        ];
        let o = SftOptions { val_every_route: 0, relabelled_min_target_m: 25.0, ..Default::default() };
        let (train, _) = split_samples(data.clone(), &o);
        let kept: Vec<_> = train.iter().map(|s| (s.perturbed, s.target_distance_m())).collect();
        assert_eq!(kept, vec![(false, Some(5.0)), (true, Some(25.0)), (true, None)]);
        let (all, _) = split_samples(data, &SftOptions { relabelled_min_target_m: 0.0, ..o.clone() });
        assert_eq!(all.len(), 5);
        let bad = SftOptions { relabelled_min_target_m: f32::NAN, ..o };
        assert!(bad.validate().unwrap_err().to_string().contains("--relabelled-min-target"));
    }

    #[test]
    fn stops_with_other_hints_can_be_left_out() {
        use aerodpo_core::DirectionHint::{ForwardLeft, RightRear, StraightAhead};
        let mk = |hint, action: &str| labelled(0, hint, action);
        let data = vec![
            mk(StraightAhead, "00 49 49 LAND"),
            mk(RightRear, "00 49 49 LAND"),
            mk(RightRear, "00 49 98"),
            mk(ForwardLeft, "00 49 49 LAND"),
        ];
        let keep = Some(vec![StraightAhead, ForwardLeft]);
        let o = SftOptions { val_every_route: 0, stop_hints: keep, land_repeat: 2, ..Default::default() };
        let (train, _) = split_samples(data, &o);
        let got: Vec<_> = train.iter().map(|s| (s.hint, s.is_landing())).collect();
        // The right-rear stop is gone (its move stays); the kept stops are repeated.
        assert_eq!(
            got,
            vec![
                (StraightAhead, true),
                (RightRear, false),
                (ForwardLeft, true),
                (StraightAhead, true),
                (ForwardLeft, true)
            ]
        );
        let none = SftOptions { stop_hints: Some(vec![]), ..o };
        assert!(none.validate().unwrap_err().to_string().contains("--stop-hints"));
    }

    #[test]
    fn hint_balance_makes_no_hint_predict_the_stop() {
        use aerodpo_core::DirectionHint::{Left, StraightAhead};
        let mk = |hint, action: &str| labelled(0, hint, action);
        // 2 stops and 18 moves straight ahead, 2 stops and 2 turns to the left:
        // alone, "to your left" is a coin toss between landing and turning.
        let mut data: Vec<Sample> = (0..18).map(|_| mk(StraightAhead, "50 49 49")).collect();
        data.extend([mk(StraightAhead, "00 49 49 LAND"), mk(StraightAhead, "00 49 49 LAND")]);
        data.extend([mk(Left, "00 49 00"), mk(Left, "00 49 00"), mk(Left, "00 49 49 LAND"), mk(Left, "00 49 49 LAND")]);
        let f = balance_stops_by_hint(&mut data);
        let i = |h| aerodpo_core::DirectionHint::ALL.iter().position(|&x| x == h).unwrap();
        // The mix stops on 4 of 20 moves (0.2); "left" needs 2 / 0.2 = 10 moves: 5× its 2.
        assert_eq!((f[i(StraightAhead)], f[i(Left)]), (1, 5));
        let left = data.iter().filter(|s| s.hint == Left).count();
        assert_eq!((data.len(), left), (24 + 8, 12));
        assert_eq!(data.iter().filter(|s| s.action.ends_with("LAND")).count(), 4, "stops are not repeated");
        // Nothing to balance without stops.
        let mut moves = vec![mk(Left, "00 49 00")];
        assert_eq!(balance_stops_by_hint(&mut moves), [1; 8]);
        assert_eq!(moves.len(), 1);
    }

    #[test]
    fn batches_cover_each_epoch_once_and_are_seeded() {
        let n = 13;
        let mut seen = vec![0; n];
        // 13 samples × 2 epochs = 26 positions = 13 steps of 2.
        for s in 0..13 {
            for i in batch_indices(n, 2, 5, s) {
                seen[i] += 1;
            }
        }
        assert!(seen.iter().all(|&c| c == 2), "{seen:?}");
        assert_eq!(batch_indices(n, 4, 5, 3), batch_indices(n, 4, 5, 3));
        assert_ne!(batch_indices(n, 4, 5, 0), batch_indices(n, 4, 6, 0));
    }

    #[test]
    fn adamw_moments_keep_no_graph_alive() {
        // The gradient of a weight that multiplies an activation references that
        // activation's graph unless detached; moments built from it would chain
        // every step's forward graph (memory growing by a batch's activations per step).
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let w = vb.get_with_hints((3, 1), "w", candle_nn::Init::Const(0.5)).unwrap();
        let x = vb.get_with_hints((4, 3), "x", candle_nn::Init::Const(1.0)).unwrap();
        let mut opt = AdamW::new(&vm).unwrap();
        let o = SftOptions::default();
        for t in 1..=3 {
            let act = x.sqr().unwrap();
            let loss = act.matmul(&w).unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            assert!(grads.get(&w).unwrap().track_op(), "the case under test: a gradient that tracks its graph");
            opt.step(&grads, &o, 1e-2, t).unwrap();
        }
        assert!(opt.moments().all(|m| !m.track_op()), "a moment references a graph");
        assert!(vm.all_vars().iter().all(|v| v.as_tensor().is_variable()));
    }

    #[test]
    fn text_first_refuses_the_stop_probe() {
        let o = SftOptions { text_first: true, ..Default::default() };
        assert!(o.validate().is_ok());
        let e = SftOptions { stop_probe: 1.0, ..o }.validate().unwrap_err();
        assert!(e.to_string().contains("--text-first"), "{e}");
    }

    #[test]
    fn hint_dropout_is_seeded_and_near_its_rate() {
        assert_eq!(hint_dropped(8, 3, 10, 0.0), vec![false; 8]);
        assert_eq!(hint_dropped(8, 3, 10, 0.3), hint_dropped(8, 3, 10, 0.3));
        assert_ne!(
            (0..20).map(|s| hint_dropped(8, 3, s, 0.3)).collect::<Vec<_>>(),
            (0..20).map(|s| hint_dropped(8, 4, s, 0.3)).collect::<Vec<_>>()
        );
        let dropped: usize = (0..500).map(|s| hint_dropped(8, 1, s, 0.25).iter().filter(|&&d| d).count()).sum();
        let rate = dropped as f64 / 4000.0;
        assert!((0.22..0.28).contains(&rate), "rate {rate}");
        let bad = SftOptions { hint_dropout: 1.0, ..Default::default() };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn colour_jitter_changes_the_pixels_only_and_is_bounded() {
        let mut s = labelled(3, aerodpo_core::DirectionHint::Left, "05 00 00");
        let img = image::RgbImage::from_fn(8, 16, |x, y| image::Rgb([(x * 30) as u8, (y * 15) as u8, 90]));
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        s.png = png;
        s.description = "a large red cylindrical water tank on a rooftop".into();
        let samples = vec![s];
        let (plain, acts) = shown_inputs(&samples, &[0], &[], &[]).unwrap();
        let swap = ColourJitter { order: [2, 1, 0], ..ColourJitter::IDENTITY };
        let (jittered, acts_j) = shown_inputs(&samples, &[0], &[], &[swap]).unwrap();
        assert_eq!(acts, acts_j);
        // A shuffled image no longer shows the red: the description loses the word.
        assert_eq!(plain[0].description, "a large red cylindrical water tank on a rooftop");
        assert_eq!(jittered[0].description, "a large cylindrical water tank on a rooftop");
        let tint = ColourJitter { brightness: 5.0, ..ColourJitter::IDENTITY };
        assert_eq!(shown_inputs(&samples, &[0], &[], &[tint]).unwrap().0[0].description, plain[0].description);
        assert_eq!((plain[0].width, plain[0].height), (jittered[0].width, jittered[0].height));
        assert_eq!(plain[0].rgb, img.into_raw());
        for (a, b) in jittered[0].rgb.chunks_exact(3).zip(plain[0].rgb.chunks_exact(3)) {
            assert_eq!(a, [b[2], b[1], b[0]]);
        }
        for bad in [-0.1, 1.5, f64::NAN] {
            assert!(SftOptions { colour_jitter: bad, ..Default::default() }.validate().is_err(), "{bad}");
        }
        assert!(SftOptions { colour_jitter: 1.0, ..Default::default() }.validate().is_ok());
    }

    #[test]
    fn aux_answers_encode_the_offset_and_draws_are_seeded() {
        assert_eq!(aux_answer([10.0, 0.0, 5.0]), "10 54 49");
        assert_eq!(aux_answer([0.0, 3.0, -2.0]), "03 47 74");
        assert_eq!(aux_answer([-200.0, 0.0, 80.0]), "98 98 98");
        assert!(aux_answer([-5.0, -0.001, 0.0]).ends_with(" 00"));
        for t in [[1.0f32, 2.0, 3.0], [-40.0, 7.0, -60.0], [0.0, 0.0, 0.0]] {
            assert!(aux_answer(t).parse::<aerodpo_core::Decision>().is_ok(), "{t:?}");
        }
        assert_eq!(shown_at(8, 2, 5, 0.3, 0.0).iter().filter(|s| **s == Shown::AuxTarget).count(), 0);
        assert_eq!(shown_at(8, 2, 5, 0.3, 0.5), shown_at(8, 2, 5, 0.3, 0.5));
        // The hint draws do not depend on the auxiliary rate.
        let no_aux: Vec<bool> = shown_at(8, 2, 5, 0.3, 0.0).iter().map(|s| *s == Shown::WithoutHint).collect();
        assert_eq!(no_aux, hint_dropped(8, 2, 5, 0.3));
        let n: usize =
            (0..500).map(|st| shown_at(8, 1, st, 0.0, 0.4).iter().filter(|s| **s == Shown::AuxTarget).count()).sum();
        assert!((0.37..0.43).contains(&(n as f64 / 4000.0)), "{n}");
        assert!(SftOptions { aux_target: 1.0, ..Default::default() }.validate().is_err());
    }
}
