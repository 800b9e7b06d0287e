//! candle vs llama.cpp on the same observations: the check that the candle model
//! (what trains) and the exported GGUF + mmproj (what flies) are one model.
//!
//! For each observation llama.cpp decodes the action greedily under the action
//! grammar, recording the logits that chose each token; candle then runs the
//! same prompt, image and tokens teacher-forced and must produce the same logits
//! within [`REL_TOL`] (`max |Δ| / max |logit|` per position: llama.cpp's CPU
//! GELU uses fp16 tables and its attention may run in f16) and, at every step,
//! the same grammar-constrained argmax, i.e. the same greedy action text.

use crate::decode::constrained_argmax;
use crate::infer::{continuation_logits, prepare, relative_error, InferError};
use crate::llama::{LlamaError, LlamaSession, Observation, Tokenizer};
use crate::model::TinyVla;
use candle_core::Device;
use serde::Serialize;

/// The documented logit tolerance (relative, per position).
pub const REL_TOL: f32 = 1e-2;

/// Why a parity run failed to run (not: that parity failed).
#[derive(Debug, thiserror::Error)]
pub enum ParityError {
    /// llama.cpp failed.
    #[error(transparent)]
    Llama(#[from] LlamaError),
    /// candle failed.
    #[error(transparent)]
    Infer(#[from] InferError),
    /// llama.cpp's text chunks differ from the trainer's prompt tokens.
    #[error("observation {index}: mtmd tokenized the prompt differently from the trainer")]
    Tokens {
        /// The observation.
        index: usize,
    },
}

/// The figures of one parity run.
#[derive(Debug, Clone, Serialize)]
pub struct ParityReport {
    /// Observations compared.
    pub observations: usize,
    /// Largest relative logit error over all action positions.
    pub worst_relative_error: f32,
    /// Mean relative logit error over all action positions.
    pub mean_relative_error: f32,
    /// Action positions compared.
    pub positions: usize,
    /// Positions whose error exceeded [`REL_TOL`].
    pub positions_over_tolerance: usize,
    /// Observations whose greedy action text is identical in both.
    pub identical_actions: usize,
    /// Distinct action texts llama.cpp produced (inputs must matter).
    pub distinct_actions: usize,
    /// The tolerance used.
    pub tolerance: f32,
}

impl ParityReport {
    /// The acceptance rule: every position within tolerance and ≥ 99 % identical texts.
    pub fn passes(&self) -> bool {
        self.positions_over_tolerance == 0 && self.identical_actions * 100 >= self.observations * 99
    }
}

/// Compares `model` with the llama.cpp `session` of its export on `observations`;
/// `progress` is called after each one.
pub fn run(
    model: &TinyVla,
    tok: &Tokenizer,
    session: &mut LlamaSession<'_>,
    observations: &[Observation],
    max_tokens: usize,
    dev: &Device,
    mut progress: impl FnMut(usize),
) -> Result<ParityReport, ParityError> {
    let mut worst = 0f32;
    let mut sum = 0f64;
    let mut positions = 0usize;
    let mut over = 0usize;
    let mut identical = 0usize;
    let mut distinct = std::collections::BTreeSet::new();
    for (index, o) in observations.iter().enumerate() {
        let l = session.step(o, max_tokens)?;
        distinct.insert(l.text.clone());
        let (pixels, prompt) = prepare(model, tok, o, dev)?;
        if l.chunk_tokens != (prompt.prefix.clone(), prompt.suffix.clone()) {
            return Err(ParityError::Tokens { index });
        }
        let c = continuation_logits(model, &pixels, &prompt, &l.tokens)?;
        let mut text = Vec::new();
        let mut agree = true;
        for (k, (a, b)) in c.iter().zip(&l.logits).enumerate() {
            let e = relative_error(a, b);
            worst = worst.max(e);
            sum += e as f64;
            positions += 1;
            over += usize::from(e > REL_TOL);
            // Greedy decoding is a function of the prefix: the texts are identical
            // exactly when candle's constrained argmax follows llama.cpp's tokens.
            if agree {
                let pick = constrained_argmax(a, &text, |t| tok.piece(t).to_vec(), |t| tok.is_eog(t));
                if pick != Some(l.tokens[k]) {
                    agree = false;
                }
                text.extend_from_slice(tok.piece(l.tokens[k]));
            }
        }
        identical += usize::from(agree);
        progress(index + 1);
    }
    Ok(ParityReport {
        observations: observations.len(),
        worst_relative_error: worst,
        mean_relative_error: if positions > 0 { (sum / positions as f64) as f32 } else { 0.0 },
        positions,
        positions_over_tolerance: over,
        identical_actions: identical,
        distinct_actions: distinct.len(),
        tolerance: REL_TOL,
    })
}
