//! Whole-layer training ops, each one node of candle's graph with a hand-written
//! backward over contiguous buffers.
//!
//! Why: candle's backward accumulates every gradient of every node as
//! `zeros_like` + `add` (two allocations and two passes over the data), so a
//! layer written as a chain of small ops (reshape, transpose, contiguous copy,
//! broadcast, mask add, scale, …) pays for each link. These ops replace the
//! chains of a dense layer, a norm with its weights, RoPE, SwiGLU and
//! attention by one node each and call the GEMM directly with strides, so no
//! layout copy is ever made. Values and gradients equal the plain compositions
//! in [`super::ops`] (unit tests below).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use std::sync::Mutex;

/// A row-major view `(rows, cols)` with element `(i, j)` at `i·rs + j·cs`.
#[derive(Debug, Clone, Copy)]
struct View {
    rs: usize,
    cs: usize,
}

/// `c = beta·(a·b) (+ c when acc)`; `a` is `m×k`, `b` is `k×n`, `c` is `m×n`
/// with row stride `c_rs` (column stride 1). Bounds are checked here so the
/// unsafe GEMM call cannot read or write outside the slices.
#[allow(clippy::too_many_arguments)]
fn sgemm(
    (m, n, k): (usize, usize, usize),
    a: &[f32],
    av: View,
    b: &[f32],
    bv: View,
    c: &mut [f32],
    c_rs: usize,
    beta: f32,
    acc: bool,
) -> Result<()> {
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !acc {
            for i in 0..m {
                c[i * c_rs..i * c_rs + n].fill(0.0);
            }
        }
        return Ok(());
    }
    let last = |v: View, r: usize, q: usize| (r - 1) * v.rs + (q - 1) * v.cs;
    if last(av, m, k) >= a.len() || last(bv, k, n) >= b.len() || (m - 1) * c_rs + n > c.len() || c_rs < n {
        candle_core::bail!("sgemm: a {m}×{k} · b {k}×{n} does not fit the buffers");
    }
    let threads = candle_core::utils::get_num_threads();
    let par = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: the last element each matrix touches is inside its slice (checked
    // above), strides are non-negative, and `c` does not alias `a` or `b` (it is
    // a distinct `&mut`).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            c_rs as isize,
            acc,
            a.as_ptr(),
            av.cs as isize,
            av.rs as isize,
            b.as_ptr(),
            bv.cs as isize,
            bv.rs as isize,
            1.0,
            beta,
            false,
            false,
            false,
            par,
        );
    }
    Ok(())
}

/// The contiguous f32 data of an op input.
fn data<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("{op}: f32 tensor expected") };
    let Some((a, b)) = l.contiguous_offsets() else { candle_core::bail!("{op}: contiguous tensor expected") };
    Ok(&v[a..b])
}

/// Runs `f` on the f32 data of `t` (made contiguous first).
fn with_data<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    let Storage::Cpu(s) = &*s else { candle_core::bail!("fused ops run on the CPU") };
    f(data(s, l, "fused op")?)
}

/// Runs `f` on the f32 data of two tensors.
fn with_data2<R>(a: &Tensor, b: &Tensor, f: impl FnOnce(&[f32], &[f32]) -> Result<R>) -> Result<R> {
    with_data(a, |x| with_data(b, |y| f(x, y)))
}

fn tensor(v: Vec<f32>, like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, like.shape(), like.device())
}

/// `rows = len / k` after checking that `len` tiles by `k`.
fn rows_of(len: usize, k: usize, op: &str) -> Result<usize> {
    if k == 0 || !len.is_multiple_of(k) {
        candle_core::bail!("{op}: {len} elements do not tile rows of {k}");
    }
    Ok(len / k)
}

// ---------------------------------------------------------------------------
// Elementwise maths.

/// `eˣ` to ~2 ulp without a libm call, so loops over slices vectorise: `x = n·ln2 + r`
/// with `|r| ≤ ln2/2`, a degree-6 polynomial for `eʳ`, `2ⁿ` through the exponent bits.
/// Inputs are clamped to the finite f32 range (`exp(−∞)` gives ~1e-38, not 0);
/// NaN stays NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.3, 88.7);
    // Round to nearest with the 1.5·2²³ trick: `t`'s low mantissa bits hold `n`
    // (no libm `round`, no float→int cast; integer ops wrap so nothing branches).
    let t = x * LOG2E + 12_582_912.0;
    let n = t - 12_582_912.0;
    let ni = (t.to_bits() as i32).wrapping_sub(0x4B40_0000);
    let r = x - n * LN2_HI - n * LN2_LO;
    let p =
        1.0 + r * (1.0 + r * (0.5 + r * (0.166_666_67 + r * (0.041_666_668 + r * (0.008_333_452 + r * 0.001_388_89)))));
    // 2ⁿ for n ∈ [−126, 128]: n = 128 is reached only at the clamp; split it in two.
    let half = ni >> 1;
    let s1 = f32::from_bits((half.wrapping_add(127) as u32) << 23);
    let s2 = f32::from_bits((ni.wrapping_sub(half).wrapping_add(127) as u32) << 23);
    p * s1 * s2
}

