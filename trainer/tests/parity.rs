//! candle vs llama.cpp on the committed fixture: logits at the action positions
//! agree within 1e-2 relative (llama.cpp's CPU GELU uses fp16 tables and its
//! attention may run in f16), and grammar-constrained greedy action texts are
//! identical on at least 99 % of 200 seeded observations.
//!
//! The observations are synthetic mosaics (see `aerodpo_trainer::obs`); they
//! should become world renders once the world crate can be depended on.

mod common;

use aerodpo_trainer::decode::constrained_argmax;
use aerodpo_trainer::infer::{continuation_logits, greedy, prepare, relative_error};
use aerodpo_trainer::llama::{Runner, Tokenizer, DEFAULT_THREADS};
use aerodpo_trainer::{checkpoint, gguf, init, obs, ModelConfig, MAX_ACTION_TOKENS};
use candle_core::Device;

/// The documented tolerance: `max |Δlogit| / max |logit|` per position.
const REL_TOL: f32 = 1e-2;
const OBSERVATIONS: usize = 200;

#[test]
fn candle_matches_llama_cpp_on_200_observations() {
    let dir = common::fixture_dir();
    let dev = Device::Cpu;
    let cfg = ModelConfig::from_file(&dir.join(checkpoint::CONFIG_FILE)).unwrap();
    // The fixture is `init --seed 0` (checked byte for byte in tests/fixture.rs).
    let vm = init::init(&cfg, 0, &dev).unwrap();
    let tok = Tokenizer::from_gguf(&dir.join(gguf::MODEL_FILE)).unwrap();
    let runner = Runner::load(&dir.join(gguf::MODEL_FILE), &dir.join(gguf::MMPROJ_FILE), DEFAULT_THREADS).unwrap();
    let mut session = runner.session(cfg.text.context_length as u32).unwrap();

    let mut worst = 0f32;
    let mut same_text = 0usize;
    let mut same_first = 0usize;
    let mut distinct = std::collections::BTreeSet::new();
    for (i, o) in obs::observations(2024, OBSERVATIONS, cfg.mosaic.view_size).iter().enumerate() {
        let l = session.step(o, MAX_ACTION_TOKENS).unwrap();
        distinct.insert(l.text.clone());
        // Teacher-forced candle logits at the positions llama.cpp decoded.
        let (pixels, prompt) = prepare(&vm.model, &tok, o, &dev).unwrap();
        assert_eq!(l.chunk_tokens, (prompt.prefix.clone(), prompt.suffix.clone()), "observation {i}");
        let c = continuation_logits(&vm.model, &pixels, &prompt, &l.tokens).unwrap();
        assert_eq!(c.len(), l.logits.len());
        for (k, (a, b)) in c.iter().zip(&l.logits).enumerate() {
            let e = relative_error(a, b);
            assert!(e <= REL_TOL, "observation {i}, action token {k}: relative logit error {e}");
            worst = worst.max(e);
        }
        // candle's greedy text equals llama.cpp's exactly when, at every step of
        // llama.cpp's decode, candle's grammar-constrained argmax picks the same
        // token (greedy decoding is a function of the prefix).
        let mut text = Vec::new();
        let mut agree = true;
        for (k, row) in c.iter().enumerate() {
            let pick = constrained_argmax(row, &text, |t| tok.piece(t).to_vec(), |t| tok.is_eog(t));
            if k == 0 {
                same_first += usize::from(pick == Some(l.tokens[0]));
            }
            if pick != Some(l.tokens[k]) {
                agree = false;
                break;
            }
            text.extend_from_slice(tok.piece(l.tokens[k]));
        }
        same_text += usize::from(agree);
        // The incremental candle decoder itself, on a few observations.
        if i < 5 {
            let c_step = greedy(&vm.model, &tok, o, MAX_ACTION_TOKENS, &dev).unwrap();
            assert_eq!(c_step.text, l.text, "observation {i}");
            assert_eq!(c_step.tokens, l.tokens, "observation {i}");
        }
    }
    eprintln!(
        "parity: worst relative logit error {worst:.2e}; identical action text {same_text}/{OBSERVATIONS}; \
         first token {same_first}/{OBSERVATIONS}; {} distinct actions",
        distinct.len()
    );
    // The inputs must matter, or agreement would say little.
    assert!(distinct.len() >= 4, "only {} distinct actions: {distinct:?}", distinct.len());
    assert!(same_text * 100 >= OBSERVATIONS * 99, "only {same_text}/{OBSERVATIONS} action texts identical");
    assert!(same_first * 100 >= OBSERVATIONS * 99);
}
