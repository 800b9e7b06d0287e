//! The text decoder of `aerodpo-tiny`, llama.cpp arch `qwen3`: RMSNorm pre-norm
//! blocks, grouped-query attention with per-head RMSNorm on q and k, NEOX-style
//! RoPE (rotate halves), SwiGLU MLP, output tied to the token embedding.
//!
//! Tensor names mirror the GGUF: `token_embd.weight`, `output_norm.weight`,
//! `blk.N.{attn_norm, attn_q, attn_k, attn_v, attn_output, attn_q_norm,
//! attn_k_norm, ffn_norm, ffn_gate, ffn_up, ffn_down}.weight`.

use super::fused;
use super::ops::{attention, causal_mask, silu, Linear, RmsNorm};
use crate::config::TextConfig;
use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

/// NEOX rotary tables `cos`, `sin` of shape `(L, Dh/2)`.
#[derive(Debug, Clone)]
pub struct Rope {
    inv_freq: Vec<f64>,
}

impl Rope {
    /// Frequencies `θ^(−2i/Dh)`, as llama.cpp's `rope_neox` uses them.
    pub fn new(head_dim: usize, theta: f32) -> Self {
        let inv_freq = (0..head_dim / 2).map(|i| (theta as f64).powf(-2.0 * i as f64 / head_dim as f64)).collect();
        Self { inv_freq }
    }

    /// `(cos, sin)` for positions `0..len`.
    pub fn tables(&self, len: usize, dev: &Device) -> Result<(Tensor, Tensor)> {
        let h = self.inv_freq.len();
        let mut c = Vec::with_capacity(len * h);
        let mut s = Vec::with_capacity(len * h);
        for p in 0..len {
            for f in &self.inv_freq {
                let a = p as f64 * f;
                c.push(a.cos() as f32);
                s.push(a.sin() as f32);
            }
        }
        Ok((Tensor::from_vec(c, (len, h), dev)?, Tensor::from_vec(s, (len, h), dev)?))
    }
}

/// `x·cos + rotate_half(x)·sin` on `(B, H, L, Dh)`; differentiable.
fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    candle_nn::rotary_emb::rope_slow(x, cos, sin)
}

/// Self-attention of one block.
#[derive(Debug, Clone)]
pub struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    n_head: usize,
    n_kv: usize,
    head_dim: usize,
}

impl Attention {
    /// Loads `attn_q/k/v/output` and `attn_q_norm/attn_k_norm` under `vb` (a `blk.N`).
    pub fn new(cfg: &TextConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let hd = cfg.head_dim;
        Ok(Self {
            q: Linear::new(d, cfg.num_heads * hd, false, vb.pp("attn_q"))?,
            k: Linear::new(d, cfg.num_kv_heads * hd, false, vb.pp("attn_k"))?,
            v: Linear::new(d, cfg.num_kv_heads * hd, false, vb.pp("attn_v"))?,
            o: Linear::new(cfg.num_heads * hd, d, false, vb.pp("attn_output"))?,
            q_norm: RmsNorm::new(hd, cfg.rms_norm_eps, vb.pp("attn_q_norm"))?,
            k_norm: RmsNorm::new(hd, cfg.rms_norm_eps, vb.pp("attn_k_norm"))?,
            n_head: cfg.num_heads,
            n_kv: cfg.num_kv_heads,
            head_dim: hd,
        })
    }

    fn forward(&self, x: &Tensor, cos: &Tensor, sin: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let hd = self.head_dim;
        if super::ops::fused() && x.dtype() == DType::F32 {
            // One node per step on the (B, L, H·Dh) layout the projections give:
            // per-head norm, RoPE and causal GQA attention index the heads in
            // place, so nothing is transposed, expanded or copied.
            let q = fused::rope(&self.q_norm.forward_groups(&self.q.forward(x)?)?, cos, sin, hd)?;
            let k = fused::rope(&self.k_norm.forward_groups(&self.k.forward(x)?)?, cos, sin, hd)?;
            let y = fused::attention(&q, &k, &self.v.forward(x)?, self.n_head, self.n_kv, true)?;
            return self.o.forward(&y);
        }
        // 1. Projections (B, L, H·Dh) → (B, L, H, Dh), per-head RMSNorm on q, k.
        let q = self.q_norm.forward(&self.q.forward(x)?.reshape((b, l, self.n_head, hd))?)?;
        let k = self.k_norm.forward(&self.k.forward(x)?.reshape((b, l, self.n_kv, hd))?)?;
        let v = self.v.forward(x)?.reshape((b, l, self.n_kv, hd))?;
        // 2. (B, L, H, Dh) → (B, H, L, Dh), RoPE on q and k.
        let q = apply_rope(&q.transpose(1, 2)?.contiguous()?, cos, sin)?;
        let k = apply_rope(&k.transpose(1, 2)?.contiguous()?, cos, sin)?;
        let v = v.transpose(1, 2)?.contiguous()?;
        // 3. GQA: query head h reads kv head h / rep (ggml's broadcast order).
        let rep = self.n_head / self.n_kv;
        let (k, v) = if rep == 1 {
            (k, v)
        } else {
            let expand =
                |t: &Tensor| t.unsqueeze(2)?.broadcast_as((b, self.n_kv, rep, l, hd))?.reshape((b, self.n_head, l, hd));
            (expand(&k)?, expand(&v)?)
        };
        // 4. Causal attention, (B, H, L, Dh) → (B, L, H·Dh) → output projection.
        let y = attention(&q, &k, &v, Some(mask))?;
        let y = y.transpose(1, 2)?.reshape((b, l, self.n_head * hd))?;
        self.o.forward(&y)
    }
}

