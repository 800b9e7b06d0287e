//! Differentiable building blocks shared by the text and vision towers.
//!
//! candle's fused `rms_norm`, `layer_norm`, `softmax_last_dim`, `rope` and `sdpa`
//! have no backward pass and would silently cut gradients, so every op here is
//! written from elementwise/matmul pieces that do.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Device, Layout, Module, Result, Shape, Tensor, D};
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

    /// Normalises every run of `dim` elements of `x` (e.g. each head of a
    /// `(B, L, H·Dh)` projection): one fused op, no reshape.
    pub fn forward_groups(&self, x: &Tensor) -> Result<Tensor> {
        if fused() && x.dtype() == DType::F32 {
            return super::fused::rms_norm(x, &self.weight, self.eps as f32);
        }
        let dims = x.dims().to_vec();
        let k = self.weight.elem_count();
        let last = dims.last().copied().unwrap_or(0);
        if k == 0 || last % k != 0 {
            candle_core::bail!("rms norm of {k} over a last dimension of {last}");
        }
        let mut split = dims.clone();
        split.pop();
        split.extend([last / k, k]);
        self.forward(&x.reshape(split)?)?.reshape(dims)
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if fused() && x.dtype() == DType::F32 {
            return super::fused::rms_norm(x, &self.weight, self.eps as f32);
        }
        let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
        let inv = (ms + self.eps)?.sqrt()?.recip()?;
        mul_rows(&x.broadcast_mul(&inv)?, &self.weight)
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
        if fused() && x.dtype() == DType::F32 {
            return super::fused::layer_norm(x, &self.weight, &self.bias, self.eps as f32);
        }
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let inv = (var + self.eps)?.sqrt()?.recip()?;
        add_rows(&mul_rows(&xc.broadcast_mul(&inv)?, &self.weight)?, &self.bias)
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
        if fused() && x.dtype() == DType::F32 {
            return super::fused::dense(x, &self.weight, self.bias.as_ref());
        }
        // (…, in) x (in, out): flatten the leading dims so one GEMM runs.
        let dims = x.dims().to_vec();
        let in_dim = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let y = x.reshape((rows, in_dim))?.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => add_rows(&y, b)?,
            None => y,
        };
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = y.dim(1)?;
        y.reshape(out)
    }
}

/// `x ⊙ w` (`mul`) or `x + w` (add) where `w` is broadcast over the leading
/// dimensions of `x` (its shape is a suffix of `x`'s): norm weights, biases,
/// position embeddings.
///
/// Why not `broadcast_mul`/`broadcast_add`: candle's backward of a broadcast sums
/// the gradient over the leading dimensions with its generic strided reduction,
/// which profiling showed as ~10 % of a training step. Here the gradient of `w`
/// is `1ᵀ · G` (or `1ᵀ · (G ⊙ X)`), one GEMM over the `(rows, k)` view.
#[derive(Debug, Clone, Copy)]
struct RowBroadcast {
    mul: bool,
}

impl CustomOp2 for RowBroadcast {
    fn name(&self) -> &'static str {
        if self.mul {
            "row-broadcast-mul"
        } else {
            "row-broadcast-add"
        }
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), CpuStorage::F32(w)) = (s1, s2) else {
            candle_core::bail!("{}: f32 tensors expected", self.name());
        };
        let (Some((x0, x1)), Some((w0, w1))) = (l1.contiguous_offsets(), l2.contiguous_offsets()) else {
            candle_core::bail!("{}: contiguous tensors expected", self.name());
        };
        let (x, w) = (&x[x0..x1], &w[w0..w1]);
        let k = w.len();
        if k == 0 || !x.len().is_multiple_of(k) {
            candle_core::bail!("{}: {} elements do not tile by {k}", self.name(), x.len());
        }
        let mut out = vec![0f32; x.len()];
        for (o, xr) in out.chunks_exact_mut(k).zip(x.chunks_exact(k)) {
            if self.mul {
                for ((o, &a), &b) in o.iter_mut().zip(xr).zip(w) {
                    *o = a * b;
                }
            } else {
                for ((o, &a), &b) in o.iter_mut().zip(xr).zip(w) {
                    *o = a + b;
                }
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let k = w.elem_count();
        let rows = g.elem_count() / k;
        let ones = Tensor::ones((1, rows), g.dtype(), g.device())?;
        let g2 = g.reshape((rows, k))?;
        if self.mul {
            let (x, w) = (x.detach(), w.detach());
            let gx = g.broadcast_mul(&w)?;
            let gw = ones.matmul(&(g2 * x.reshape((rows, k))?)?)?.reshape(w.shape())?;
            Ok((Some(gx), Some(gw)))
        } else {
            let gw = ones.matmul(&g2)?.reshape(w.shape())?;
            Ok((Some(g.clone()), Some(gw)))
        }
    }
}

fn row_broadcast(x: &Tensor, w: &Tensor, mul: bool) -> Result<Tensor> {
    let (xd, wd) = (x.dims(), w.dims());
    if !fused()
        || wd.len() > xd.len()
        || xd[xd.len() - wd.len()..] != *wd
        || x.dtype() != DType::F32
        || w.dtype() != DType::F32
    {
        // Anything else keeps candle's general broadcast.
        return if mul { x.broadcast_mul(w) } else { x.broadcast_add(w) };
    }
    x.contiguous()?.apply_op2(&w.contiguous()?, RowBroadcast { mul })
}

