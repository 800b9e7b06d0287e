//! The dense layer `x Wᵀ (+ b)` as one node.

use super::kernel::*;
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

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
