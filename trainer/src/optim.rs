//! The optimiser and the tensor helpers the trainer's model and its
//! training-only heads share (below `sft`, `scene` and the probes).

use candle_core::{Device, Tensor, Var};
use std::path::Path;

/// AdamW's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWParams {
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay (matrices only).
    pub weight_decay: f64,
    /// Global gradient-norm clip.
    pub grad_clip: f64,
}

/// AdamW with its moments, keyed by variable name.
pub struct AdamW {
    vars: Vec<(String, Var, bool)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl AdamW {
    /// Zero moments for every variable of `varmap` (sorted by name).
    pub fn new(varmap: &candle_nn::VarMap) -> candle_core::Result<Self> {
        let data = varmap.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let vars: Vec<(String, Var, bool)> =
            names.iter().map(|n| ((*n).clone(), data[*n].clone(), data[*n].rank() >= 2)).collect();
        let m = vars.iter().map(|(_, v, _)| v.zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        let v = vars.iter().map(|(_, v, _)| v.zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        Ok(AdamW { vars, m, v })
    }

    /// One step on `grads` (clipped to `clip` in global norm) at learning rate `lr`;
    /// `t` is the 1-based step count for bias correction. Returns the pre-clip norm.
    pub fn step(
        &mut self,
        grads: &candle_core::backprop::GradStore,
        params: impl Into<AdamWParams>,
        lr: f64,
        t: u64,
    ) -> candle_core::Result<f32> {
        let o = params.into();
        let mut sq = 0f32;
        let gs: Vec<Option<&Tensor>> = self.vars.iter().map(|(_, v, _)| grads.get(v.as_tensor())).collect();
        for g in gs.iter().flatten() {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()?;
        }
        let norm = sq.sqrt();
        let scale = if norm.is_finite() && norm as f64 > o.grad_clip { o.grad_clip / norm as f64 } else { 1.0 };
        let bc1 = 1.0 - o.beta1.powi(t as i32);
        let bc2 = 1.0 - o.beta2.powi(t as i32);
        for (i, g) in gs.into_iter().enumerate() {
            let Some(g) = g else { continue };
            // A leaf's gradient is not detached by candle's backward: it may still
            // reference the forward graph, which the moments would then keep alive.
            let g = (g.detach() * scale)?;
            let m = ((&self.m[i] * o.beta1)? + (&g * (1.0 - o.beta1))?)?;
            let v = ((&self.v[i] * o.beta2)? + (g.sqr()? * (1.0 - o.beta2))?)?;
            let (_, var, decay) = &self.vars[i];
            let upd = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + o.eps)?)?;
            let mut w = var.as_tensor().clone();
            if *decay && o.weight_decay > 0.0 {
                w = (w * (1.0 - lr * o.weight_decay))?;
            }
            var.set(&(w - (upd * lr)?)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(norm)
    }

    /// Every moment tensor (first moments, then second).
    pub fn moments(&self) -> impl Iterator<Item = &Tensor> {
        self.m.iter().chain(&self.v)
    }

    /// The moments as named tensors (`m.NAME`, `v.NAME`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.vars.len());
        for (i, (n, _, _)) in self.vars.iter().enumerate() {
            out.push((format!("m.{n}"), self.m[i].clone()));
            out.push((format!("v.{n}"), self.v[i].clone()));
        }
        out
    }

    /// Restores moments saved by [`AdamW::state`]; every one must be present with its shape.
    pub fn load_state(&mut self, path: &Path, dev: &Device) -> Result<(), String> {
        let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| e.to_string())?;
        for (i, (n, var, _)) in self.vars.iter().enumerate() {
            for (k, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let name = format!("{k}.{n}");
                let view = st.tensor(&name).map_err(|_| format!("optimizer state lacks {name}"))?;
                if view.shape() != var.dims() {
                    return Err(format!(
                        "optimizer tensor {name} has shape {:?}, model {:?}",
                        view.shape(),
                        var.dims()
                    ));
                }
                let vals: Vec<f32> =
                    view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                *slot = Tensor::from_vec(vals, var.dims(), dev).map_err(|e| e.to_string())?;
            }
        }
        Ok(())
    }
}

/// `log(1 + e^z)`, computed stably (with `−y·z`, the binary cross-entropy of logit `z`).
pub fn softplus(z: &Tensor) -> candle_core::Result<Tensor> {
    z.relu()? + ((z.abs()?.neg()?.exp()? + 1.0)?.log()?)
}

/// Writes named tensors as one safetensors file (atomically).
pub fn write_tensors(path: &Path, named: &[(String, Tensor)]) -> std::io::Result<()> {
    let bytes =
        safetensors::serialize(named.iter().map(|(k, v)| (k.as_str(), v)), None).map_err(std::io::Error::other)?;
    crate::fsutil::write_atomic(path, &bytes)
}
