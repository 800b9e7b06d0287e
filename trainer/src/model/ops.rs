//! Differentiable building blocks shared by the text and vision towers.
//!
//! candle's fused `rms_norm`, `layer_norm`, `softmax_last_dim`, `rope` and `sdpa`
//! have no backward pass and would silently cut gradients, so every op here is
//! written from elementwise/matmul pieces that do.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

/// `x · rsqrt(mean(x²) + eps) · w` over the last dimension.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    /// Loads `{vb}.weight` of size `dim`.
    pub fn new(dim: usize, eps: f32, vb: VarBuilder) -> Result<Self> {
        Ok(Self { weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?, eps: eps as f64 })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
        let inv = (ms + self.eps)?.sqrt()?.recip()?;
        x.broadcast_mul(&inv)?.broadcast_mul(&self.weight)
    }
}

/// `(x − mean) / sqrt(var + eps) · w + b` over the last dimension.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Loads `{vb}.weight` and `{vb}.bias` of size `dim`.
    pub fn new(dim: usize, eps: f32, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
            eps: eps as f64,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let inv = (var + self.eps)?.sqrt()?.recip()?;
        xc.broadcast_mul(&inv)?.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// A dense layer `x Wᵀ (+ b)` with `W` stored `[out, in]` (GGUF `ne = [in, out]`).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// Loads `{vb}.weight` `[out, in]` and, when `bias`, `{vb}.bias` `[out]`.
    pub fn new(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", Init::Const(0.0))?;
        let bias = if bias { Some(vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?) } else { None };
        Ok(Self { weight, bias })
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // (…, in) x (in, out): flatten the leading dims so one GEMM runs.
        let dims = x.dims().to_vec();
        let in_dim = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let y = x.reshape((rows, in_dim))?.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = y.dim(1)?;
        y.reshape(out)
    }
}

/// Softmax over the last dimension from differentiable pieces.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::softmax(x, D::Minus1)
}

/// GELU, tanh form (what llama.cpp's `ggml_gelu` computes).
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    x.gelu()
}

/// SiLU `x·σ(x)` from differentiable pieces.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    let s = (x.neg()?.exp()? + 1.0)?.recip()?;
    x.mul(&s)
}

/// Scaled dot-product attention on `(B, H, L, Dh)` tensors with an optional
/// additive mask broadcast to `(B, H, L, L)`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let dh = q.dim(D::Minus1)?;
    let scores = (q.matmul(&k.t()?)? * (1.0 / (dh as f64).sqrt()))?;
    let scores = match mask {
        Some(m) => scores.broadcast_add(m)?,
        None => scores,
    };
    softmax_last(&scores)?.matmul(v)
}

/// The causal mask `(L, L)`: 0 on and below the diagonal, −∞ above.
pub fn causal_mask(len: usize, dev: &Device) -> Result<Tensor> {
    let m: Vec<f32> =
        (0..len).flat_map(|i| (0..len).map(move |j| if j > i { f32::NEG_INFINITY } else { 0.0 })).collect();
    Tensor::from_vec(m, (len, len), dev)?.to_dtype(DType::F32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    #[test]
    fn norms_match_closed_form() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let x = Tensor::new(&[[1f32, 2., 3., 4.]], &dev).unwrap();
        let r = RmsNorm::new(4, 0.0, vb.pp("r")).unwrap().forward(&x).unwrap().to_vec2::<f32>().unwrap();
        let rms = (30f32 / 4.0).sqrt();
        for (a, b) in r[0].iter().zip([1f32, 2., 3., 4.]) {
            assert!((a - b / rms).abs() < 1e-6);
        }
        let l = LayerNorm::new(4, 0.0, vb.pp("l")).unwrap().forward(&x).unwrap().to_vec2::<f32>().unwrap();
        let sd = 1.25f32.sqrt();
        for (a, b) in l[0].iter().zip([-1.5f32, -0.5, 0.5, 1.5]) {
            assert!((a - b / sd).abs() < 1e-6);
        }
        let s = silu(&x).unwrap().to_vec2::<f32>().unwrap();
        assert!((s[0][0] - 1.0 / (1.0 + (-1f32).exp())).abs() < 1e-6);
    }
}
