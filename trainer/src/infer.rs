//! One control step in candle: the same inputs llama.cpp sees, teacher-forced
//! logits at the action positions, and grammar-constrained greedy decoding.

use crate::decode::constrained_argmax;
use crate::llama::{Observation, PromptTokens, Tokenizer};
use crate::model::TinyVla;
use aerodpo_core::UserTurn;
use candle_core::{Device, Tensor, D};

/// Why a candle step failed.
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    /// The mosaic does not fit the model.
    #[error(transparent)]
    Mosaic(#[from] crate::mosaic::MosaicError),
    /// The prompt could not be built or tokenized.
    #[error(transparent)]
    Llama(#[from] crate::llama::LlamaError),
    /// The description is not a valid user turn.
    #[error("invalid prompt: {0}")]
    Prompt(#[from] aerodpo_core::PromptError),
    /// A batch was built from inconsistent inputs.
    #[error("invalid batch: {0}")]
    Batch(String),
    /// A tensor operation failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Model inputs of one observation: pixels `(1, 3, S, S)` and the split prompt.
pub fn prepare(
    model: &TinyVla,
    tok: &Tokenizer,
    obs: &Observation,
    dev: &Device,
) -> Result<(Tensor, PromptTokens), InferError> {
    let cfg = model.config();
    let px = crate::mosaic::preprocess(cfg, &obs.rgb, obs.width, obs.height)?;
    let s = cfg.vision.image_size;
    let pixels = Tensor::from_vec(px, (1, 3, s, s), dev)?;
    let turn = UserTurn::new(obs.hint, &obs.description)?;
    Ok((pixels, tok.prompt_tokens(&turn)?))
}

/// Logits predicting each token of `continuation` (row `i` is the distribution
/// that `continuation[i]` was drawn from), teacher-forced in one forward pass.
pub fn continuation_logits(
    model: &TinyVla,
    pixels: &Tensor,
    prompt: &PromptTokens,
    continuation: &[u32],
) -> Result<Vec<Vec<f32>>, InferError> {
    let dev = pixels.device();
    let prefix = Tensor::new(prompt.prefix.as_slice(), dev)?.unsqueeze(0)?;
    let mut suffix_ids = prompt.suffix.clone();
    // The last continuation token is never an input.
    suffix_ids.extend_from_slice(&continuation[..continuation.len().saturating_sub(1)]);
    let suffix = Tensor::new(suffix_ids.as_slice(), dev)?.unsqueeze(0)?;
    let hidden = model.hidden(pixels, &prefix, &suffix)?;
    let total = hidden.dim(1)?;
    let n = continuation.len().max(1);
    let h = hidden.narrow(1, total - n, n)?;
    let logits = model.text.logits(&h)?.squeeze(0)?;
    Ok(logits.to_vec2::<f32>()?)
}

/// The result of a candle step.
#[derive(Debug, Clone)]
pub struct CandleStep {
    /// Chosen tokens (end token included when chosen).
    pub tokens: Vec<u32>,
    /// The action text.
    pub text: String,
}

/// Grammar-constrained greedy decoding, one full forward per token (no cache:
/// the tiny model is cheap and this path exists for checks, not deployment).
pub fn greedy(
    model: &TinyVla,
    tok: &Tokenizer,
    obs: &Observation,
    max_tokens: usize,
    dev: &Device,
) -> Result<CandleStep, InferError> {
    let (pixels, prompt) = prepare(model, tok, obs, dev)?;
    let mut tokens: Vec<u32> = Vec::new();
    let mut text: Vec<u8> = Vec::new();
    for _ in 0..max_tokens {
        let mut cont = tokens.clone();
        cont.push(0); // placeholder: only its predecessor's logits are read
        let rows = continuation_logits(model, &pixels, &prompt, &cont)?;
        let last = rows.last().expect("one row per continuation token");
        let Some(id) = constrained_argmax(last, &text, |i| tok.piece(i).to_vec(), |i| tok.is_eog(i)) else {
            break;
        };
        tokens.push(id);
        if tok.is_eog(id) {
            break;
        }
        text.extend_from_slice(tok.piece(id));
    }
    Ok(CandleStep { tokens, text: String::from_utf8_lossy(&text).into_owned() })
}

/// `max |a − b| / max |b|` over two logit rows (the parity measure).
pub fn relative_error(a: &[f32], b: &[f32]) -> f32 {
    let scale = b.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

/// Mean log-probability helper for tests: log-softmax of a logits row.
pub fn log_softmax_row(row: &Tensor) -> candle_core::Result<Tensor> {
    candle_nn::ops::log_softmax(row, D::Minus1)
}