/// `tanh x = 1 − 2/(e^{2x} + 1)` on [`exp`]: absolute error ~1e-7, saturates to ±1.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
}

/// The logistic `σ(x) = 1/(1 + e^{−x})` on [`exp`].
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// Lanes of the reductions below: independent partial sums let the compiler
/// vectorise them (a single f32 accumulator forces one add at a time).
const LANES: usize = 16;

/// `Σ f(a, b)` over two slices of one length in [`LANES`] partial sums
/// (iterators, not indices: no bounds or overflow checks in the loop).
#[inline(always)]
fn lane_sum2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    let b = &b[..a.len()];
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for ((s, &x), &y) in acc.iter_mut().zip(x).zip(y) {
            *s += f(x, y);
        }
    }
    ra.iter().zip(rb).fold(acc.iter().sum::<f32>(), |s, (&x, &y)| s + f(x, y))
}

/// `Σ x`.
#[inline(always)]
fn sum(x: &[f32]) -> f32 {
    lane_sum2(x, x, |a, _| a)
}

/// `Σ a ⊙ b` (`b` at least as long as `a`).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    lane_sum2(a, b, |x, y| x * y)
}

/// `max x` (−∞ when empty).
#[inline(always)]
fn max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = a.max(v);
        }
    }
    it.remainder().iter().chain(&acc).copied().fold(f32::NEG_INFINITY, f32::max)
}

// ---------------------------------------------------------------------------
// Dense layer.

/// `y = x Wᵀ (+ b)` over the last dimension of `x` (any leading dims), `W`
/// `[out, in]`. Backward: `dx = G W`, `dW = Gᵀ X`, `db = 1ᵀ G`, three GEMMs
/// or sums over the flat `(rows, ·)` views.
#[derive(Debug, Clone, Copy)]
struct Dense;

impl Dense {
    fn fwd(x: &[f32], xl: &Layout, w: &[f32], wl: &Layout, b: Option<&[f32]>) -> Result<(CpuStorage, Shape)> {
        let (out, inn) = wl.shape().dims2()?;
        if xl.dims().last() != Some(&inn) {
            candle_core::bail!("dense: input {:?} for a weight [{out}, {inn}]", xl.dims());
        }
        let rows = rows_of(x.len(), inn, "dense")?;
        let mut y = vec![0f32; rows * out];
        if let Some(b) = b {
            if b.len() != out {
                candle_core::bail!("dense: bias of {} for {out} outputs", b.len());
            }
            for r in y.chunks_exact_mut(out) {
                r.copy_from_slice(b);
            }
        }
        // Wᵀ as a (in, out) view of the (out, in) buffer.
        sgemm((rows, out, inn), x, View { rs: inn, cs: 1 }, w, View { rs: 1, cs: inn }, &mut y, out, 1.0, b.is_some())?;
        let mut dims = xl.dims().to_vec();
        if let Some(d) = dims.last_mut() {
            *d = out;
        }
        Ok((CpuStorage::F32(y), Shape::from(dims)))
    }

    fn bwd(x: &Tensor, w: &Tensor, g: &Tensor, bias: bool) -> Result<(Option<Tensor>, Tensor, Option<Tensor>)> {
        let (out, inn) = w.dims2()?;
        // No input gradient for an input outside the graph (the image patches).
        let need_gx = x.track_op();
        let (gx, gw, gb) = with_data2(g, x, |g, xd| {
            with_data(w, |wd| {
                let rows = rows_of(g.len(), out, "dense-bwd")?;
                let mut gx = vec![0f32; if need_gx { rows * inn } else { 0 }];
                if need_gx {
                    // W read through a transposed copy: the gemm crate is markedly faster
                    // when both operands run contiguously along the summed index (W is small).
                    let mut wt = vec![0f32; out * inn];
                    for (o, wr) in wd.chunks_exact(inn).enumerate() {
                        for (i, &v) in wr.iter().enumerate() {
                            wt[i * out + o] = v;
                        }
                    }
                    let (gv, wv) = (View { rs: out, cs: 1 }, View { rs: 1, cs: out });
                    sgemm((rows, inn, out), g, gv, &wt, wv, &mut gx, inn, 1.0, false)?;
                }
                let mut gw = vec![0f32; out * inn];
                sgemm(
                    (out, inn, rows),
                    g,
                    View { rs: 1, cs: out },
                    xd,
                    View { rs: inn, cs: 1 },
                    &mut gw,
                    inn,
                    1.0,
                    false,
                )?;
                let gb = bias.then(|| {
                    let mut s = vec![0f32; out];
                    for r in g.chunks_exact(out) {
                        for (s, &v) in s.iter_mut().zip(r) {
                            *s += v;
                        }
                    }
                    s
                });
                Ok((gx, gw, gb))
            })
        })?;
        let gb = match gb {
            Some(v) => Some(Tensor::from_vec(v, out, g.device())?),
            None => None,
        };
        let gx = if need_gx { Some(tensor(gx, x)?) } else { None };
        Ok((gx, tensor(gw, w)?, gb))
    }
}