/// `x ⊙ w` with `w` broadcast over the leading dimensions (differentiable).
pub fn mul_rows(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    row_broadcast(x, w, true)
}

/// `x + w` with `w` broadcast over the leading dimensions (differentiable).
pub fn add_rows(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    row_broadcast(x, w, false)
}

static FUSED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Chooses between the fused ops of this module (default) and the plain
/// candle/candle-nn compositions they replace, for before/after benchmarks
/// (`aerodpo-train step-bench --unfused`). Both give the same values and gradients.
pub fn set_fused(on: bool) {
    FUSED.store(on, std::sync::atomic::Ordering::Relaxed);
}

pub(crate) fn fused() -> bool {
    FUSED.load(std::sync::atomic::Ordering::Relaxed)
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("{op}: f32 tensor expected") };
    let Some((a, b)) = l.contiguous_offsets() else { candle_core::bail!("{op}: contiguous tensor expected") };
    Ok(&v[a..b])
}

/// Softmax over the last dimension as one fused op with a fused backward
/// (`dx = s ⊙ (g − Σ g ⊙ s)`): candle-nn's differentiable softmax is six
/// elementwise/reduction ops forward and about twice that backward over the
/// `(B, H, L, L)` scores, the largest activations of the model.
#[derive(Debug, Clone, Copy)]
struct SoftmaxLast;

impl CustomOp1 for SoftmaxLast {
    fn name(&self) -> &'static str {
        "softmax-last"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, self.name())?;
        let k = l.dims().last().copied().unwrap_or(1).max(1);
        let mut out = vec![0f32; x.len()];
        for (o, xr) in out.chunks_exact_mut(k).zip(x.chunks_exact(k)) {
            let m = xr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0f32;
            for (o, &v) in o.iter_mut().zip(xr) {
                *o = (v - m).exp();
                sum += *o;
            }
            let inv = 1.0 / sum;
            for o in o.iter_mut() {
                *o *= inv;
            }
        }
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op2_no_bwd(&res.detach().contiguous()?, &SoftmaxBwd)?))
    }
}

/// The backward of [`SoftmaxLast`]: `(g, s) ↦ s ⊙ (g − Σ_last g ⊙ s)`.
#[derive(Debug, Clone, Copy)]
struct SoftmaxBwd;

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "softmax-last-bwd"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = contiguous_f32(s1, l1, self.name())?;
        let sm = contiguous_f32(s2, l2, self.name())?;
        if g.len() != sm.len() {
            candle_core::bail!("{}: shapes differ", self.name());
        }
        let k = l1.dims().last().copied().unwrap_or(1).max(1);
        let mut out = vec![0f32; g.len()];
        for ((o, gr), sr) in out.chunks_exact_mut(k).zip(g.chunks_exact(k)).zip(sm.chunks_exact(k)) {
            let dot: f32 = gr.iter().zip(sr).map(|(a, b)| a * b).sum();
            for ((o, &a), &b) in o.iter_mut().zip(gr).zip(sr) {
                *o = b * (a - dot);
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Softmax over the last dimension (differentiable, fused on f32).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 || !fused() {
        return candle_nn::ops::softmax(x, D::Minus1);
    }
    x.contiguous()?.apply_op1(SoftmaxLast)
}

/// GELU, tanh form (what llama.cpp's `ggml_gelu` computes).
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if fused() && x.dtype() == DType::F32 {
        return x.contiguous()?.apply_op1(GeluTanh);
    }
    x.gelu()
}

const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const GELU_C: f32 = 0.044_715;

/// Tanh-GELU with a closed-form backward: candle's backward of `gelu` composes
/// `powf`, `tanh` and several maps (~12 % of a training step in the profile).
#[derive(Debug, Clone, Copy)]
struct GeluTanh;

impl CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "gelu-tanh"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, self.name())?;
        let out: Vec<f32> = x
            .iter()
            .map(|&v| 0.5 * v * (1.0 + super::fused::tanh(SQRT_2_OVER_PI * v * (1.0 + GELU_C * v * v))))
            .collect();
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op2_no_bwd(&arg.detach().contiguous()?, &GeluTanhBwd)?))
    }
}

/// The backward of [`GeluTanh`]: `(g, x) ↦ g · gelu'(x)`.
#[derive(Debug, Clone, Copy)]
struct GeluTanhBwd;

