//! Training-path checks: every trainable tensor gets a gradient, a few hundred
//! steps overfit a tiny batch (and llama.cpp then decodes the learnt actions from
//! the exported GGUF), checkpoints round-trip and reject wrong files clearly.

mod common;

use aerodpo_trainer::checkpoint::{self, LoadError};
use aerodpo_trainer::infer::greedy;
use aerodpo_trainer::llama::{FlashAttention, Gguf, Numerics, Tokenizer};
use aerodpo_trainer::train::{action_logps, action_loss, ActionBatch, PrefixGroups};
use aerodpo_trainer::{gguf, init, obs, parity, ModelConfig, MAX_ACTION_TOKENS};
use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};

fn fixture_config() -> ModelConfig {
    ModelConfig::from_file(&common::repo().join("configs").join("fixture.toml")).unwrap()
}

/// The largest absolute element-wise difference of two tensors.
fn max_abs_diff(x: &Tensor, y: &Tensor) -> f32 {
    (x - y).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
}

fn actions(n: usize) -> Vec<String> {
    // Distinct, spread-out actions; every third one lands.
    (0..n)
        .map(|i| {
            let (f, d, y) = ((i * 37 + 11) % 99, (i * 53 + 5) % 99, (i * 71 + 40) % 99);
            let land = if i % 3 == 2 { " LAND" } else { "" };
            format!("{f:02} {d:02} {y:02}{land}")
        })
        .collect()
}

#[test]
fn one_step_gives_every_weight_a_gradient() {
    let dev = Device::Cpu;
    let cfg = fixture_config();
    let vm = init::init(&cfg, 3, &dev).unwrap();
    let tok = Tokenizer::for_config(&cfg).unwrap();
    let o = obs::observations(5, 3, cfg.mosaic.view_size);
    let batch = ActionBatch::new(&vm.model, &tok, &o, &actions(3), &dev).unwrap();
    let loss = action_loss(&vm.model, &batch).unwrap();
    // The per-sample scores sum to the same total as the mean loss.
    let logps = action_logps(&vm.model, &batch).unwrap().to_vec1::<f32>().unwrap();
    let rows: usize = batch.lengths.iter().sum();
    let total = -logps.iter().sum::<f32>() / rows as f32;
    assert!((total - loss.to_scalar::<f32>().unwrap()).abs() < 1e-4, "{total} vs {loss}");
    assert_eq!(batch.lengths, vec![9, 9, 10]); // "FF DD YY" + end; the third lands
    let grads = loss.backward().unwrap();
    let data = vm.varmap.data().lock().unwrap();
    let mut names: Vec<_> = data.keys().cloned().collect();
    names.sort();
    assert!(names.len() > 40);
    for name in names {
        let g = grads.get(data[&name].as_tensor()).unwrap_or_else(|| panic!("{name} has no gradient"));
        let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(norm.is_finite() && norm > 0.0, "{name}: gradient norm² {norm}");
    }
}

#[test]
fn batches_reject_invalid_targets() {
    let dev = Device::Cpu;
    let cfg = fixture_config();
    let vm = init::build(&cfg, &dev).unwrap();
    let tok = Tokenizer::for_config(&cfg).unwrap();
    let o = obs::observations(5, 2, cfg.mosaic.view_size);
    let e = ActionBatch::new(&vm.model, &tok, &o, &["12 34 99".into(), "00 49 49".into()], &dev).unwrap_err();
    assert!(e.to_string().contains("12 34 99"), "{e}");
    assert!(ActionBatch::new(&vm.model, &tok, &o, &["00 49 49".into()], &dev).is_err());
}

