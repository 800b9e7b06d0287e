//! RMS and layer normalisation with their affine weights as one node each.

use super::kernel::*;
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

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