impl CustomOp2 for GeluTanhBwd {
    fn name(&self) -> &'static str {
        "gelu-tanh-bwd"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = contiguous_f32(s1, l1, self.name())?;
        let x = contiguous_f32(s2, l2, self.name())?;
        if g.len() != x.len() {
            candle_core::bail!("{}: shapes differ", self.name());
        }
        let out: Vec<f32> = g
            .iter()
            .zip(x)
            .map(|(&g, &v)| {
                let t = super::fused::tanh(SQRT_2_OVER_PI * v * (1.0 + GELU_C * v * v));
                let d = 0.5 * (1.0 + t) + 0.5 * v * (1.0 - t * t) * SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_C * v * v);
                g * d
            })
            .collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// SiLU `x·σ(x)` from differentiable pieces.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    if fused() {
        // candle's own silu has a backward (sigmoid-based) since 0.9.
        return x.silu();
    }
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
    use candle_core::Var;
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
        // Fused norms equal the compositions, values and gradients.
        let nx = Var::from_tensor(&Tensor::new(&[[1f32, -2., 3., 0.5], [0.5, 4., -1., 2.]], &dev).unwrap()).unwrap();
        let nw = Tensor::new(&[[1f32, 2., 3., 0.], [-4., 5., 6., 1.]], &dev).unwrap();
        let rn = RmsNorm::new(4, 1e-6, vb.pp("r2")).unwrap();
        let ln = LayerNorm::new(4, 1e-6, vb.pp("l2")).unwrap();
        for which in 0..2 {
            let run = |on: bool| {
                set_fused(on);
                let y = if which == 0 { rn.forward(nx.as_tensor()) } else { ln.forward(nx.as_tensor()) }.unwrap();
                let g = (&y * &nw).unwrap().sum_all().unwrap().backward().unwrap();
                set_fused(true);
                let gx = g.get(nx.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                (y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), gx)
            };
            let (a, b) = (run(true), run(false));
            assert!(a.0.iter().zip(&b.0).all(|(p, q)| (p - q).abs() < 1e-5), "norm {which}");
            assert!(a.1.iter().zip(&b.1).all(|(p, q)| (p - q).abs() < 1e-4), "norm {which}: {:?} {:?}", a.1, b.1);
        }
        // The fused GELU equals candle's, values and gradients.
        let gx = Var::from_tensor(&Tensor::new(&[[-3f32, -0.5, 0.0, 0.7], [1.5, 4., -1., 2.]], &dev).unwrap()).unwrap();
        let run = |on: bool| {
            set_fused(on);
            let y = gelu_tanh(gx.as_tensor()).unwrap();
            let g = (&y * &nw).unwrap().sum_all().unwrap().backward().unwrap();
            set_fused(true);
            let d = g.get(gx.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            (y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), d)
        };
        let (a, b) = (run(true), run(false));
        assert!(a.0.iter().zip(&b.0).all(|(p, q)| (p - q).abs() < 1e-5), "{:?} {:?}", a.0, b.0);
        assert!(a.1.iter().zip(&b.1).all(|(p, q)| (p - q).abs() < 1e-4), "{:?} {:?}", a.1, b.1);
        // The fused softmax equals candle-nn's, values and gradients.
        let sx = Var::from_tensor(&Tensor::new(&[[1f32, -2., 3.], [0.5, 4., -1.]], &dev).unwrap()).unwrap();
        let wts = Tensor::new(&[[1f32, 2., 3.], [-4., 5., 6.]], &dev).unwrap();
        let a = softmax_last(sx.as_tensor()).unwrap();
        let b = candle_nn::ops::softmax(sx.as_tensor(), D::Minus1).unwrap();
        let (va, vb) = (a.to_vec2::<f32>().unwrap(), b.to_vec2::<f32>().unwrap());
        assert!(va.iter().flatten().zip(vb.iter().flatten()).all(|(p, q)| (p - q).abs() < 1e-6));
        let ga = (a * &wts).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (b * &wts).unwrap().sum_all().unwrap().backward().unwrap();
        let ga = ga.get(sx.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let gb = gb.get(sx.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(ga.iter().zip(&gb).all(|(p, q)| (p - q).abs() < 1e-5), "{ga:?} {gb:?}");
        // The row-broadcast ops give candle's own broadcast results and gradients.
        let xs = Var::from_tensor(&Tensor::new(&[[1f32, -2., 3.], [0.5, 4., -1.]], &dev).unwrap()).unwrap();
        let ws = Var::from_tensor(&Tensor::new(&[2f32, 3., -1.], &dev).unwrap()).unwrap();
        let c = Tensor::new(&[[1f32, 2., 3.], [4., 5., 6.]], &dev).unwrap();
        for mul in [true, false] {
            let f = |a: &Tensor, b: &Tensor| if mul { mul_rows(a, b) } else { add_rows(a, b) };
            let g = |a: &Tensor, b: &Tensor| if mul { a.broadcast_mul(b) } else { a.broadcast_add(b) };
            let ours = f(xs.as_tensor(), ws.as_tensor()).unwrap();
            let theirs = g(xs.as_tensor(), ws.as_tensor()).unwrap();
            assert_eq!(ours.to_vec2::<f32>().unwrap(), theirs.to_vec2::<f32>().unwrap());
            let ga = (ours * &c).unwrap().sum_all().unwrap().backward().unwrap();
            let gb = (theirs * &c).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&xs, &ws] {
                let a = ga.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let b = gb.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert_eq!(a, b, "mul {mul}");
            }
        }
        assert!((s[0][0] - 1.0 / (1.0 + (-1f32).exp())).abs() < 1e-6);
    }
}
