//! `aerodpo-tiny` in candle: one definition that trains and infers.
//!
//! * [`qwen3`] — the text decoder (llama.cpp arch `qwen3`).
//! * [`clip`] — the vision encoder + `mlp` projector (llama.cpp `clip`).
//! * [`fused`] — one-node training ops (dense, norms, RoPE, SwiGLU, attention).
//! * [`TinyVla`] — both, fed one mosaic and a prompt split at the image.
//!
//! Every tensor is created through a [`VarBuilder`] under its GGUF name, so a
//! [`candle_nn::VarMap`] of the model is at once the checkpoint and the export.

pub mod clip;
pub mod fused;
pub mod ops;
pub mod qwen3;

use crate::config::ModelConfig;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// The whole VLA.
#[derive(Debug, Clone)]
pub struct TinyVla {
    cfg: ModelConfig,
    /// Text decoder.
    pub text: qwen3::Qwen3,
    /// Vision encoder + projector.
    pub vision: clip::VisionTower,
}

impl TinyVla {
    /// Builds the model for `cfg` with the project vocabulary ([`crate::vocab`]).
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let text = qwen3::Qwen3::new(&cfg.text, crate::vocab::vocab_size(), vb.clone())?;
        let vision = clip::VisionTower::new(&cfg.vision, cfg.text.hidden_size, vb)?;
        Ok(Self { cfg: cfg.clone(), text, vision })
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Final hidden states `(B, Lp + N + Ls, D)` of the sequence
    /// `prefix tokens · image embeddings · suffix tokens`, the layout llama.cpp's
    /// `mtmd` builds when the media marker sits between `prefix` and `suffix`.
    ///
    /// `pixels`: `(B, 3, S, S)` from [`crate::mosaic::preprocess`]; `prefix`:
    /// `(B, Lp)` u32; `suffix`: `(B, Ls)` u32 (pad at the end: the mask is causal).
    pub fn hidden(&self, pixels: &Tensor, prefix: &Tensor, suffix: &Tensor) -> Result<Tensor> {
        Ok(self.hidden_and_image(pixels, prefix, suffix)?.0)
    }

    /// [`TinyVla::hidden`] and the image embeddings `(B, N, D)` it read.
    pub fn hidden_and_image(&self, pixels: &Tensor, prefix: &Tensor, suffix: &Tensor) -> Result<(Tensor, Tensor)> {
        let img = self.vision.forward(pixels)?;
        let mut parts = Vec::with_capacity(3);
        if prefix.dim(1)? > 0 {
            parts.push(self.text.embed(prefix)?);
        }
        parts.push(img.clone());
        if suffix.dim(1)? > 0 {
            parts.push(self.text.embed(suffix)?);
        }
        let x = Tensor::cat(&parts, 1)?;
        Ok((self.text.forward_embeds(&x)?, img))
    }

    /// Logits `(B, L, V)` at every position (see [`TinyVla::hidden`]).
    pub fn forward(&self, pixels: &Tensor, prefix: &Tensor, suffix: &Tensor) -> Result<Tensor> {
        self.text.logits(&self.hidden(pixels, prefix, suffix)?)
    }
}
