//! The vision tower of `aerodpo-tiny`: llama.cpp `clip` with projector type `mlp`
//! (LLaVA style).
//!
//! Graph, as llama.cpp's `clip_graph_llava` runs it with
//! `clip.vision.feature_layer = [block_count]` and no class token: a stride-P
//! patch conv over the square input (patches row-major) plus bias, plus the
//! position embedding, then `pre_ln`, pre-norm blocks (LayerNorm, unmasked
//! attention with biases, LayerNorm, MLP with tanh-GELU because `clip.use_gelu`),
//! `post_ln`, and the projector `mm.0` → GELU → `mm.2` (rows = text width).
//!
//! Names mirror the mmproj GGUF: `v.patch_embd.{weight,bias}`,
//! `v.position_embd.weight`, `v.pre_ln.*`, `v.blk.N.{ln1, attn_q, attn_k, attn_v,
//! attn_out, ln2, ffn_up, ffn_down}.*`, `v.post_ln.*`, `mm.0.*`, `mm.2.*`.

use super::ops::{attention, gelu_tanh, LayerNorm, Linear};
use crate::config::VisionConfig;
use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// One pre-norm encoder block.
#[derive(Debug, Clone)]
pub struct VisionBlock {
    ln1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    ln2: LayerNorm,
    up: Linear,
    down: Linear,
    n_head: usize,
}

impl VisionBlock {
    /// Loads block `vb` (`v.blk.N`).
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let (e, f, eps) = (cfg.hidden_size, cfg.intermediate_size, cfg.layer_norm_eps);
        Ok(Self {
            ln1: LayerNorm::new(e, eps, vb.pp("ln1"))?,
            q: Linear::new(e, e, true, vb.pp("attn_q"))?,
            k: Linear::new(e, e, true, vb.pp("attn_k"))?,
            v: Linear::new(e, e, true, vb.pp("attn_v"))?,
            out: Linear::new(e, e, true, vb.pp("attn_out"))?,
            ln2: LayerNorm::new(e, eps, vb.pp("ln2"))?,
            up: Linear::new(e, f, true, vb.pp("ffn_up"))?,
            down: Linear::new(f, e, true, vb.pp("ffn_down"))?,
            n_head: cfg.num_heads,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, e) = x.dims3()?;
        let hd = e / self.n_head;
        let h = self.ln1.forward(x)?;
        if super::ops::fused() && x.dtype() == DType::F32 {
            // Heads indexed in place on (B, N, H·Dh): one attention node, no copies.
            let (q, k, v) = (self.q.forward(&h)?, self.k.forward(&h)?, self.v.forward(&h)?);
            let a = super::fused::attention(&q, &k, &v, self.n_head, self.n_head, false)?;
            let x = (x + self.out.forward(&a)?)?;
            let h = gelu_tanh(&self.up.forward(&self.ln2.forward(&x)?)?)?;
            return &x + self.down.forward(&h)?;
        }
        // Attention: (B, N, E) → (B, H, N, Dh), unmasked.
        let split = |t: Tensor| t.reshape((b, n, self.n_head, hd))?.transpose(1, 2)?.contiguous();
        let q = split(self.q.forward(&h)?)?;
        let k = split(self.k.forward(&h)?)?;
        let v = split(self.v.forward(&h)?)?;
        let a = attention(&q, &k, &v, None)?.transpose(1, 2)?.reshape((b, n, e))?;
        let x = (x + self.out.forward(&a)?)?;
        // MLP.
        let h = gelu_tanh(&self.up.forward(&self.ln2.forward(&x)?)?)?;
        &x + self.down.forward(&h)?
    }
}

/// Encoder + projector: normalised square images `(B, 3, S, S)` → image
/// embeddings `(B, (S/P)², D_text)`.
#[derive(Debug, Clone)]
pub struct VisionTower {
    patch_w: Tensor,
    patch_b: Tensor,
    pos: Tensor,
    pre_ln: LayerNorm,
    blocks: Vec<VisionBlock>,
    post_ln: LayerNorm,
    mm0: Linear,
    mm2: Linear,
    patch: usize,
    hidden: usize,
    frozen: bool,
}

