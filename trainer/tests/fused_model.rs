//! The whole model trained through the fused ops (`model::fused`) gives the same
//! loss and the same gradient for every weight as the plain candle composition,
//! on a mixed batch (different hints and descriptions, a stop among moves). The
//! per-op tests in `fused/tests.rs` check each op alone; this checks how they are wired
//! together (vision tower, projector, decoder, masking of the prompt). Its own
//! test binary: the fused/plain switch is process-wide.

mod common;

use aerodpo_trainer::model::ops::set_fused;
use aerodpo_trainer::train::{action_loss, ActionBatch};
use aerodpo_trainer::{init, llama::Tokenizer, obs, ModelConfig};
use candle_core::Device;

#[test]
fn fused_and_plain_training_paths_give_the_same_gradients() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::from_file(&common::repo().join("configs").join("fixture.toml")).unwrap();
    let vm = init::init(&cfg, 5, &dev).unwrap();
    let tok = Tokenizer::for_config(&cfg).unwrap();
    let o = obs::observations(21, 4, cfg.mosaic.view_size);
    let acts: Vec<String> = ["98 49 49", "00 49 49 LAND", "12 60 80", "00 49 03"].map(String::from).into();
    let batch = ActionBatch::new(&vm.model, &tok, &o, &acts, &dev).unwrap();
    let run = |fused: bool| {
        set_fused(fused);
        let loss = action_loss(&vm.model, &batch).unwrap();
        let grads = loss.backward().unwrap();
        let data = vm.varmap.data().lock().unwrap();
        let mut names: Vec<_> = data.keys().cloned().collect();
        names.sort();
        let g: Vec<(String, Vec<f32>)> = names
            .into_iter()
            .map(|n| {
                let t = grads.get(data[&n].as_tensor()).unwrap_or_else(|| panic!("{n}: no gradient"));
                (n, t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            })
            .collect();
        (loss.to_scalar::<f32>().unwrap(), g)
    };
    let (lf, gf) = run(true);
    let (lp, gp) = run(false);
    set_fused(true);
    assert!((lf - lp).abs() <= 1e-5 * lp.abs().max(1.0), "loss fused {lf} plain {lp}");
    assert!(gf.iter().any(|(n, _)| n.starts_with("v.")) && gf.iter().any(|(n, _)| n.starts_with("mm.")));
    for ((n, a), (_, b)) in gf.iter().zip(&gp) {
        let norm = b.iter().map(|x| x * x).sum::<f32>().sqrt();
        let diff = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt();
        // Biases of attention keys get (mathematically) zero gradient: softmax is
        // invariant to a constant added to every score of a row.
        if n.ends_with("attn_k.bias") {
            assert!(diff < 1e-6 && norm < 1e-6, "{n}: |g| {norm:e}, diff {diff:e}");
            continue;
        }
        assert!(norm > 0.0, "{n}: zero gradient");
        assert!(diff <= 1e-4 * norm, "{n}: relative gradient difference {:e} (|g| {norm:e})", diff / norm);
    }
}
