//! Batches: the order of samples, what each sample shows the model, and the losses of a batch.

use super::error::*;
use crate::augment::ColourJitter;
use crate::demos::{DataError, Sample};
use crate::llama::{Observation, Tokenizer};
use crate::train::ActionBatch;
use candle_core::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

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

pub(crate) fn shown_inputs(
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