impl CustomOp2 for Dense {
    fn name(&self) -> &'static str {
        "dense"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        Dense::fwd(data(s1, l1, "dense")?, l1, data(s2, l2, "dense")?, l2, None)
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, _) = Dense::bwd(x, w, g, false)?;
        Ok((gx, Some(gw)))
    }
}

/// [`Dense`] with a bias.
#[derive(Debug, Clone, Copy)]
struct DenseBias;

impl CustomOp3 for DenseBias {
    fn name(&self) -> &'static str {
        "dense-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        Dense::fwd(data(s1, l1, "dense")?, l1, data(s2, l2, "dense")?, l2, Some(data(s3, l3, "dense")?))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, gb) = Dense::bwd(x, w, g, true)?;
        Ok((gx, Some(gw), gb))
    }
}

/// `x Wᵀ (+ b)` over the last dimension of `x` as one graph node.
pub fn dense(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, DenseBias),
        None => x.apply_op2(&w, Dense),
    }
}

// ---------------------------------------------------------------------------
// Normalisation with its affine weights.

/// `(mean, r)` of one row: `r = 1/√(var + ε)` about the mean (`center`) or 0.
fn stats(x: &[f32], eps: f32, center: bool) -> (f32, f32) {
    let n = x.len() as f32;
    let mu = if center { sum(x) / n } else { 0.0 };
    let var = lane_sum2(x, x, |v, _| (v - mu) * (v - mu)) / n;
    (mu, 1.0 / (var + eps).sqrt())
}

/// RMSNorm (`center = false`: `x̂ = x·r`, `y = x̂ ⊙ w`) or LayerNorm
/// (`center`: `x̂ = (x − μ)·r`, `y = x̂ ⊙ w + b`) over rows of `w.len()`
/// elements. The rows may be shorter than the last dimension (per-head norms
/// on `(B, L, H·Dh)`). Backward with `gw = g ⊙ w`:
/// `dx = r·(gw − x̂·mean(gw ⊙ x̂))` (− `r·mean(gw)` when centred),
/// `dw = Σ_rows g ⊙ x̂`, `db = Σ_rows g`.
#[derive(Debug, Clone, Copy)]
struct Norm {
    eps: f32,
    center: bool,
}

impl Norm {
    fn fwd(&self, x: &[f32], xl: &Layout, w: &[f32], b: Option<&[f32]>) -> Result<(CpuStorage, Shape)> {
        let k = w.len();
        if k == 0 || xl.dims().last().is_none_or(|d| !d.is_multiple_of(k)) {
            candle_core::bail!("norm: rows of {k} do not tile the last dimension of {:?}", xl.dims());
        }
        if b.is_some_and(|b| b.len() != k) {
            candle_core::bail!("norm: weight and bias lengths differ");
        }
        let mut y = vec![0f32; x.len()];
        for (o, xr) in y.chunks_exact_mut(k).zip(x.chunks_exact(k)) {
            let (mu, r) = stats(xr, self.eps, self.center);
            for ((o, &v), &w) in o.iter_mut().zip(xr).zip(w) {
                *o = (v - mu) * r * w;
            }
            if let Some(b) = b {
                for (o, &b) in o.iter_mut().zip(b) {
                    *o += b;
                }
            }
        }
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, g: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (gx, gw, gb) = with_data2(x, w, |x, w| {
            with_data(g, |g| {
                let k = w.len();
                rows_of(x.len(), k, "norm-bwd")?;
                let n = k as f32;
                let mut gx = vec![0f32; x.len()];
                let mut gw = vec![0f32; k];
                let mut gb = vec![0f32; k];
                let mut xh = vec![0f32; k];
                let mut gwx = vec![0f32; k];
                for ((o, gr), xr) in gx.chunks_exact_mut(k).zip(g.chunks_exact(k)).zip(x.chunks_exact(k)) {
                    let (mu, r) = stats(xr, self.eps, self.center);
                    for (((h, &v), &a), (dw, db)) in xh.iter_mut().zip(xr).zip(gr).zip(gw.iter_mut().zip(gb.iter_mut()))
                    {
                        *h = (v - mu) * r;
                        *dw += a * *h;
                        *db += a;
                    }
                    let gm = if self.center { dot(gr, w) / n } else { 0.0 };
                    for ((t, &a), &w) in gwx.iter_mut().zip(gr).zip(w) {
                        *t = a * w;
                    }
                    let gxm = dot(&gwx, &xh) / n;
                    for (((o, &a), &w), &h) in o.iter_mut().zip(gr).zip(w).zip(&xh) {
                        *o = r * (a * w - gm - h * gxm);
                    }
                }
                Ok((gx, gw, gb))
            })
        })?;
        Ok((tensor(gx, x)?, tensor(gw, w)?, tensor(gb, w)?))
    }
}

