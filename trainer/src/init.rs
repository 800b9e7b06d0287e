//! Seeded random initialisation and the parameter inventory.
//!
//! The model is first built with constant placeholders (so the names and shapes
//! come from the one model definition), then every tensor is filled, in sorted
//! name order, from a ChaCha8 stream seeded by the caller. Only uniform draws and
//! multiplications are used, so the bytes are the same on every platform.

use crate::config::ModelConfig;
use crate::model::TinyVla;
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Std of the token and position embeddings at init.
pub const EMBEDDING_STD: f32 = 0.3;

/// A model whose weights live in a [`VarMap`] (trainable).
pub struct VarModel {
    /// The variables, keyed by GGUF name.
    pub varmap: VarMap,
    /// The model reading them.
    pub model: TinyVla,
}

impl std::fmt::Debug for VarModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (text, vision) = parameter_counts(&self.varmap);
        f.debug_struct("VarModel")
            .field("name", &self.model.config().name)
            .field("text_params", &text)
            .field("vision_params", &vision)
            .finish()
    }
}

/// Builds the model with placeholder values (every tensor a `Var`).
pub fn build(cfg: &ModelConfig, dev: &Device) -> Result<VarModel> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, dev);
    let model = TinyVla::new(cfg, vb)?;
    Ok(VarModel { varmap, model })
}

/// How one tensor is initialised, from its name and shape.
fn bound(name: &str, dims: &[usize]) -> Option<f32> {
    if name.ends_with(".bias") {
        return None; // zeros
    }
    if dims.len() == 1 {
        return Some(f32::NAN); // norm weights: ones
    }
    if name.starts_with("token_embd") || name.starts_with("v.position_embd") {
        return Some(EMBEDDING_STD * 3f32.sqrt());
    }
    // Dense and conv weights: U(±1/√fan_in), torch's default for Linear/Conv.
    let fan_in: usize = dims[1..].iter().product();
    Some(1.0 / (fan_in as f32).sqrt())
}

/// Builds the model and fills it from `seed`.
pub fn init(cfg: &ModelConfig, seed: u64, dev: &Device) -> Result<VarModel> {
    let vm = build(cfg, dev)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data = vm.varmap.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let shape = var.shape().clone();
        let n = shape.elem_count();
        let values: Vec<f32> = match bound(name, shape.dims()) {
            None => vec![0.0; n],
            Some(b) if b.is_nan() => vec![1.0; n],
            Some(b) => (0..n).map(|_| (rng.gen::<f32>() * 2.0 - 1.0) * b).collect(),
        };
        var.set(&Tensor::from_vec(values, shape, dev)?)?;
    }
    drop(data);
    Ok(vm)
}

/// Parameter counts of a model: (text decoder, vision tower + projector).
pub fn parameter_counts(varmap: &VarMap) -> (usize, usize) {
    let data = varmap.data().lock().expect("varmap lock");
    let mut text = 0;
    let mut vision = 0;
    for (name, v) in data.iter() {
        if crate::gguf::is_mmproj_tensor(name) {
            vision += v.elem_count();
        } else {
            text += v.elem_count();
        }
    }
    (text, vision)
}
