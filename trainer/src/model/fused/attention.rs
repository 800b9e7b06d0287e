//! Multi-head (grouped-query) attention as one node.

use super::kernel::*;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use std::sync::Mutex;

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
pub(super) struct Attention {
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
    /// The op, its probabilities not computed yet.
    pub(super) fn new(n_head: usize, n_kv: usize, causal: bool) -> Attention {
        Attention { n_head, n_kv, causal, probs: Mutex::new(None) }
    }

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
    let op = Attention::new(n_head, n_kv, causal);
    q.contiguous()?.apply_op3(&k.contiguous()?, &v.contiguous()?, op)
}