impl CustomOp2 for Norm {
    fn name(&self) -> &'static str {
        "rms-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        self.fwd(data(s1, l1, "rms-norm")?, l1, data(s2, l2, "rms-norm")?, None)
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, _) = Norm::bwd(self, x, w, g)?;
        Ok((Some(gx), Some(gw)))
    }
}

/// [`Norm`] with a bias (LayerNorm).
#[derive(Debug, Clone, Copy)]
struct NormBias(Norm);

impl CustomOp3 for NormBias {
    fn name(&self) -> &'static str {
        "layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.0.fwd(data(s1, l1, "layer-norm")?, l1, data(s2, l2, "layer-norm")?, Some(data(s3, l3, "layer-norm")?))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, gb) = self.0.bwd(x, w, g)?;
        Ok((Some(gx), Some(gw), Some(gb)))
    }
}

/// `x·rsqrt(mean(x²) + ε) ⊙ w` over rows of `w.len()` elements, one node.
pub fn rms_norm(x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&w.contiguous()?, Norm { eps, center: false })
}

/// `(x − μ)·rsqrt(var + ε) ⊙ w + b` over rows of `w.len()` elements, one node.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, NormBias(Norm { eps, center: true }))
}

// ---------------------------------------------------------------------------
// RoPE.

/// NEOX RoPE on `(B, L, H·Dh)` (heads side by side in the last dimension),
/// tables `cos`, `sin` `(L, Dh/2)`: `(x₁, x₂) ↦ (x₁c − x₂s, x₂c + x₁s)` per
/// head halves. Backward is the inverse rotation.
#[derive(Debug, Clone)]
struct Rope {
    cos: std::sync::Arc<Vec<f32>>,
    sin: std::sync::Arc<Vec<f32>>,
    head_dim: usize,
}

impl Rope {
    /// Rotates `x` `(B, L, H·Dh)` by the tables (`inverse`: by minus the angle).
    fn rotate(&self, x: &[f32], dims: &[usize], inverse: bool) -> Result<Vec<f32>> {
        let (hd, half) = (self.head_dim, self.head_dim / 2);
        let &[b, l, e] = dims else { candle_core::bail!("rope: (B, L, H·Dh) expected, got {dims:?}") };
        if hd == 0
            || !hd.is_multiple_of(2)
            || !e.is_multiple_of(hd)
            || self.cos.len() != l * half
            || self.sin.len() != l * half
        {
            candle_core::bail!("rope: head dim {hd} or tables do not fit {dims:?}");
        }
        if x.len() != b * l * e {
            candle_core::bail!("rope: {} elements for {dims:?}", x.len());
        }
        let sign = if inverse { -1.0 } else { 1.0 };
        let mut y = vec![0f32; x.len()];
        for (t, (yo, xt)) in y.chunks_exact_mut(e).zip(x.chunks_exact(e)).enumerate() {
            let pos = t % l;
            let (c, s) = (&self.cos[pos * half..(pos + 1) * half], &self.sin[pos * half..(pos + 1) * half]);
            for (o, xh) in yo.chunks_exact_mut(hd).zip(xt.chunks_exact(hd)) {
                let (x1, x2) = xh.split_at(half);
                let (o1, o2) = o.split_at_mut(half);
                for i in 0..half {
                    let (ci, si) = (c[i], sign * s[i]);
                    o1[i] = x1[i] * ci - x2[i] * si;
                    o2[i] = x2[i] * ci + x1[i] * si;
                }
            }
        }
        Ok(y)
    }
}

impl CustomOp1 for Rope {
    fn name(&self) -> &'static str {
        "rope-neox"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let y = self.rotate(data(s, l, "rope")?, l.dims(), false)?;
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let gx = with_data(g, |gd| self.rotate(gd, g.dims(), true))?;
        Ok(Some(tensor(gx, g)?))
    }
}

/// NEOX RoPE on `(B, L, H·Dh)` with tables `(L, Dh/2)`, one node.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor, head_dim: usize) -> Result<Tensor> {
    let op = Rope {
        cos: std::sync::Arc::new(cos.flatten_all()?.to_vec1::<f32>()?),
        sin: std::sync::Arc::new(sin.flatten_all()?.to_vec1::<f32>()?),
        head_dim,
    };
    x.contiguous()?.apply_op1(op)
}

// ---------------------------------------------------------------------------
// SwiGLU.

/// `silu(a) ⊙ u`; backward `da = g·u·σ(a)(1 + a(1 − σ(a)))`, `du = g·silu(a)`.
#[derive(Debug, Clone, Copy)]
struct SwiGlu;

