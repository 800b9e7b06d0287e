//! Values and gradients of the fused ops against the plain compositions of
//! [`crate::model::ops`].

use super::attention::Attention;
use super::kernel::{dot, max, sum};
use super::*;
use crate::model::ops;
use candle_core::{Device, Tensor, Var, D};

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
        let inv = (xs.sqr().unwrap().mean_keepdim(D::Minus1).unwrap() + 1e-6).unwrap().sqrt().unwrap().recip().unwrap();
        xs.broadcast_mul(&inv).unwrap().broadcast_mul(w.as_tensor()).unwrap().reshape((2, 3, 8)).unwrap()
    };
    check(&[&x, &w], || rms_norm(&x, &w, 1e-6).unwrap(), plain, 1e-5, "rms norm");
    let (x, w, b) = (var(&[2, 3, 6], 6, 2.0), var(&[6], 7, 1.0), var(&[6], 8, 1.0));
    let plain = || {
        let x = x.as_tensor();
        let xc = x.broadcast_sub(&x.mean_keepdim(D::Minus1).unwrap()).unwrap();
        let inv = (xc.sqr().unwrap().mean_keepdim(D::Minus1).unwrap() + 1e-6).unwrap().sqrt().unwrap().recip().unwrap();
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
                t.unsqueeze(2).unwrap().broadcast_as((bsz, kv, rep, l, hd)).unwrap().reshape((bsz, h, l, hd)).unwrap()
            };
            let (qh, kh, vh) =
                (split(q.as_tensor(), h), expand(split(k.as_tensor(), kv)), expand(split(v.as_tensor(), kv)));
            let mask = ops::causal_mask(l, &Device::Cpu).unwrap();
            let y = ops::attention(&qh, &kh, &vh, causal.then_some(&mask)).unwrap();
            y.transpose(1, 2).unwrap().reshape((bsz, l, h * hd)).unwrap()
        };
        let what = format!("attention h {h} kv {kv} causal {causal}");
        check(&[&q, &k, &v], || attention(&q, &k, &v, h, kv, causal).unwrap(), plain, 1e-5, &what);
        // The backward without the cached probabilities (recomputed) agrees too.
        let op = Attention::new(h, kv, causal);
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