#[test]
fn a_few_hundred_steps_overfit_a_tiny_batch_and_llama_cpp_agrees() {
    let dev = Device::Cpu;
    let cfg = fixture_config();
    let vm = init::init(&cfg, 11, &dev).unwrap();
    let tok = Tokenizer::for_config(&cfg).unwrap();
    let o = obs::observations(9, 6, cfg.mosaic.view_size);
    let targets = actions(o.len());
    let batch = ActionBatch::new(&vm.model, &tok, &o, &targets, &dev).unwrap();
    let params = ParamsAdamW { lr: 3e-3, weight_decay: 0.0, ..Default::default() };
    let mut opt = AdamW::new(vm.varmap.all_vars(), params).unwrap();
    let first = action_loss(&vm.model, &batch).unwrap().to_scalar::<f32>().unwrap();
    let mut last = first;
    for _ in 0..300 {
        let loss = action_loss(&vm.model, &batch).unwrap();
        opt.backward_step(&loss).unwrap();
        last = loss.to_scalar::<f32>().unwrap();
        if last < 0.01 {
            break;
        }
    }
    eprintln!("overfit: action NLL {first:.3} -> {last:.4}");
    assert!(last < 0.05, "loss only fell from {first} to {last}");
    for (x, t) in o.iter().zip(&targets) {
        assert_eq!(&greedy(&vm.model, &tok, x, MAX_ACTION_TOKENS, &dev).unwrap().text, t);
    }
    // Checkpoint → export → llama.cpp decodes the same learnt actions.
    let dir = tempfile::tempdir().unwrap();
    checkpoint::save(dir.path(), &cfg, &vm.varmap).unwrap();
    let (cfg2, vm2) = checkpoint::load(dir.path(), &dev).unwrap();
    assert_eq!(cfg2, cfg);
    let out = dir.path().join("gguf");
    let (m, p) = gguf::export(&cfg2, &gguf::weights_of(&vm2.varmap), &out, gguf::ExportDType::F32).unwrap();
    let runner = Gguf::load(&m, &p, common::TEST_THREADS).unwrap();
    let mut s = runner.session(cfg.text.context_length as u32).unwrap();
    for (x, t) in o.iter().zip(&targets) {
        assert_eq!(&s.step(x, MAX_ACTION_TOKENS).unwrap().text, t);
    }
    // Parity holds for the trained model on unseen observations too (f32 attention;
    // llama.cpp's CPU flash attention computes in f16 and exceeds 1e-2 here).
    let unseen = obs::observations(77, 40, cfg.mosaic.view_size);
    let opts = Numerics { flash_attn: FlashAttention::Off, ..Default::default() };
    let mut s = runner.session_with(cfg.text.context_length as u32, opts).unwrap();
    let r = parity::run(&vm2.model, &tok, &mut s, &unseen, MAX_ACTION_TOKENS, &dev, |_| {}).unwrap();
    eprintln!("trained parity: {}", serde_json::to_string(&r).unwrap());
    assert!(r.passes(), "{r:?}");
    assert!(r.distinct_actions >= 10, "{r:?}");
    // For the record: llama.cpp's default numerics (CPU flash attention in f16).
    let mut sd = runner.session(cfg.text.context_length as u32).unwrap();
    let rd = parity::run(&vm2.model, &tok, &mut sd, &unseen, MAX_ACTION_TOKENS, &dev, |_| {}).unwrap();
    eprintln!("trained parity, llama.cpp defaults: {}", serde_json::to_string(&rd).unwrap());
    // F16 export also loads and decodes the learnt actions.
    let out16 = dir.path().join("gguf16");
    let (m, p) = gguf::export(&cfg2, &gguf::weights_of(&vm2.varmap), &out16, gguf::ExportDType::F16).unwrap();
    assert!(std::fs::metadata(&m).unwrap().len() < std::fs::metadata(out.join(gguf::MODEL_FILE)).unwrap().len());
    let runner = Gguf::load(&m, &p, common::TEST_THREADS).unwrap();
    let mut s = runner.session(cfg.text.context_length as u32).unwrap();
    let agree = o.iter().zip(&targets).filter(|(x, t)| &s.step(x, MAX_ACTION_TOKENS).unwrap().text == *t).count();
    assert!(agree + 1 >= o.len(), "F16 export decodes {agree}/{} learnt actions", o.len());
}