impl VisionTower {
    /// Builds the tower from the root `vb`; `text_hidden` is the projector's output width.
    pub fn new(cfg: &VisionConfig, text_hidden: usize, vb: VarBuilder) -> Result<Self> {
        let (e, p) = (cfg.hidden_size, cfg.patch_size);
        let grid = cfg.image_size / p;
        let v = vb.pp("v");
        let patch_w = v.pp("patch_embd").get_with_hints((e, 3, p, p), "weight", Init::Const(0.0))?;
        let patch_b = v.pp("patch_embd").get_with_hints(e, "bias", Init::Const(0.0))?;
        let pos = v.pp("position_embd").get_with_hints((grid * grid, e), "weight", Init::Const(0.0))?;
        let blocks = (0..cfg.num_layers).map(|i| VisionBlock::new(cfg, v.pp("blk").pp(i))).collect::<Result<_>>()?;
        Ok(Self {
            patch_w,
            patch_b,
            pos,
            pre_ln: LayerNorm::new(e, cfg.layer_norm_eps, v.pp("pre_ln"))?,
            blocks,
            post_ln: LayerNorm::new(e, cfg.layer_norm_eps, v.pp("post_ln"))?,
            mm0: Linear::new(e, cfg.projector_hidden, true, vb.pp("mm").pp(0))?,
            mm2: Linear::new(cfg.projector_hidden, text_hidden, true, vb.pp("mm").pp(2))?,
            patch: p,
            hidden: e,
            frozen: false,
        })
    }

    /// Freezes the encoder (patch embedding, blocks, norms: every `v.*` weight)
    /// or thaws it; the projector (`mm.*`) always trains.
    pub fn set_frozen(&mut self, frozen: bool) {
        self.frozen = frozen;
    }

    /// Whether the encoder is frozen (see [`VisionTower::set_frozen`]).
    pub fn is_frozen(&self) -> bool {
        self.frozen
    }

    /// Image embeddings of normalised pixels `(B, 3, S, S)`.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let (b, c, s, s2) = pixels.dims4()?;
        if s != s2 || c != 3 || s % self.patch != 0 {
            candle_core::bail!(
                "vision tower expects (B, 3, S, S) with S a multiple of {}, got {:?}",
                self.patch,
                pixels.dims()
            );
        }
        let p = self.patch;
        let g = s / p;
        // 1. Stride-P conv as a GEMM: (B, 3, g, P, g, P) → (B, g, g, 3, P, P) → (B·g², 3P²).
        let cols = pixels.reshape((b, 3, g, p, g, p))?.permute((0, 2, 4, 1, 3, 5))?.contiguous()?.reshape((
            b,
            g * g,
            3 * p * p,
        ))?;
        let w = self.patch_w.reshape((self.hidden, 3 * p * p))?;
        let x = if super::ops::fused() && cols.dtype() == DType::F32 {
            super::fused::dense(&cols, &w, Some(&self.patch_b))?
        } else {
            let cols = cols.reshape((b * g * g, 3 * p * p))?;
            super::ops::add_rows(&cols.matmul(&w.t()?)?, &self.patch_b)?.reshape((b, g * g, self.hidden))?
        };
        // 2. Position embedding, pre-LN, blocks, post-LN.
        let mut x = self.pre_ln.forward(&super::ops::add_rows(&x, &self.pos)?)?;
        for blk in &self.blocks {
            x = blk.forward(&x)?;
        }
        let x = self.post_ln.forward(&x)?;
        // A frozen encoder passes no gradient back: its weights keep their values
        // and the backward pass stops at the projector.
        let x = if self.frozen { x.detach() } else { x };
        // 3. Projector mm.0 → GELU → mm.2.
        self.mm2.forward(&gelu_tanh(&self.mm0.forward(&x)?)?)
    }
}
