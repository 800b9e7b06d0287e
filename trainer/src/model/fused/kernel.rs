//! What every fused op uses: the strided GEMM (the one `unsafe` call, bounds checked
//! first), access to candle's CPU buffers, and elementwise maths that vectorises.

use candle_core::{CpuStorage, Layout, Result, Storage, Tensor};

/// A row-major view `(rows, cols)` with element `(i, j)` at `i·rs + j·cs`.
#[derive(Debug, Clone, Copy)]
pub(super) struct View {
    pub(super) rs: usize,
    pub(super) cs: usize,
}

/// `c = beta·(a·b) (+ c when acc)`; `a` is `m×k`, `b` is `k×n`, `c` is `m×n`
/// with row stride `c_rs` (column stride 1). Bounds are checked here so the
/// unsafe GEMM call cannot read or write outside the slices.
#[allow(clippy::too_many_arguments)]
pub(super) fn sgemm(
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
pub(super) fn data<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("{op}: f32 tensor expected") };
    let Some((a, b)) = l.contiguous_offsets() else { candle_core::bail!("{op}: contiguous tensor expected") };
    Ok(&v[a..b])
}

/// Runs `f` on the f32 data of `t` (made contiguous first).
pub(super) fn with_data<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    let Storage::Cpu(s) = &*s else { candle_core::bail!("fused ops run on the CPU") };
    f(data(s, l, "fused op")?)
}

/// Runs `f` on the f32 data of two tensors.
pub(super) fn with_data2<R>(a: &Tensor, b: &Tensor, f: impl FnOnce(&[f32], &[f32]) -> Result<R>) -> Result<R> {
    with_data(a, |x| with_data(b, |y| f(x, y)))
}

pub(super) fn tensor(v: Vec<f32>, like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, like.shape(), like.device())
}

/// `rows = len / k` after checking that `len` tiles by `k`.
pub(super) fn rows_of(len: usize, k: usize, op: &str) -> Result<usize> {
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
pub(super) const LANES: usize = 16;

/// `Σ f(a, b)` over two slices of one length in [`LANES`] partial sums
/// (iterators, not indices: no bounds or overflow checks in the loop).
#[inline(always)]
pub(super) fn lane_sum2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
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
pub(super) fn sum(x: &[f32]) -> f32 {
    lane_sum2(x, x, |a, _| a)
}

/// `Σ a ⊙ b` (`b` at least as long as `a`).
#[inline(always)]
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
    lane_sum2(a, b, |x, y| x * y)
}

/// `max x` (−∞ when empty).
#[inline(always)]
pub(super) fn max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = a.max(v);
        }
    }
    it.remainder().iter().chain(&acc).copied().fold(f32::NEG_INFINITY, f32::max)
}