impl CustomOp2 for SwiGlu {
    fn name(&self) -> &'static str {
        "swiglu"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (a, u) = (data(s1, l1, "swiglu")?, data(s2, l2, "swiglu")?);
        if a.len() != u.len() {
            candle_core::bail!("swiglu: shapes differ");
        }
        let y = a.iter().zip(u).map(|(&a, &u)| a * sigmoid(a) * u).collect();
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, a: &Tensor, u: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (ga, gu) = with_data2(a, u, |a, u| {
            with_data(g, |g| {
                if u.len() != a.len() || g.len() != a.len() {
                    candle_core::bail!("swiglu-bwd: shapes differ");
                }
                let mut ga = vec![0f32; a.len()];
                let mut gu = vec![0f32; a.len()];
                for ((((da, du), &a), &u), &g) in ga.iter_mut().zip(gu.iter_mut()).zip(a).zip(u).zip(g) {
                    let s = sigmoid(a);
                    *da = g * u * s * (1.0 + a * (1.0 - s));
                    *du = g * a * s;
                }
                Ok((ga, gu))
            })
        })?;
        Ok((Some(tensor(ga, a)?), Some(tensor(gu, u)?)))
    }
}

/// `silu(gate) ⊙ up`, one node.
pub fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    gate.contiguous()?.apply_op2(&up.contiguous()?, SwiGlu)
}

// ---------------------------------------------------------------------------
// Attention.

/// Multi-head (grouped-query) attention on `(B, L, H·Dh)` queries and
/// `(B, L, Hkv·Dh)` keys and values, heads side by side in the last dimension
/// (the layout the projections produce, so nothing is transposed or copied);
/// query head `h` reads kv head `h / (H / Hkv)` (ggml's broadcast order).
/// Output `(B, L, H·Dh)`.
///
/// Per (batch, head): `S = Q Kᵀ·scale` (causal: `−∞` above the diagonal),
/// `P = softmax(S)`, `O = P V` — two GEMMs on strided views. The
/// probabilities are kept for the backward:
/// `dV = Pᵀ dO`, `dP = dO Vᵀ`, `dS = P ⊙ (dP − rowsum(dP ⊙ P))`,
/// `dQ = scale·dS K`, `dK = scale·dSᵀ Q` (summed over the heads sharing a kv head).
#[derive(Debug)]
struct Attention {
    n_head: usize,
    n_kv: usize,
    causal: bool,
    probs: Mutex<Option<Vec<f32>>>,
}

/// Shapes of one attention call.
#[derive(Debug, Clone, Copy)]
struct AttnDims {
    b: usize,
    l: usize,
    hd: usize,
    q_rs: usize,
    kv_rs: usize,
}

impl Attention {
    fn dims(&self, q: &[usize], k: &[usize], v: &[usize]) -> Result<AttnDims> {
        let (&[b, l, eq], &[bk, lk, ek]) = (q, k) else {
            candle_core::bail!("attention: (B, L, H·Dh) inputs expected")
        };
        if self.n_head == 0
            || self.n_kv == 0
            || !self.n_head.is_multiple_of(self.n_kv)
            || !eq.is_multiple_of(self.n_head)
        {
            candle_core::bail!("attention: {} heads, {} kv heads, width {eq}", self.n_head, self.n_kv);
        }
        let hd = eq / self.n_head;
        if bk != b || lk != l || ek != self.n_kv * hd || k != v {
            candle_core::bail!("attention: q {q:?}, k {k:?}, v {v:?} do not match");
        }
        Ok(AttnDims { b, l, hd, q_rs: eq, kv_rs: ek })
    }

    fn scale(d: &AttnDims) -> f32 {
        1.0 / (d.hd as f32).sqrt()
    }

    /// Offsets of head `h` of batch `b` in q/o and of its kv head in k/v.
    fn offsets(&self, d: &AttnDims, b: usize, h: usize) -> (usize, usize) {
        let kvh = h / (self.n_head / self.n_kv);
        (b * d.l * d.q_rs + h * d.hd, b * d.l * d.kv_rs + kvh * d.hd)
    }