#[test]
fn checkpoints_round_trip_and_reject_wrong_files() {
    let dev = Device::Cpu;
    let cfg = fixture_config();
    let vm = init::init(&cfg, 0, &dev).unwrap();
    let dir = tempfile::tempdir().unwrap();
    checkpoint::save(dir.path(), &cfg, &vm.varmap).unwrap();
    // Round trip: identical tensors, and an export identical to the fixture.
    let (_, back) = checkpoint::load(&dir.path().join(checkpoint::WEIGHTS_FILE), &dev).unwrap();
    let a = gguf::weights_of(&vm.varmap);
    let b = gguf::weights_of(&back.varmap);
    for (k, t) in &a {
        assert_eq!(max_abs_diff(t, &b[k]), 0.0, "{k}");
    }
    let out = dir.path().join("export");
    gguf::export(&cfg, &b, &out, gguf::ExportDType::F32).unwrap();
    assert!(
        std::fs::read(out.join(gguf::MODEL_FILE)).unwrap()
            == std::fs::read(common::fixture_dir().join(gguf::MODEL_FILE)).unwrap()
    );

    // A config of another shape: the mismatch names the file and the tensor.
    let other = dir.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(dir.path().join(checkpoint::WEIGHTS_FILE), other.join(checkpoint::WEIGHTS_FILE)).unwrap();
    let mut big = cfg.clone();
    big.text.intermediate_size = 192;
    std::fs::write(other.join(checkpoint::CONFIG_FILE), big.to_toml_string()).unwrap();
    let e = checkpoint::load(&other, &dev).unwrap_err();
    assert!(matches!(e, LoadError::ShapeMismatch { .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("model.safetensors") && msg.contains("ffn_") && msg.contains("192"), "{msg}");

    // More layers than the file has: a missing tensor.
    let mut deep = cfg.clone();
    deep.text.num_layers = 3;
    std::fs::write(other.join(checkpoint::CONFIG_FILE), deep.to_toml_string()).unwrap();
    let e = checkpoint::load(&other, &dev).unwrap_err();
    assert!(matches!(e, LoadError::Missing { ref name, .. } if name.starts_with("blk.2.")), "{e}");

    // Fewer layers: an unexpected tensor.
    let mut shallow = cfg.clone();
    shallow.text.num_layers = 1;
    std::fs::write(other.join(checkpoint::CONFIG_FILE), shallow.to_toml_string()).unwrap();
    let e = checkpoint::load(&other, &dev).unwrap_err();
    assert!(matches!(e, LoadError::Unexpected { ref name, .. } if name.starts_with("blk.1.")), "{e}");

    // A truncated weights file.
    let bytes = std::fs::read(dir.path().join(checkpoint::WEIGHTS_FILE)).unwrap();
    std::fs::write(other.join(checkpoint::CONFIG_FILE), cfg.to_toml_string()).unwrap();
    std::fs::write(other.join(checkpoint::WEIGHTS_FILE), &bytes[..bytes.len() / 2]).unwrap();
    let e = checkpoint::load(&other, &dev).unwrap_err();
    assert!(matches!(e, LoadError::Unreadable { .. }), "{e}");
    assert!(e.to_string().contains("model.safetensors"), "{e}");

    // No config beside the weights.
    std::fs::remove_file(other.join(checkpoint::CONFIG_FILE)).unwrap();
    let e = checkpoint::load(&other, &dev).unwrap_err();
    assert!(e.to_string().contains("config.toml"), "{e}");
    let _ = Tensor::zeros(1, candle_core::DType::F32, &dev).unwrap();
}

#[test]
fn an_exported_model_directory_reads_back_as_a_checkpoint() {
    let dev = Device::Cpu;
    let cfg = fixture_config();
    let vm = init::init(&cfg, 3, &dev).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let weights = gguf::weights_of(&vm.varmap);
    // F32: the same values, bit for bit; exporting them again gives the same files.
    let f32_dir = dir.path().join("f32");
    gguf::export(&cfg, &weights, &f32_dir, gguf::ExportDType::F32).unwrap();
    std::fs::write(f32_dir.join(checkpoint::CONFIG_FILE), cfg.to_toml_string()).unwrap();
    assert!(checkpoint::is_export_dir(&f32_dir));
    let (back_cfg, back) = checkpoint::load(&f32_dir, &dev).unwrap();
    assert_eq!(back_cfg, cfg);
    let b = gguf::weights_of(&back.varmap);
    assert_eq!(b.len(), weights.len());
    for (k, t) in &weights {
        assert_eq!(max_abs_diff(t, &b[k]), 0.0, "{k}");
    }
    let again = dir.path().join("again");
    gguf::export(&cfg, &b, &again, gguf::ExportDType::F32).unwrap();
    for f in [gguf::MODEL_FILE, gguf::MMPROJ_FILE] {
        assert!(std::fs::read(again.join(f)).unwrap() == std::fs::read(f32_dir.join(f)).unwrap(), "{f}");
    }
    // F16: matrices come back as their F16 values, within F16's rounding.
    let f16_dir = dir.path().join("f16");
    gguf::export(&cfg, &weights, &f16_dir, gguf::ExportDType::F16).unwrap();
    std::fs::write(f16_dir.join(checkpoint::CONFIG_FILE), cfg.to_toml_string()).unwrap();
    let (_, half) = checkpoint::load(&f16_dir, &dev).unwrap();
    let h = gguf::weights_of(&half.varmap);
    let mut rounded = 0;
    for (k, t) in &weights {
        let scale = t.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1e-6);
        let d = max_abs_diff(t, &h[k]);
        assert!(d <= scale * 1e-3, "{k}: {d} against {scale}");
        rounded += (d > 0.0) as usize;
    }
    assert!(rounded > 0, "an F16 export rounds some values");

    // A tensor of the mmproj missing: named, with its file.
    let broken = dir.path().join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    let text_only: std::collections::BTreeMap<String, Tensor> =
        weights.iter().filter(|(k, _)| !gguf::is_mmproj_tensor(k)).map(|(k, v)| (k.clone(), v.clone())).collect();
    gguf::export(&cfg, &text_only, &broken, gguf::ExportDType::F32).unwrap();
    std::fs::write(broken.join(checkpoint::CONFIG_FILE), cfg.to_toml_string()).unwrap();
    let e = checkpoint::load(&broken, &dev).unwrap_err();
    assert!(matches!(e, LoadError::Missing { ref name, .. } if gguf::is_mmproj_tensor(name)), "{e}");
    // Another architecture in config.toml: the shape mismatch names the tensor.
    let mut big = cfg.clone();
    big.text.intermediate_size = 192;
    std::fs::write(f32_dir.join(checkpoint::CONFIG_FILE), big.to_toml_string()).unwrap();
    let e = checkpoint::load(&f32_dir, &dev).unwrap_err();
    assert!(matches!(e, LoadError::ShapeMismatch { .. }) && e.to_string().contains("ffn_"), "{e}");
    // A truncated model.gguf.
    std::fs::write(f32_dir.join(checkpoint::CONFIG_FILE), cfg.to_toml_string()).unwrap();
    let bytes = std::fs::read(f32_dir.join(gguf::MODEL_FILE)).unwrap();
    std::fs::write(f32_dir.join(gguf::MODEL_FILE), &bytes[..bytes.len() / 2]).unwrap();
    let e = checkpoint::load(&f32_dir, &dev).unwrap_err();
    assert!(matches!(e, LoadError::Unreadable { .. }) && e.to_string().contains("model.gguf"), "{e}");
}

#[test]
fn checkpoints_average_into_their_weighted_mean_and_refuse_what_cannot_be_averaged() {
    use aerodpo_trainer::checkpoint::AverageError;
    let dev = Device::Cpu;
    let cfg = fixture_config();
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let va = init::init(&cfg, 0, &dev).unwrap();
    let vb = init::init(&cfg, 1, &dev).unwrap();
    checkpoint::save(&a, &cfg, &va.varmap).unwrap();
    checkpoint::save(&b, &cfg, &vb.varmap).unwrap();
    let (wa, wb) = (gguf::weights_of(&va.varmap), gguf::weights_of(&vb.varmap));

    // Weights (3, 1) are normalised to (0.75, 0.25): every tensor is that mix.
    let (acfg, avg, _) = checkpoint::average(&[a.clone(), b.clone()], Some(&[3.0, 1.0]), &dev).unwrap();
    assert_eq!(acfg, cfg);
    let w = gguf::weights_of(&avg.varmap);
    assert_eq!(w.len(), wa.len());
    // (Norms and biases start as constants, so only the seeded tensors differ.)
    let seeded = w.keys().filter(|k| max_abs_diff(&wa[*k], &wb[*k]) > 0.0).count();
    for (k, t) in &w {
        let want = ((&wa[k] * 0.75).unwrap() + (&wb[k] * 0.25).unwrap()).unwrap();
        assert!(max_abs_diff(t, &want) <= 1e-6, "{k}");
        assert_eq!(max_abs_diff(t, &wa[k]) > 0.0, max_abs_diff(&wa[k], &wb[k]) > 0.0, "{k}");
    }
    assert!(seeded >= 20, "only {seeded} of {} tensors differ between the two seeds", w.len());
    // A checkpoint averaged with itself is itself, bit for bit; so is weight (1, 0).
    for (paths, weights) in [(vec![a.clone(), a.clone()], None), (vec![a.clone(), b.clone()], Some(vec![1.0, 0.0]))] {
        let (_, same, _) = checkpoint::average(&paths, weights.as_deref(), &dev).unwrap();
        for (k, t) in gguf::weights_of(&same.varmap) {
            assert_eq!(max_abs_diff(&t, &wa[&k]), 0.0, "{k}");
        }
    }
    // The average saves and loads as a checkpoint like any other.
    let c = dir.path().join("c");
    checkpoint::save(&c, &acfg, &avg.varmap).unwrap();
    let (_, back) = checkpoint::load(&c, &dev).unwrap();
    for (k, t) in gguf::weights_of(&back.varmap) {
        assert_eq!(max_abs_diff(&t, &w[&k]), 0.0, "{k}");
    }

    // Refusals, each naming what is wrong.
    let e = checkpoint::average(std::slice::from_ref(&a), None, &dev).unwrap_err();
    assert!(matches!(e, AverageError::TooFew(1)), "{e}");
    let e = checkpoint::average(&[a.clone(), b.clone()], Some(&[1.0]), &dev).unwrap_err();
    assert!(matches!(e, AverageError::WeightCount { weights: 1, checkpoints: 2 }), "{e}");
    for bad in [[1.0, -0.5], [0.0, 0.0], [f64::NAN, 1.0]] {
        let e = checkpoint::average(&[a.clone(), b.clone()], Some(&bad), &dev).unwrap_err();
        assert!(matches!(e, AverageError::BadWeights(_)), "{e}");
    }
    let mut renamed = cfg.clone();
    renamed.name = format!("{}-other", cfg.name);
    let r = dir.path().join("renamed");
    checkpoint::save(&r, &renamed, &vb.varmap).unwrap();
    let e = checkpoint::average(&[a.clone(), r.clone()], None, &dev).unwrap_err();
    assert!(matches!(e, AverageError::ConfigMismatch { .. }) && e.to_string().contains("renamed"), "{e}");
    let e = checkpoint::average(&[a.clone(), dir.path().join("absent")], None, &dev).unwrap_err();
    assert!(e.to_string().contains("absent"), "{e}");
}

#[test]
fn the_image_pathway_alone_learns_where_a_square_is() {
    // Every sample has the same prompt; only the image tells which of the nine
    // cells the square is in (chance: 1/9). Scored on held-out mosaics, so a
    // decoder that ignores the image tokens, or a tower whose gradient does not
    // reach them, stays at chance.
    use aerodpo_trainer::obs::{MosaicView, SquareTask};
    use aerodpo_trainer::sft;
    use aerodpo_trainer::train::cell_accuracy;
    use rand::SeedableRng;
    // The fixture model is too small for this in a few hundred steps; the small
    // one (configs/small.toml, the shipped architecture) takes ~300.
    let dev = Device::Cpu;
    let cfg = ModelConfig::from_file(&common::repo().join("configs").join("small.toml")).unwrap();
    let task = SquareTask::fixed(cfg.mosaic.view_size, 16, MosaicView::Front);
    let vm = init::init(&cfg, 0, &dev).unwrap();
    let tok = Tokenizer::for_config(&cfg).unwrap();
    let mut held = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    let test: Vec<_> = (0..45).map(|_| task.sample(&mut held)).collect();
    let before = cell_accuracy(&vm.model, &tok, &task, &test, &dev).unwrap();
    const STEPS: u64 = 450;
    let o = sft::SftOptions { steps: STEPS, lr: 1e-3, warmup_steps: 20, ..Default::default() };
    let mut opt = sft::AdamW::new(&vm.varmap).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut losses = Vec::new();
    for step in 0..STEPS {
        let (x, a) = task.batch(&mut rng, o.batch_size);
        let b = ActionBatch::new(&vm.model, &tok, &x, &a, &dev).unwrap();
        let loss = action_loss(&vm.model, &b).unwrap();
        losses.push(loss.to_scalar::<f32>().unwrap());
        opt.step(&loss.backward().unwrap(), &o, o.lr_at(step), step + 1).unwrap();
    }
    let after = cell_accuracy(&vm.model, &tok, &task, &test, &dev).unwrap();
    let tail = losses[losses.len() - 20..].iter().sum::<f32>() / 20.0;
    eprintln!("square task: held-out accuracy {before:.3} -> {after:.3}, loss (last 20 steps) {tail:.4}");
    assert!(before < 0.4, "an untrained model already places the square ({before})");
    assert!(after >= 0.8, "held-out accuracy {after} after {STEPS} steps (chance 0.11)");
}

/// With the instruction before the image, the prompt before the image varies in
/// length: one batch refuses mixed lengths, `PrefixGroups` splits them, scores
/// every sample as it would alone and averages the loss over all action tokens.
#[test]
fn text_first_prompts_are_grouped_by_length_and_scored_as_alone() {
    let dev = Device::Cpu;
    let cfg = fixture_config();
    let vm = init::init(&cfg, 5, &dev).unwrap();
    let mut tok = Tokenizer::for_config(&cfg).unwrap();
    let o = obs::observations(9, 8, cfg.mosaic.view_size);
    let acts = actions(8);
    // Image first (the contract): one group, exactly the batch's loss.
    let g = PrefixGroups::new(&vm.model, &tok, &o, &acts, &dev).unwrap();
    assert_eq!(g.batches.len(), 1);
    let b = ActionBatch::new(&vm.model, &tok, &o, &acts, &dev).unwrap();
    let scalar = |t: Tensor| t.to_scalar::<f32>().unwrap();
    assert_eq!(scalar(g.action_loss(&vm.model).unwrap()), scalar(action_loss(&vm.model, &b).unwrap()));
    // Instruction first: the description is before the image.
    tok.set_text_first(true);
    let turn = aerodpo_core::UserTurn::new(o[0].hint, &o[0].description).unwrap();
    let p = tok.prompt_tokens(&turn).unwrap();
    let text = |ids: &[u32]| {
        String::from_utf8_lossy(&ids.iter().flat_map(|&t| tok.piece(t).to_vec()).collect::<Vec<u8>>()).into_owned()
    };
    assert!(text(&p.prefix).contains(&o[0].description), "the description precedes the image: {:?}", text(&p.prefix));
    assert!(!text(&p.suffix).contains(&o[0].description), "{:?}", text(&p.suffix));
    assert!(ActionBatch::new(&vm.model, &tok, &o, &acts, &dev).is_err(), "mixed lengths in one batch");
    let g = PrefixGroups::new(&vm.model, &tok, &o, &acts, &dev).unwrap();
    assert!(g.batches.len() > 1, "the observations' prompts have several lengths");
    let mut seen: Vec<usize> = g.groups.concat();
    seen.sort_unstable();
    assert_eq!(seen, (0..8).collect::<Vec<_>>());
    // Every sample's score is its score alone; the loss is the mean over all tokens.
    let grouped = g.action_logps(&vm.model).unwrap();
    let (mut sum, mut tokens) = (0f64, 0usize);
    for i in 0..8 {
        let alone = ActionBatch::new(&vm.model, &tok, &o[i..=i], &acts[i..=i], &dev).unwrap();
        let lp = action_logps(&vm.model, &alone).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!((lp - grouped[i]).abs() < 1e-4 * lp.abs().max(1.0), "sample {i}: {lp} vs {}", grouped[i]);
        sum += f64::from(lp);
        tokens += alone.lengths[0];
    }
    let mean = scalar(g.action_loss(&vm.model).unwrap()) as f64;
    assert!((mean + sum / tokens as f64).abs() < 1e-4, "{mean} vs {}", -sum / tokens as f64);
}
