//! The action grammar, run by llama.cpp's own grammar engine over the tiny
//! model's vocabulary, admits exactly what `Decision::parse` accepts.
//!
//! A text is fed token by token (llama.cpp's tokenization of it): each token
//! must survive the grammar sampler's mask before it is accepted, and at the
//! end the end-of-generation token must be allowed (the text is complete).

use aerodpo_core::grammar::{action_gbnf, ACTION_GBNF_ROOT};
use aerodpo_core::{ActionBins, Decision};
use aerodpo_tests::tiny_fixture_dir;
use llama_cpp_2::llama_backend::LlamaBackend;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::LlamaModel;
use llama_cpp_2::sampling::LlamaSampler;
use llama_cpp_2::token::data::LlamaTokenData;
use llama_cpp_2::token::data_array::LlamaTokenDataArray;
use llama_cpp_2::token::LlamaToken;
use proptest::prelude::*;
use std::sync::OnceLock;

struct Vocab {
    _backend: LlamaBackend,
    model: LlamaModel,
}

fn vocab() -> &'static Vocab {
    static V: OnceLock<Vocab> = OnceLock::new();
    V.get_or_init(|| {
        let mut backend = LlamaBackend::init().expect("llama backend");
        backend.void_logs();
        let path = tiny_fixture_dir().join("model.gguf");
        let params = LlamaModelParams::default().with_vocab_only(true);
        let model = LlamaModel::load_from_file(&backend, &path, &params)
            .unwrap_or_else(|e| panic!("loading {}: {e}", path.display()));
        Vocab { _backend: backend, model }
    })
}

/// Whether llama.cpp's grammar engine lets `token` through in the sampler's state.
fn allowed(sampler: &mut LlamaSampler, token: LlamaToken) -> bool {
    let mut arr = LlamaTokenDataArray::new(vec![LlamaTokenData::new(token, 0.0, 0.0)], false);
    sampler.apply(&mut arr);
    arr.data[0].logit() != f32::NEG_INFINITY
}

/// True when llama.cpp's grammar admits `text` as a complete output.
fn llama_accepts(text: &str) -> bool {
    let v = vocab();
    let mut g = LlamaSampler::grammar(&v.model, action_gbnf(), ACTION_GBNF_ROOT).expect("llama.cpp parses the grammar");
    let vocab = v.model.vocab();
    for tok in vocab.tokenize(text.as_bytes(), false, false) {
        if !allowed(&mut g, tok) {
            return false;
        }
        g.accept(tok);
    }
    allowed(&mut g, vocab.eos())
}

#[test]
fn llama_grammar_accepts_a_sweep_of_valid_texts() {
    // All 99 values on every axis position, with and without LAND.
    for b in 0..=98u8 {
        for (f, d, y) in [(b, 49, 49), (0, b, 98), (98, 0, b), (b, b, b)] {
            for land in [false, true] {
                let t = Decision { bins: ActionBins::new(f, d, y).unwrap(), land }.to_string();
                assert!(llama_accepts(&t), "llama.cpp rejects valid {t:?}");
            }
        }
    }
}

#[test]
fn llama_grammar_rejects_the_invalid_corpus() {
    for t in [
        "",
        "00",
        "00 00",
        "00 00 0",
        "00 00 00 ",
        "00 00 00 LAN",
        "00 00 00 LANDX",
        "99 00 00",
        "00 99 00",
        "00 00 99",
        "000 00 00",
        "00  00 00",
        "00 00 00\n",
        "-1 00 00",
        "1.5 00 00",
        "NaN 00 00",
        "00 00 00 land",
        "00 00 00 00",
        "00,00,00",
        "LAND",
        " LAND",
        "00 00 00 LAND LAND",
        "00 00 00LAND",
    ] {
        assert!(Decision::parse(t).is_err(), "parser accepts {t:?}");
        assert!(!llama_accepts(t), "llama.cpp accepts invalid {t:?}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1500))]
    #[test]
    fn llama_grammar_equals_parser(s in "[0-9 LANDX9]{0,14}") {
        prop_assert_eq!(llama_accepts(&s), Decision::parse(&s).is_ok(), "disagree on {:?}", s);
    }
}