    /// `P` of head `(b, h)` into `p` `(L, L)`.
    fn probs_of(&self, d: &AttnDims, q: &[f32], k: &[f32], b: usize, h: usize, p: &mut [f32]) -> Result<()> {
        let (qo, ko) = self.offsets(d, b, h);
        let l = d.l;
        sgemm(
            (l, l, d.hd),
            &q[qo..],
            View { rs: d.q_rs, cs: 1 },
            &k[ko..],
            View { rs: 1, cs: d.kv_rs },
            p,
            l,
            Self::scale(d),
            false,
        )?;
        for (i, row) in p.chunks_exact_mut(l).enumerate() {
            let n = if self.causal { i + 1 } else { l };
            let (live, masked) = row.split_at_mut(n);
            let m = max(live);
            for v in live.iter_mut() {
                *v = exp(*v - m);
            }
            let inv = 1.0 / sum(live);
            for v in live.iter_mut() {
                *v *= inv;
            }
            masked.fill(0.0);
        }
        Ok(())
    }
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = self.dims(l1.dims(), l2.dims(), l3.dims())?;
        let (q, k, v) = (data(s1, l1, "attention")?, data(s2, l2, "attention")?, data(s3, l3, "attention")?);
        let ll = d.l * d.l;
        let mut probs = vec![0f32; d.b * self.n_head * ll];
        let mut out = vec![0f32; q.len()];
        for b in 0..d.b {
            for h in 0..self.n_head {
                let p = &mut probs[(b * self.n_head + h) * ll..][..ll];
                self.probs_of(&d, q, k, b, h, p)?;
                let (qo, ko) = self.offsets(&d, b, h);
                sgemm(
                    (d.l, d.hd, d.l),
                    p,
                    View { rs: d.l, cs: 1 },
                    &v[ko..],
                    View { rs: d.kv_rs, cs: 1 },
                    &mut out[qo..],
                    d.q_rs,
                    1.0,
                    false,
                )?;
            }
        }
        *self.probs.lock().map_err(|_| candle_core::Error::Msg("attention: poisoned cache".into()))? = Some(probs);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.dims(q.dims(), k.dims(), v.dims())?;
        let cached = self.probs.lock().map_err(|_| candle_core::Error::Msg("attention: poisoned cache".into()))?.take();
        let ll = d.l * d.l;
        let scale = Self::scale(&d);
        let (gq, gk, gv) = with_data2(q, k, |qd, kd| {
            with_data2(v, g, |vd, gd| {
                let mut gq = vec![0f32; qd.len()];
                let mut gk = vec![0f32; kd.len()];
                let mut gv = vec![0f32; vd.len()];
                let mut scratch = vec![0f32; if cached.is_some() { 0 } else { ll }];
                let mut dp = vec![0f32; ll];
                for b in 0..d.b {
                    for h in 0..self.n_head {
                        let p: &[f32] = match &cached {
                            Some(c) => &c[(b * self.n_head + h) * ll..][..ll],
                            None => {
                                self.probs_of(&d, qd, kd, b, h, &mut scratch)?;
                                &scratch
                            }
                        };
                        let (qo, ko) = self.offsets(&d, b, h);
                        let (qv, kvv) = (View { rs: d.q_rs, cs: 1 }, View { rs: d.kv_rs, cs: 1 });
                        let l = d.l;
                        // dV += Pᵀ dO.
                        sgemm(
                            (l, d.hd, l),
                            p,
                            View { rs: 1, cs: l },
                            &gd[qo..],
                            qv,
                            &mut gv[ko..],
                            d.kv_rs,
                            1.0,
                            true,
                        )?;
                        // dP = dO Vᵀ.
                        sgemm(
                            (l, l, d.hd),
                            &gd[qo..],
                            qv,
                            &vd[ko..],
                            View { rs: 1, cs: d.kv_rs },
                            &mut dp,
                            l,
                            1.0,
                            false,
                        )?;
                        // dS = P ⊙ (dP − rowsum(dP ⊙ P)).
                        for (dr, pr) in dp.chunks_exact_mut(l).zip(p.chunks_exact(l)) {
                            let d = dot(dr, pr);
                            for (a, &b) in dr.iter_mut().zip(pr) {
                                *a = b * (*a - d);
                            }
                        }
                        // dQ = scale·dS K;  dK += scale·dSᵀ Q.
                        sgemm(
                            (l, d.hd, l),
                            &dp,
                            View { rs: l, cs: 1 },
                            &kd[ko..],
                            kvv,
                            &mut gq[qo..],
                            d.q_rs,
                            scale,
                            false,
                        )?;
                        sgemm(
                            (l, d.hd, l),
                            &dp,
                            View { rs: 1, cs: l },
                            &qd[qo..],
                            qv,
                            &mut gk[ko..],
                            d.kv_rs,
                            scale,
                            true,
                        )?;
                    }
                }
                Ok((gq, gk, gv))
            })
        })?;
        Ok((Some(tensor(gq, q)?), Some(tensor(gk, k)?), Some(tensor(gv, v)?)))
    }
}

