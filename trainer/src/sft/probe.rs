//! The training-only stop probe on the decoder's answer state.

pub use crate::optim::softplus;
use candle_core::{Device, Tensor};
use std::path::Path;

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
    pub(crate) head: crate::scene::LinearHead,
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
