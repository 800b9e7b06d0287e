//! NEOX rotary position embedding as one node.

use super::kernel::*;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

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
