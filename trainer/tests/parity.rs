//! candle vs llama.cpp on the committed fixture: logits at the action positions
//! agree within 1e-2 relative and grammar-constrained greedy action texts are
//! identical on at least 99 % of 200 seeded observations.
//!
//! Two observation sets: 200 renders recorded from the world (the expert's
//! flights over the Seen split) and 200 seeded synthetic mosaics (see
//! `aerodpo_trainer::obs`), whose varied structure makes the random-init
//! fixture change its decisions.

mod common;

use aerodpo_trainer::infer::greedy;
use aerodpo_trainer::llama::{FlashAttention, Gguf, Numerics, Tokenizer};
use aerodpo_trainer::{checkpoint, gguf, init, obs, parity, ModelConfig, MAX_ACTION_TOKENS};
use candle_core::Device;

#[test]
fn candle_matches_llama_cpp_on_200_observations() {
    let dir = common::fixture_dir();
    let dev = Device::Cpu;
    let cfg = ModelConfig::from_file(&dir.join(checkpoint::CONFIG_FILE)).unwrap();
    // The fixture is `init --seed 0` (checked byte for byte in tests/fixture.rs).
    let vm = init::init(&cfg, 0, &dev).unwrap();
    let tok = Tokenizer::from_gguf(&dir.join(gguf::MODEL_FILE)).unwrap();
    let runner = Gguf::load(&dir.join(gguf::MODEL_FILE), &dir.join(gguf::MMPROJ_FILE), common::TEST_THREADS).unwrap();
    let observations = obs::observations(2024, 200, cfg.mosaic.view_size);
    // f32 attention (flash attention off): the parity configuration.
    let opts = Numerics { flash_attn: FlashAttention::Off, ..Default::default() };
    let mut session = runner.session_with(cfg.text.context_length as u32, opts).unwrap();
    let r = parity::run(&vm.model, &tok, &mut session, &observations, MAX_ACTION_TOKENS, &dev, |_| {}).unwrap();
    eprintln!("parity (flash attention off): {}", serde_json::to_string(&r).unwrap());
    assert_eq!(r.positions_over_tolerance, 0, "{r:?}");
    assert!(r.passes(), "{r:?}");
    // The inputs must change the decision, or agreement would say little (the
    // trained model in tests/training.rs gives dozens of distinct actions).
    assert!(r.distinct_actions >= 2, "{r:?}");
    // With llama.cpp's defaults (CPU flash attention in f16) the logits of the
    // random-init fixture stay within tolerance; near-ties can still flip a few
    // greedy choices (197/200 measured), so the text rule applies to f32 attention.
    let mut default_session = runner.session(cfg.text.context_length as u32).unwrap();
    let r = parity::run(&vm.model, &tok, &mut default_session, &observations, MAX_ACTION_TOKENS, &dev, |_| {}).unwrap();
    eprintln!("parity (llama.cpp defaults): {}", serde_json::to_string(&r).unwrap());
    assert_eq!(r.positions_over_tolerance, 0, "{r:?}");
    assert!(r.identical_actions * 100 >= r.observations * 95, "{r:?}");
    // 200 observations from the world: same logit tolerance and text rule.
    let world = obs::world_observations(aerodpo_sim::Split::Seen, 200, cfg.mosaic.view_size).unwrap();
    let r = parity::run(&vm.model, &tok, &mut session, &world, MAX_ACTION_TOKENS, &dev, |_| {}).unwrap();
    eprintln!("parity on world renders (flash attention off): {}", serde_json::to_string(&r).unwrap());
    assert_eq!(r.observations, 200);
    assert_eq!(r.positions_over_tolerance, 0, "{r:?}");
    assert!(r.passes(), "{r:?}");
    // The incremental candle decoder produces llama.cpp's tokens too.
    for o in &observations[..5] {
        let c = greedy(&vm.model, &tok, o, MAX_ACTION_TOKENS, &dev).unwrap();
        let l = session.step(o, MAX_ACTION_TOKENS).unwrap();
        assert_eq!((c.text, c.tokens), (l.text, l.tokens));
    }
    // Teacher forcing through `decode_with` sees the logits greedy decoding saw,
    // and a chooser that ends at once decodes nothing.
    for o in &observations[..3] {
        let l = session.step(o, MAX_ACTION_TOKENS).unwrap();
        let mut rows = Vec::new();
        let forced = session
            .decode_with(o, l.tokens.len(), |t, logits| {
                rows.push(logits.to_vec());
                Some(l.tokens[t.len()])
            })
            .unwrap();
        assert_eq!(forced, l.tokens);
        assert_eq!(rows, l.logits);
        assert!(session.decode_with(o, MAX_ACTION_TOKENS, |_, _| None).unwrap().is_empty());
    }
}

#[test]
fn a_stretched_fit_runs_in_llama_cpp_as_in_candle() {
    let dev = Device::Cpu;
    let mut cfg = ModelConfig::from_file(&common::fixture_dir().join(checkpoint::CONFIG_FILE)).unwrap();
    cfg.mosaic.fit = aerodpo_core::ImageFit::Stretch;
    let vm = init::init(&cfg, 0, &dev).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (model, mmproj) =
        gguf::export(&cfg, &gguf::weights_of(&vm.varmap), dir.path(), gguf::ExportDType::F32).unwrap();
    // The projector says how it takes the mosaic; llama.cpp is then given the stretched square.
    let h = aerodpo_runtime::gguf::GgufHeader::read(&mmproj).unwrap();
    assert_eq!(h.get_str(aerodpo_core::FIT_KEY), Some("stretch"));
    let tok = Tokenizer::from_gguf(&model).unwrap();
    let runner = Gguf::load(&model, &mmproj, common::TEST_THREADS).unwrap();
    let observations = obs::observations(2025, 40, cfg.mosaic.view_size);
    let opts = Numerics { flash_attn: FlashAttention::Off, ..Default::default() };
    let mut session = runner.session_with(cfg.text.context_length as u32, opts).unwrap();
    let r = parity::run(&vm.model, &tok, &mut session, &observations, MAX_ACTION_TOKENS, &dev, |_| {}).unwrap();
    eprintln!("parity, stretched fit: {}", serde_json::to_string(&r).unwrap());
    assert_eq!(r.positions_over_tolerance, 0, "{r:?}");
    assert!(r.passes() && r.distinct_actions >= 2, "{r:?}");
    // The same weights with the padded fit are a different model: candle and
    // llama.cpp would disagree if either side ignored the fit.
    let mut padded = cfg.clone();
    padded.mosaic.fit = aerodpo_core::ImageFit::Pad;
    let o = &observations[0];
    let px = |c: &ModelConfig| aerodpo_trainer::mosaic::preprocess(c, &o.rgb, o.width, o.height).unwrap();
    assert_ne!(px(&cfg), px(&padded));
}