/// SwiGLU MLP: `down(silu(gate(x)) · up(x))`.
#[derive(Debug, Clone)]
pub struct Mlp {
    gate: Linear,
    up: Linear,
    down: Linear,
}

impl Mlp {
    /// Loads `ffn_gate`, `ffn_up`, `ffn_down` under `vb`.
    pub fn new(cfg: &TextConfig, vb: VarBuilder) -> Result<Self> {
        let (d, f) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            gate: Linear::new(d, f, false, vb.pp("ffn_gate"))?,
            up: Linear::new(d, f, false, vb.pp("ffn_up"))?,
            down: Linear::new(f, d, false, vb.pp("ffn_down"))?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if super::ops::fused() && x.dtype() == DType::F32 {
            return self.down.forward(&fused::swiglu(&self.gate.forward(x)?, &self.up.forward(x)?)?);
        }
        self.down.forward(&silu(&self.gate.forward(x)?)?.mul(&self.up.forward(x)?)?)
    }
}

/// One pre-norm decoder block.
#[derive(Debug, Clone)]
pub struct Block {
    attn_norm: RmsNorm,
    attn: Attention,
    ffn_norm: RmsNorm,
    mlp: Mlp,
}

impl Block {
    /// Loads block `vb` (`blk.N`).
    pub fn new(cfg: &TextConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            attn_norm: RmsNorm::new(cfg.hidden_size, cfg.rms_norm_eps, vb.pp("attn_norm"))?,
            attn: Attention::new(cfg, vb.clone())?,
            ffn_norm: RmsNorm::new(cfg.hidden_size, cfg.rms_norm_eps, vb.pp("ffn_norm"))?,
            mlp: Mlp::new(cfg, vb)?,
        })
    }

    fn forward(&self, x: &Tensor, cos: &Tensor, sin: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let h = (x + self.attn.forward(&self.attn_norm.forward(x)?, cos, sin, mask)?)?;
        &h + self.mlp.forward(&self.ffn_norm.forward(&h)?)?
    }
}

/// The whole decoder.
#[derive(Debug, Clone)]
pub struct Qwen3 {
    token_embd: Tensor,
    blocks: Vec<Block>,
    output_norm: RmsNorm,
    rope: Rope,
}

impl Qwen3 {
    /// Builds the decoder for a vocabulary of `vocab` tokens from the root `vb`.
    pub fn new(cfg: &TextConfig, vocab: usize, vb: VarBuilder) -> Result<Self> {
        let token_embd = vb.pp("token_embd").get_with_hints((vocab, cfg.hidden_size), "weight", Init::Const(0.0))?;
        let blocks = (0..cfg.num_layers).map(|i| Block::new(cfg, vb.pp("blk").pp(i))).collect::<Result<_>>()?;
        Ok(Self {
            token_embd,
            blocks,
            output_norm: RmsNorm::new(cfg.hidden_size, cfg.rms_norm_eps, vb.pp("output_norm"))?,
            rope: Rope::new(cfg.head_dim, cfg.rope_theta),
        })
    }

    /// Token embeddings: `(B, L)` u32 ids → `(B, L, D)`.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        let (b, l) = ids.dims2()?;
        let d = self.token_embd.dim(1)?;
        self.token_embd.index_select(&ids.flatten_all()?, 0)?.reshape((b, l, d))
    }

    /// Runs the blocks on input embeddings `(B, L, D)` at positions `0..L` with a
    /// causal mask; returns the final-normed hidden states `(B, L, D)`.
    pub fn forward_embeds(&self, x: &Tensor) -> Result<Tensor> {
        let l = x.dim(1)?;
        let (cos, sin) = self.rope.tables(l, x.device())?;
        let mask = causal_mask(l, x.device())?;
        let mut h = x.clone();
        for blk in &self.blocks {
            h = blk.forward(&h, &cos, &sin, &mask)?;
        }
        self.output_norm.forward(&h)
    }

    /// Logits `(…, V)` of hidden states `(…, D)` (output tied to `token_embd`).
    pub fn logits(&self, h: &Tensor) -> Result<Tensor> {
        let dims = h.dims().to_vec();
        let d = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let y = h.reshape((rows, d))?.matmul(&self.token_embd.t()?)?;
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = y.dim(D::Minus1)?;
        y.reshape(out)
    }

    /// The embedding width.
    pub fn hidden_size(&self) -> Result<usize> {
        self.token_embd.dim(1)
    }

    /// The dtype of the weights.
    pub fn dtype(&self) -> DType {
        self.token_embd.dtype()
    }
}
