//! The committed init fixture: reproducible byte for byte, loadable by llama.cpp,
//! and tokenized/templated the way the runtime expects.

mod common;

use aerodpo_core::{Decision, DirectionHint, UserTurn};
use aerodpo_trainer::llama::{Gguf, Tokenizer};
use aerodpo_trainer::{gguf, init, obs, vocab, ModelConfig};
use candle_core::Device;

#[test]
fn fixture_is_what_init_seed_0_produces() {
    let dir = common::fixture_dir();
    let cfg = ModelConfig::from_file(&dir.join("config.toml")).unwrap();
    let fresh = tempfile::tempdir().unwrap();
    let vm = init::init(&cfg, 0, &Device::Cpu).unwrap();
    gguf::export(&cfg, &gguf::weights_of(&vm.varmap), fresh.path(), gguf::ExportDType::F32).unwrap();
    let mut total = 0;
    for f in [gguf::MODEL_FILE, gguf::MMPROJ_FILE] {
        let a = std::fs::read(dir.join(f)).unwrap();
        let b = std::fs::read(fresh.path().join(f)).unwrap();
        assert!(a == b, "{f} differs from `init --seed 0` ({} vs {} bytes)", a.len(), b.len());
        total += a.len();
    }
    // The config is the one in configs/fixture.toml.
    let shipped = ModelConfig::from_file(&common::repo().join("configs").join("fixture.toml")).unwrap();
    assert_eq!(cfg, shipped);
    assert!(total < 2_000_000, "fixture is {total} bytes");
    // Another seed gives other weights.
    let other = init::init(&cfg, 1, &Device::Cpu).unwrap();
    let a = gguf::weights_of(&vm.varmap)["token_embd.weight"].to_vec2::<f32>().unwrap();
    let b = gguf::weights_of(&other.varmap)["token_embd.weight"].to_vec2::<f32>().unwrap();
    assert_ne!(a, b);
}

#[test]
fn tokenizer_and_template_come_from_llama_cpp() {
    let tok = Tokenizer::from_gguf(&common::fixture_dir().join(gguf::MODEL_FILE)).unwrap();
    assert_eq!(tok.len(), vocab::vocab_size());
    let turn = UserTurn::new(DirectionHint::ForwardLeft, "a red cylindrical water tank on a rooftop").unwrap();
    let prompt = tok.chat_prompt(&turn).unwrap();
    assert_eq!(
        prompt,
        "<|im_start|>user\n<__media__>Fly forward-left and find the target. a red cylindrical water tank on a \
         rooftop\nAction: <|im_end|>\n<|im_start|>assistant\n"
    );
    // Chat markers are single control tokens.
    assert_eq!(tok.tokenize("<|im_start|>", true), vec![2]);
    assert_eq!(tok.tokenize("<|im_end|>", true), vec![vocab::IM_END_ID]);
    assert!(tok.is_eog(vocab::IM_END_ID));
    assert!(tok.piece(2).is_empty());
    let p = tok.prompt_tokens(&turn).unwrap();
    assert_eq!(p.prefix[0], 2);
    let mut tail = vec![vocab::IM_END_ID];
    tail.extend(tok.tokenize("\n", false));
    tail.push(2);
    tail.extend(tok.tokenize("assistant\n", false));
    assert!(p.suffix.ends_with(&tail), "{:?} does not end with {tail:?}", p.suffix);
    assert_eq!(p.prefix, [&[2][..], &tok.tokenize("user\n", false)].concat());
    // Whole words are single tokens; an action is eight tokens, " LAND" one more.
    assert_eq!(tok.tokenize("Fly", false).len(), 1);
    assert_eq!(tok.tokenize(" rooftop", false).len(), 1);
    let a = tok.tokenize("12 34 56", false);
    assert_eq!(a.len(), 8);
    assert_eq!(tok.tokenize("12 34 56 LAND", false).len(), 9);
    let text: Vec<u8> = a.iter().flat_map(|&t| tok.piece(t).to_vec()).collect();
    assert_eq!(text, b"12 34 56");
    // Unknown characters fall back to byte tokens instead of failing.
    let u = tok.tokenize("ü€", false);
    assert_eq!(u.len(), 5);
    // Building the vocabulary from the config gives the same ids.
    let cfg = ModelConfig::from_file(&common::fixture_dir().join("config.toml")).unwrap();
    let t2 = Tokenizer::for_config(&cfg).unwrap();
    assert_eq!(t2.prompt_tokens(&turn).unwrap(), p);
}

#[test]
fn fixture_decodes_an_image_step_in_llama_cpp() {
    let dir = common::fixture_dir();
    let cfg = ModelConfig::from_file(&dir.join("config.toml")).unwrap();
    let runner = Gguf::load(&dir.join(gguf::MODEL_FILE), &dir.join(gguf::MMPROJ_FILE), common::TEST_THREADS).unwrap();
    let mut s = runner.session(cfg.text.context_length as u32).unwrap();
    let tok = Tokenizer::from_gguf(&dir.join(gguf::MODEL_FILE)).unwrap();
    for o in obs::observations(3, 3, cfg.mosaic.view_size) {
        let step = s.step(&o, aerodpo_trainer::MAX_ACTION_TOKENS).unwrap();
        let d: Decision = step.text.parse().unwrap_or_else(|e| panic!("{:?}: {e}", step.text));
        assert_eq!(d.to_string(), step.text);
        // mtmd puts the image where the trainer does, with the trainer's tokens around it.
        assert_eq!(step.layout.1, cfg.image_tokens());
        let p = tok.prompt_tokens(&UserTurn::new(o.hint, &o.description).unwrap()).unwrap();
        assert_eq!(step.chunk_tokens, (p.prefix, p.suffix));
    }
}
