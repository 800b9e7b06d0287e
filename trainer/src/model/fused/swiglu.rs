//! SwiGLU `silu(gate) ⊙ up` as one node.

use super::kernel::*;
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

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