/// Scaled dot-product attention on `(B, L, H·Dh)` queries and `(B, L, Hkv·Dh)`
/// keys/values (heads side by side), causal or not, one node; returns
/// `(B, L, H·Dh)`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, n_head: usize, n_kv: usize, causal: bool) -> Result<Tensor> {
    let op = Attention { n_head, n_kv, causal, probs: Mutex::new(None) };
    q.contiguous()?.apply_op3(&k.contiguous()?, &v.contiguous()?, op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    /// Deterministic values in [−1, 1).
    fn rnd(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn var(dims: &[usize], seed: u64, scale: f32) -> Var {
        let n = dims.iter().product();
        let v: Vec<f32> = rnd(n, seed).into_iter().map(|x| x * scale).collect();
        Var::from_tensor(&Tensor::from_vec(v, dims, &Device::Cpu).unwrap()).unwrap()
    }

    fn flat(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
        let worst = a.iter().zip(b).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        assert!(worst <= tol * scale, "{what}: max |Δ| {worst} (scale {scale})\n{a:?}\n{b:?}");
    }

    /// Values of `fused(vars)` and `plain(vars)` and the gradients of `Σ y ⊙ c`
    /// with respect to every var agree.
    fn check(vars: &[&Var], fused: impl Fn() -> Tensor, plain: impl Fn() -> Tensor, tol: f32, what: &str) {
        let (a, b) = (fused(), plain());
        assert_eq!(a.dims(), b.dims(), "{what}: shapes");
        close(&flat(&a), &flat(&b), tol, what);
        let c = Tensor::from_vec(rnd(a.elem_count(), 99), a.shape(), a.device()).unwrap();
        let ga = (&a * &c).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (&b * &c).unwrap().sum_all().unwrap().backward().unwrap();
        for (i, v) in vars.iter().enumerate() {
            let (x, y) = (ga.get(v.as_tensor()).unwrap(), gb.get(v.as_tensor()).unwrap());
            assert!(flat(x).iter().any(|g| *g != 0.0), "{what}: input {i} got no gradient");
            close(&flat(x), &flat(y), tol, &format!("{what}: gradient of input {i}"));
        }
    }

    #[test]
    fn reductions_match_sequential() {
        for n in [0, 1, 15, 16, 17, 40, 161] {
            let (a, b) = (rnd(n, n as u64), rnd(n, 7 + n as u64));
            assert!((sum(&a) - a.iter().sum::<f32>()).abs() < 1e-5);
            assert!((dot(&a, &b) - a.iter().zip(&b).map(|(x, y)| x * y).sum::<f32>()).abs() < 1e-5);
            assert_eq!(max(&a), a.iter().copied().fold(f32::NEG_INFINITY, f32::max));
        }
    }

    #[test]
    fn exp_tanh_sigmoid_match_libm() {
        for i in -2000..=2000 {
            let x = i as f32 * 0.043;
            let (e, t) = (exp(x), tanh(x));
            assert!((e - x.exp()).abs() <= 4e-7 * x.exp(), "exp({x}) = {e}, libm {}", x.exp());
            assert!((t - x.tanh()).abs() <= 2e-7, "tanh({x}) = {t}, libm {}", x.tanh());
            assert!((sigmoid(x) - 1.0 / (1.0 + (-x).exp())).abs() <= 2e-7);
        }
        assert_eq!(exp(f32::NEG_INFINITY).min(1e-30), exp(f32::NEG_INFINITY));
        assert!(exp(f32::INFINITY).is_finite() && exp(f32::NAN).is_nan());
        assert_eq!((tanh(50.0), tanh(-50.0)), (1.0, -1.0));
    }

    #[test]
    fn dense_matches_matmul() {
        let (x, w, b) = (var(&[2, 3, 5], 1, 1.0), var(&[4, 5], 2, 1.0), var(&[4], 3, 1.0));
        let plain = |bias: bool| {
            let y = x.as_tensor().reshape((6, 5)).unwrap().matmul(&w.as_tensor().t().unwrap()).unwrap();
            let y = if bias { y.broadcast_add(b.as_tensor()).unwrap() } else { y };
            y.reshape((2, 3, 4)).unwrap()
        };
        check(&[&x, &w], || dense(&x, &w, None).unwrap(), || plain(false), 1e-6, "dense");
        check(&[&x, &w, &b], || dense(&x, &w, Some(&b)).unwrap(), || plain(true), 1e-6, "dense+bias");
        // An input outside the graph (image patches) gets no gradient; the weight's is unchanged.
        let xc = x.as_tensor().detach();
        let plain_c =
            || xc.reshape((6, 5)).unwrap().matmul(&w.as_tensor().t().unwrap()).unwrap().reshape((2, 3, 4)).unwrap();
        check(&[&w], || dense(&xc, &w, None).unwrap(), plain_c, 1e-6, "dense, constant input");
    }

    #[test]
    fn norms_match_compositions() {
        // Per-head RMSNorm: rows of 4 inside a last dimension of 8.
        let (x, w) = (var(&[2, 3, 8], 4, 2.0), var(&[4], 5, 1.0));
        let plain = || {
            let xs = x.as_tensor().reshape((2, 3, 2, 4)).unwrap();
            let inv =
                (xs.sqr().unwrap().mean_keepdim(D::Minus1).unwrap() + 1e-6).unwrap().sqrt().unwrap().recip().unwrap();
            xs.broadcast_mul(&inv).unwrap().broadcast_mul(w.as_tensor()).unwrap().reshape((2, 3, 8)).unwrap()
        };
        check(&[&x, &w], || rms_norm(&x, &w, 1e-6).unwrap(), plain, 1e-5, "rms norm");
        let (x, w, b) = (var(&[2, 3, 6], 6, 2.0), var(&[6], 7, 1.0), var(&[6], 8, 1.0));
        let plain = || {
            let x = x.as_tensor();
            let xc = x.broadcast_sub(&x.mean_keepdim(D::Minus1).unwrap()).unwrap();
            let inv =
                (xc.sqr().unwrap().mean_keepdim(D::Minus1).unwrap() + 1e-6).unwrap().sqrt().unwrap().recip().unwrap();
            xc.broadcast_mul(&inv).unwrap().broadcast_mul(w.as_tensor()).unwrap().broadcast_add(b.as_tensor()).unwrap()
        };
        check(&[&x, &w, &b], || layer_norm(&x, &w, &b, 1e-6).unwrap(), plain, 1e-5, "layer norm");
    }

    #[test]
    fn rope_matches_rope_slow() {
        let (bsz, l, h, hd) = (2, 5, 3, 4);
        let x = var(&[bsz, l, h * hd], 9, 1.0);
        let (cos, sin) = crate::model::qwen3::Rope::new(hd, 10_000.0).tables(l, &Device::Cpu).unwrap();
        let plain = || {
            let t = x.as_tensor().reshape((bsz, l, h, hd)).unwrap().transpose(1, 2).unwrap().contiguous().unwrap();
            let r = candle_nn::rotary_emb::rope_slow(&t, &cos, &sin).unwrap();
            r.transpose(1, 2).unwrap().reshape((bsz, l, h * hd)).unwrap()
        };
        check(&[&x], || rope(&x, &cos, &sin, hd).unwrap(), plain, 1e-6, "rope");
    }

    #[test]
    fn swiglu_matches_silu_mul() {
        let (a, u) = (var(&[3, 7], 10, 4.0), var(&[3, 7], 11, 1.0));
        let plain = || a.as_tensor().silu().unwrap().mul(u.as_tensor()).unwrap();
        check(&[&a, &u], || swiglu(&a, &u).unwrap(), plain, 1e-6, "swiglu");
    }

    #[test]
    fn attention_matches_composition() {
        for (h, kv, causal) in [(4, 2, true), (3, 3, false), (2, 1, true)] {
            let (bsz, l, hd) = (2, 6, 4);
            let q = var(&[bsz, l, h * hd], 12, 1.5);
            let k = var(&[bsz, l, kv * hd], 13, 1.5);
            let v = var(&[bsz, l, kv * hd], 14, 1.0);
            let plain = || {
                let split = |t: &Tensor, n: usize| {
                    t.reshape((bsz, l, n, hd)).unwrap().transpose(1, 2).unwrap().contiguous().unwrap()
                };
                let rep = h / kv;
                let expand = |t: Tensor| {
                    t.unsqueeze(2)
                        .unwrap()
                        .broadcast_as((bsz, kv, rep, l, hd))
                        .unwrap()
                        .reshape((bsz, h, l, hd))
                        .unwrap()
                };
                let (qh, kh, vh) =
                    (split(q.as_tensor(), h), expand(split(k.as_tensor(), kv)), expand(split(v.as_tensor(), kv)));
                let mask = super::super::ops::causal_mask(l, &Device::Cpu).unwrap();
                let y = super::super::ops::attention(&qh, &kh, &vh, causal.then_some(&mask)).unwrap();
                y.transpose(1, 2).unwrap().reshape((bsz, l, h * hd)).unwrap()
            };
            let what = format!("attention h {h} kv {kv} causal {causal}");
            check(&[&q, &k, &v], || attention(&q, &k, &v, h, kv, causal).unwrap(), plain, 1e-5, &what);
            // The backward without the cached probabilities (recomputed) agrees too.
            let op = Attention { n_head: h, n_kv: kv, causal, probs: Mutex::new(None) };
            let y = q.as_tensor().apply_op3(k.as_tensor(), v.as_tensor(), op).unwrap();
            let g = Tensor::from_vec(rnd(y.elem_count(), 99), y.shape(), y.device()).unwrap();
            let first = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let again = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
            for t in [&q, &k, &v] {
                close(&flat(again.get(t).unwrap()), &flat(first.get(t).unwrap()), 1e-6, &what);
            }
        }
    }

    #[test]
    fn bad_shapes_are_errors() {
        let x = var(&[2, 3, 5], 1, 1.0);
        assert!(dense(&x, &var(&[4, 6], 2, 1.0), None).is_err());
        assert!(rms_norm(&x, &var(&[3], 2, 1.0), 1e-6).is_err());
        assert!(attention(&x, &x, &x, 2, 1, true).is_err());
        let (cos, sin) = crate::model::qwen3::Rope::new(4, 10_000.0).tables(2, &Device::Cpu).unwrap();
        assert!(rope(&var(&[1, 3, 8], 3, 1.0), &cos, &sin, 4).is_err());
    }
}
