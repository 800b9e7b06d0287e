//! The llama.cpp policy on the committed random-init fixture: loading, deciding,
//! plain == fast on 200 observations, LoRA adapters, and clear errors for bad inputs.

mod common;

use aerodpo_core::{Decision, DirectionHint, UserTurn};
use aerodpo_runtime::bench::synthetic_observations;
use aerodpo_runtime::gguf::GgufError;
use aerodpo_runtime::llama::{CacheType, DecideError, DecodeMode, FlashAttention, LlamaConfig, LlamaPolicy, LoadError};
use aerodpo_runtime::model_dir::ModelDirError;
use aerodpo_runtime::policy::{Observation, ObservationError, Policy};
use common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashSet;

/// One thread each: tests run in parallel on small CI machines, and ggml's
/// spinning thread pool degrades badly when oversubscribed.
fn cfg(mode: DecodeMode) -> LlamaConfig {
    LlamaConfig { n_threads: Some(1), n_threads_batch: Some(1), mode, ..LlamaConfig::default() }
}

fn load(mode: DecodeMode) -> LlamaPolicy {
    LlamaPolicy::load(&fixture_dir(), &cfg(mode)).unwrap()
}

fn decide(
    p: &mut LlamaPolicy,
    rgb: &[u8],
    w: u32,
    h: u32,
    hint: DirectionHint,
    desc: &str,
) -> Result<Decision, DecideError> {
    let turn = UserTurn::new(hint, desc).unwrap();
    let obs = Observation::new(rgb, w, h, &turn).unwrap();
    p.decide(&obs).map(|o| o.decision)
}

#[test]
fn loads_decides_and_the_output_always_parses() {
    let mut p = load(DecodeMode::Fast);
    assert_eq!(p.summary().architecture, "qwen3");
    assert_eq!(p.summary().projector, "mlp");
    assert!(p.summary().has_chat_template);
    assert_eq!(p.threads(), (1, 1));
    for (i, o) in synthetic_observations(11, 12, 96).iter().enumerate() {
        let turn = UserTurn::new(o.hint, o.description).unwrap();
        let obs = Observation::new(&o.rgb, o.width, o.height, &turn).unwrap();
        if i == 0 {
            // The prompt contract: one ChatML user turn, image first.
            let want = format!(
                "<|im_start|>user\n<__media__>Fly {}and find the target. {}\nAction: <|im_end|>\n<|im_start|>assistant\n",
                o.hint.text(),
                o.description
            );
            assert_eq!(p.prompt_text(&obs).unwrap(), want);
        }
        // The ChatML template is a plain frame: the prompt is assembled without
        // calling it, and is exactly what the template gives.
        assert!(p.uses_template_frame());
        assert_eq!(p.prompt_text(&obs).unwrap(), p.prompt_text_templated(&obs).unwrap());
        let out = p.decide(&obs).unwrap();
        // The tokens spell exactly the decision's text, which the strict parser accepts.
        let text: String = p.last_tokens().iter().map(|&t| String::from_utf8_lossy(&p.piece(t)).into_owned()).collect();
        assert_eq!(text, out.decision.to_string());
        assert_eq!(Decision::parse(&text).unwrap(), out.decision);
        assert_eq!(out.generated_tokens as usize, p.last_tokens().len());
        assert!(out.prompt_tokens > 144, "image tokens + text: {}", out.prompt_tokens);
        assert!(out.timings.total_ms >= out.timings.decode_ms);
        if i > 0 {
            assert!(out.reused_tokens > 0, "the prompt head stays in the KV cache");
        }
    }
}

/// The fast path decides exactly like the plain path (same tokens too) on 200
/// observations, with forced tokens batched and one per call, and with drafts
/// from earlier actions, decoded with the image in one call (the text as input
/// embeddings) and apart from it: 100 as the model stands, 100 with random logit biases
/// on the action tokens so that the random-init model produces varied actions
/// (and drafts are often wrong part of the way).
#[test]
fn fast_path_equals_plain_path_on_200_observations() {
    let mut plain = load(DecodeMode::Plain);
    let no_drafts = |batch_forced| LlamaConfig { batch_forced, action_drafts: 0, ..cfg(DecodeMode::Fast) };
    let mut batched = LlamaPolicy::load(&fixture_dir(), &no_drafts(Some(true))).unwrap();
    let mut single = LlamaPolicy::load(&fixture_dir(), &no_drafts(None)).unwrap();
    let mut drafted = load(DecodeMode::Fast);
    let mut unmerged =
        LlamaPolicy::load(&fixture_dir(), &LlamaConfig { merge_image_text: false, ..cfg(DecodeMode::Fast) }).unwrap();
    assert!(batched.batch_forced() && !single.batch_forced(), "CPU default: one call per token");
    assert!(drafted.merges_text_with_image() && !unmerged.merges_text_with_image());
    let action_tokens: Vec<i32> = plain.action_token_ids();
    assert!(action_tokens.len() >= 11, "digits, space and LAND: {}", action_tokens.len());
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let obs = synthetic_observations(5, 200, 96);
    let mut seen = HashSet::new();
    let (mut lands, mut partly, mut wholly, mut rejected) = (0, 0, 0, 0);
    for (i, o) in obs.iter().enumerate() {
        let bias: Vec<(i32, f32)> = if i < 100 {
            Vec::new()
        } else {
            action_tokens.iter().map(|&t| (t, rng.gen_range(-4.0..4.0f32))).collect()
        };
        for p in [&mut plain, &mut batched, &mut single, &mut drafted, &mut unmerged] {
            p.set_logit_bias(&bias).unwrap();
        }
        let turn = UserTurn::new(o.hint, o.description).unwrap();
        let ob = Observation::new(&o.rgb, o.width, o.height, &turn).unwrap();
        let a = plain.decide(&ob).unwrap();
        let b = batched.decide(&ob).unwrap();
        let c = single.decide(&ob).unwrap();
        let d = drafted.decide(&ob).unwrap();
        let u = unmerged.decide(&ob).unwrap();
        assert_eq!((u.drafted_tokens, u.accepted_draft_tokens), (d.drafted_tokens, d.accepted_draft_tokens));
        for (name, out, p) in
            [("batched", &b, &batched), ("single", &c, &single), ("drafted", &d, &drafted), ("unmerged", &u, &unmerged)]
        {
            assert_eq!(a.decision, out.decision, "observation {i}, {name}");
            assert_eq!(plain.last_tokens(), p.last_tokens(), "observation {i}, {name}");
        }
        // One token per call on the plain path. Batched, the fast path decodes
        // both separators with the digit before them and stops without decoding
        // the last token: six calls for every action; one per call, eight (the
        // call after ` LAND` is skipped).
        assert_eq!(a.decode_calls, a.generated_tokens, "observation {i}");
        assert_eq!(b.decode_calls, 6, "observation {i}: {}", b.decision);
        assert_eq!(c.decode_calls, 8, "observation {i}: {}", c.decision);
        assert_eq!((b.drafted_tokens, c.drafted_tokens), (0, 0));
        // With drafts: never more calls than without, kept ≤ decoded ≤ the action.
        assert!(d.decode_calls <= c.decode_calls, "observation {i}: {} calls", d.decode_calls);
        assert!(d.accepted_draft_tokens <= d.drafted_tokens && d.accepted_draft_tokens <= d.generated_tokens);
        if i > 0 {
            assert!(d.drafted_tokens > 0, "observation {i}: an earlier action is always a draft");
        }
        partly += usize::from(d.accepted_draft_tokens > 0 && d.accepted_draft_tokens < d.generated_tokens);
        wholly += usize::from(d.accepted_draft_tokens == d.generated_tokens);
        rejected += usize::from(d.accepted_draft_tokens < d.drafted_tokens);
        lands += usize::from(a.decision.land);
        seen.insert(a.decision);
    }
    assert!(seen.len() >= 20, "only {} distinct decisions", seen.len());
    assert!(lands > 0 && lands < 200, "LAND in {lands} of 200");
    // Both ways a draft goes were taken: kept whole, and cut where the choice differed.
    assert!(wholly >= 10 && partly >= 10 && rejected >= 10, "whole {wholly}, part {partly}, cut {rejected}");
}

/// A repeated observation is decided from its own earlier action: no decoder
/// call while generating, every action token from the draft, the same decision.
#[test]
fn a_repeated_observation_is_generated_from_its_draft() {
    let mut p = load(DecodeMode::Fast);
    let o = &synthetic_observations(17, 1, 96)[0];
    let turn = UserTurn::new(o.hint, o.description).unwrap();
    let ob = Observation::new(&o.rgb, o.width, o.height, &turn).unwrap();
    let first = p.decide(&ob).unwrap();
    assert_eq!(first.drafted_tokens, 0, "nothing to draft from yet");
    let tokens = p.last_tokens().to_vec();
    let again = p.decide(&ob).unwrap();
    assert_eq!(again.decision, first.decision);
    assert_eq!(p.last_tokens(), tokens.as_slice());
    assert_eq!(again.decode_calls, 0);
    assert_eq!(again.accepted_draft_tokens, again.generated_tokens);
    assert_eq!(again.drafted_tokens, again.generated_tokens);
    // A context that takes 4 tokens per call: the text after the image goes
    // apart from the draft, drafts are cut to fit, the decision is the same.
    let mut small = LlamaPolicy::load(&fixture_dir(), &LlamaConfig { n_batch: 4, ..cfg(DecodeMode::Fast) }).unwrap();
    for step in 0..3 {
        let out = small.decide(&ob).unwrap();
        assert_eq!(out.decision, first.decision, "step {step}");
        assert_eq!(small.last_tokens(), tokens.as_slice(), "step {step}");
        if step > 0 {
            assert!(out.drafted_tokens > 0 && out.decode_calls > 1, "step {step}: {out:?}");
        }
    }
}

#[test]
fn wrong_frames_are_clear_errors_and_the_policy_stays_usable() {
    let mut p = load(DecodeMode::Fast);
    let o = &synthetic_observations(3, 1, 96)[0];
    let turn = UserTurn::new(o.hint, o.description).unwrap();
    let before = decide(&mut p, &o.rgb, 96, 192, o.hint, o.description).unwrap();
    // Bytes that do not match the claimed size.
    let e = Observation::new(&o.rgb[..1000], 96, 192, &turn).unwrap_err();
    assert!(matches!(e, ObservationError::SizeMismatch { want: 55296, got: 1000, .. }), "{e}");
    assert!(Observation::new(&[], 0, 0, &turn).is_err());
    // A well-formed frame of another size than the model was trained on.
    p.set_expected_size(Some((96, 192)));
    let small = vec![0u8; 48 * 96 * 3];
    let e = decide(&mut p, &small, 48, 96, o.hint, o.description).unwrap_err();
    assert!(e.to_string().contains("48×96") && e.to_string().contains("96×192"), "{e}");
    // Nothing was disturbed: the same observation gives the same decision.
    assert_eq!(decide(&mut p, &o.rgb, 96, 192, o.hint, o.description).unwrap(), before);
    let mut plain = load(DecodeMode::Plain);
    assert_eq!(decide(&mut plain, &o.rgb, 96, 192, o.hint, o.description).unwrap(), before);
}

#[test]
fn truncated_and_foreign_files_are_named_errors() {
    // Truncated model.gguf.
    let d = fixture_copy();
    let m = d.path().join("model.gguf");
    let bytes = std::fs::read(&m).unwrap();
    std::fs::write(&m, &bytes[..bytes.len() / 2]).unwrap();
    match LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)) {
        Err(e @ LoadError::ModelDir(ModelDirError::Gguf(GgufError::Truncated { .. }))) => {
            assert!(e.to_string().contains("model.gguf") && e.to_string().contains("truncated"), "{e}");
        }
        other => panic!("expected a truncation error, got {other:?}"),
    }
    // Truncated inside the header.
    std::fs::write(&m, &bytes[..40]).unwrap();
    assert!(matches!(
        LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)),
        Err(LoadError::ModelDir(ModelDirError::Gguf(GgufError::Truncated { .. })))
    ));
    // Not a GGUF at all.
    std::fs::write(&m, b"hello, this is not a model").unwrap();
    assert!(matches!(
        LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)),
        Err(LoadError::ModelDir(ModelDirError::Gguf(GgufError::NotGguf { .. })))
    ));
    // The projector given as the text model, and vice versa.
    std::fs::copy(fixture_dir().join("mmproj.gguf"), &m).unwrap();
    let e = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap_err();
    assert!(matches!(e, LoadError::ModelDir(ModelDirError::WrongKind { .. })), "{e}");
    std::fs::copy(fixture_dir().join("model.gguf"), &m).unwrap();
    std::fs::copy(fixture_dir().join("model.gguf"), d.path().join("mmproj.gguf")).unwrap();
    let e = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap_err();
    assert!(e.to_string().contains("mmproj.gguf") && e.to_string().contains("clip"), "{e}");
    // A missing projector.
    std::fs::remove_file(d.path().join("mmproj.gguf")).unwrap();
    let e = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap_err();
    assert!(matches!(e, LoadError::ModelDir(ModelDirError::Missing { file: "mmproj.gguf", .. })), "{e}");
    // And the process is intact: the real fixture still loads and decides.
    let mut p = load(DecodeMode::Fast);
    let o = &synthetic_observations(4, 1, 96)[0];
    decide(&mut p, &o.rgb, 96, 192, o.hint, o.description).unwrap();
}

#[test]
fn a_projector_for_another_text_width_is_rejected() {
    let d = fixture_copy();
    // Keep the first 32 output rows of the projector's last layer: a valid
    // projector for a 32-wide text model.
    rewrite_gguf(&fixture_dir().join("mmproj.gguf"), &d.path().join("mmproj.gguf"), |t, data| match t.name.as_str() {
        "mm.2.weight" => (vec![t.dims[0], 32], data[..(t.dims[0] * 32) as usize].to_vec()),
        "mm.2.bias" => (vec![32], data[..32].to_vec()),
        _ => (t.dims.clone(), data),
    });
    match LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)) {
        Err(e @ LoadError::ModelDir(ModelDirError::MmprojMismatch { mmproj_embd: 32, n_embd: 64, .. })) => {
            assert!(e.to_string().contains("another text model"), "{e}");
        }
        other => panic!("expected a projector mismatch, got {other:?}"),
    }
    // The rewrite itself is faithful: without the edit the copy loads.
    rewrite_gguf(&fixture_dir().join("mmproj.gguf"), &d.path().join("mmproj.gguf"), |t, data| (t.dims.clone(), data));
    LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap();
}

#[test]
fn lora_adapters_load_apply_and_mismatches_are_rejected() {
    let obs = synthetic_observations(9, 12, 96);
    let decisions = |p: &mut LlamaPolicy| -> Vec<Decision> {
        obs.iter().map(|o| decide(p, &o.rgb, 96, 192, o.hint, o.description).unwrap()).collect()
    };
    let base = decisions(&mut load(DecodeMode::Fast));
    let targets = block_weights("ffn_down.weight");
    assert_eq!(targets.len(), 2);

    // A zero-initialised adapter (lora_b = 0) changes nothing.
    let d = fixture_copy();
    write_lora(&d.path().join("adapter.gguf"), "qwen3", &targets, 8, |_| 0.0);
    let mut p = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap();
    assert_eq!(p.files().adapters.len(), 1);
    assert_eq!(p.files().adapters[0].scale, 1.0);
    assert_eq!(decisions(&mut p), base);
    drop(p);

    // A strong adapter changes decisions at scale 1, and none at scale 0.
    write_lora(&d.path().join("adapter.gguf"), "qwen3", &targets, 8, |i| ((i * 13 % 7) as f32 - 3.0) * 2.0);
    let strong = decisions(&mut LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap());
    assert_ne!(strong, base, "the adapter had no effect");
    let mut c = cfg(DecodeMode::Fast);
    c.adapter_scales.insert("adapter.gguf".into(), 0.0);
    assert_eq!(decisions(&mut LlamaPolicy::load(d.path(), &c).unwrap()), base);
    // The same through model.toml.
    std::fs::write(d.path().join("model.toml"), "name = \"t\"\n[adapter_scales]\n\"adapter.gguf\" = 0.0\n").unwrap();
    assert_eq!(decisions(&mut LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap()), base);
    std::fs::remove_file(d.path().join("model.toml")).unwrap();
    // A scale for an adapter that is not there.
    let mut c = cfg(DecodeMode::Fast);
    c.adapter_scales.insert("adapter-x.gguf".into(), 1.0);
    assert!(matches!(LlamaPolicy::load(d.path(), &c), Err(LoadError::ModelDir(ModelDirError::UnknownAdapter { .. }))));

    // An adapter for another architecture.
    write_lora(&d.path().join("adapter.gguf"), "llama", &targets, 8, |_| 0.0);
    let e = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap_err();
    assert!(matches!(e, LoadError::ModelDir(ModelDirError::AdapterMismatch { .. })), "{e}");
    assert!(e.to_string().contains("\"llama\""), "{e}");
    // An adapter for a base of another width.
    let wide: Vec<(String, u64, u64)> = targets.iter().map(|(n, i, o)| (n.clone(), i * 2, *o)).collect();
    write_lora(&d.path().join("adapter.gguf"), "qwen3", &wide, 8, |_| 0.0);
    let e = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap_err();
    assert!(e.to_string().contains("input width 320") && e.to_string().contains("ffn_down"), "{e}");
    // An adapter for tensors the base does not have.
    write_lora(&d.path().join("adapter.gguf"), "qwen3", &[("blk.9.attn_q.weight".into(), 64, 64)], 8, |_| 0.0);
    let e = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap_err();
    assert!(e.to_string().contains("blk.9.attn_q.weight"), "{e}");
    // Two adapters are applied together, each with its scale: with the second
    // at scale 0 the first acts alone, and both at once differ from either alone.
    write_lora(&d.path().join("adapter.gguf"), "qwen3", &targets, 8, |i| ((i * 13 % 7) as f32 - 3.0) * 2.0);
    write_lora(&d.path().join("adapter-2.gguf"), "qwen3", &targets, 8, |i| ((i * 5 % 11) as f32 - 5.0) * 0.8);
    let pair = |a: f32, b: f32| {
        let mut c = cfg(DecodeMode::Fast);
        c.adapter_scales.insert("adapter.gguf".into(), a);
        c.adapter_scales.insert("adapter-2.gguf".into(), b);
        let mut p = LlamaPolicy::load(d.path(), &c).unwrap();
        assert_eq!(p.files().adapters.len(), 2);
        decisions(&mut p)
    };
    assert_eq!(pair(1.0, 0.0), strong);
    let (second, both) = (pair(0.0, 1.0), pair(1.0, 1.0));
    assert!(second != base && second != strong, "the second adapter alone");
    assert!(both != strong && both != second, "both adapters at once");
}

/// An adapter of the token embeddings is refused by name before llama.cpp
/// sees it (llama.cpp aborts the process in the graph on a malformed one, and
/// the fast path feeds text as rows of the unadapted table).
#[test]
fn an_adapter_of_the_token_embeddings_is_refused_by_name() {
    let h = aerodpo_runtime::gguf::GgufHeader::read(&fixture_dir().join("model.gguf")).unwrap();
    let te = h.tensor("token_embd.weight").unwrap();
    let d = fixture_copy();
    write_lora(
        &d.path().join("adapter.gguf"),
        "qwen3",
        &[("token_embd.weight".into(), te.dims[0], te.dims[1])],
        4,
        |_| 0.1,
    );
    let e = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap_err();
    assert!(matches!(e, LoadError::ModelDir(ModelDirError::AdapterMismatch { .. })), "{e}");
    assert!(e.to_string().contains("token embeddings (token_embd.weight)"), "{e}");
    // The directory without it loads and merges.
    std::fs::remove_file(d.path().join("adapter.gguf")).unwrap();
    assert!(LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap().merges_text_with_image());
}

/// The fast path's automaton admits exactly the tokens llama.cpp's grammar
/// sampler admits among the canonical candidates, at every step of several
/// texts — which is also why the plain path may apply the grammar to those
/// candidates only.
#[test]
fn automaton_admits_exactly_what_the_llama_grammar_admits() {
    let p = load(DecodeMode::Plain);
    for text in ["94 88 88 LAND", "09 49 00", "98 00 98 LAND", "00 99", "90 89 19", "42 11 98"] {
        // The canonical spelling (the table spells any digits, valid bins or not).
        let toks = p.canonical_spelling(text).unwrap();
        let valid = (0..=text.len())
            .rev()
            .find(|&k| aerodpo_runtime::action_tokens::is_action_prefix(&text.as_bytes()[..k]))
            .unwrap();
        let mut end = 0usize;
        let mut bounds = vec![0usize];
        for &t in &toks {
            end += p.piece(t).len();
            bounds.push(end);
        }
        for (k, &end) in bounds.iter().enumerate() {
            if end > valid {
                break;
            }
            let prefix = &text[..end];
            let auto = p.automaton_allowed(prefix).unwrap();
            let cand = p.canonical_candidates(prefix).unwrap();
            let gram: Vec<i32> =
                p.grammar_allowed(&toks[..k]).unwrap().into_iter().filter(|t| cand.contains(t)).collect();
            assert_eq!(auto, gram, "after {prefix:?}");
            assert!(!gram.is_empty(), "after {prefix:?}");
        }
        if valid < text.len() {
            // The next character of `text` is admitted by neither.
            assert!(p.automaton_allowed(&text[..valid + 1]).is_none());
        }
    }
    // After the bins: end of generation or ` LAND` in one token; a lone space is
    // no candidate (the tokenizer never ends the bins that way).
    let after = p.automaton_allowed("42 11 98").unwrap();
    let pieces: Vec<String> = after.iter().map(|&t| String::from_utf8_lossy(&p.piece(t)).into_owned()).collect();
    assert!(pieces.iter().any(|s| s == " LAND"), "{pieces:?}");
    assert!(!pieces.iter().any(|s| s == " "), "{pieces:?}");
    // Separators are the only candidate after two digits.
    let sep = p.automaton_allowed("42").unwrap();
    assert_eq!(sep.len(), 1);
    assert_eq!(p.piece(sep[0]), b" ");
}

/// The canonical table spells every action text exactly as llama.cpp's
/// tokenizer does: all (forward, down) and all (down, yaw) pairs, with and
/// without ` LAND` (the third bin varied), and it spells each in one way only.
#[test]
fn canonical_spelling_is_the_tokenizers_on_every_bin_pair() {
    let p = load(DecodeMode::Fast);
    let model = p.model().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let mut n = 0;
    for a in 0..99u8 {
        for b in 0..99u8 {
            let c = rng.gen_range(0..99u8);
            let land = rng.gen_bool(0.5);
            for bins in [(a, b, c), (c, a, b)] {
                let d = Decision { bins: aerodpo_core::ActionBins::new(bins.0, bins.1, bins.2).unwrap(), land };
                let text = d.to_string();
                let want = model.tokenize(&text, false, false);
                assert_eq!(p.canonical_spelling(&text).as_deref(), Some(&want[..]), "{text:?}");
                n += 1;
            }
        }
    }
    assert_eq!(n, 2 * 99 * 99);
    // The byte-fallback spellings exist in the vocabulary but are no candidates.
    let all_spaces: Vec<i32> = p.model().tokens(true).filter(|(_, pc)| pc == b" ").map(|(t, _)| t).collect();
    assert!(all_spaces.len() >= 2, "the fixture has a second spelling of the space: {all_spaces:?}");
    let canon: Vec<i32> = p.action_token_ids();
    assert_eq!(all_spaces.iter().filter(|t| canon.contains(t)).count(), 1);
}

/// A warm-up decides on a grey mosaic and leaves no draft behind; an empty
/// mosaic or description is an error and the policy stays usable.
/// Flash attention and the KV cache types are the context's: every combination
/// llama.cpp runs loads, decides validly and keeps fast == plain; those it cannot
/// run are named setting errors before any context is made. (The fixture's
/// heads are 16 wide: with flash attention no block-quantized cache fits them.)
#[test]
fn attention_and_kv_cache_types_load_and_decide() {
    let obs = synthetic_observations(17, 12, 96);
    for (fa, k, v) in [
        (FlashAttention::Off, CacheType::F16, CacheType::F16),
        (FlashAttention::Off, CacheType::Q8_0, CacheType::F32),
        (FlashAttention::On, CacheType::F32, CacheType::Bf16),
        (FlashAttention::Auto, CacheType::F16, CacheType::F32),
    ] {
        let with = |mode| LlamaConfig { flash_attn: fa, cache_type_k: k, cache_type_v: v, ..cfg(mode) };
        let mut plain = LlamaPolicy::load(&fixture_dir(), &with(DecodeMode::Plain)).unwrap();
        let mut fast = LlamaPolicy::load(&fixture_dir(), &with(DecodeMode::Fast)).unwrap();
        for (i, o) in obs.iter().enumerate() {
            let turn = UserTurn::new(o.hint, o.description).unwrap();
            let ob = Observation::new(&o.rgb, o.width, o.height, &turn).unwrap();
            let a = plain.decide(&ob).unwrap();
            let b = fast.decide(&ob).unwrap();
            assert_eq!(a.decision, b.decision, "{fa:?} {k:?}/{v:?}, observation {i}");
            assert_eq!(plain.last_tokens(), fast.last_tokens(), "{fa:?} {k:?}/{v:?}, observation {i}");
        }
    }
    for (fa, k, v, want) in [
        (FlashAttention::Off, CacheType::F16, CacheType::Q8_0, "a q8_0 V cache needs flash attention"),
        (FlashAttention::On, CacheType::Q8_0, CacheType::F16, "a q8_0 K cache needs heads of a multiple of 32"),
        (FlashAttention::Auto, CacheType::F16, CacheType::Q4_0, "a q4_0 V cache needs heads of a multiple of 32"),
    ] {
        let bad = LlamaConfig { flash_attn: fa, cache_type_k: k, cache_type_v: v, ..cfg(DecodeMode::Fast) };
        match LlamaPolicy::load(&fixture_dir(), &bad) {
            Err(LoadError::Config(m)) => {
                assert!(m.contains(want) && (fa == FlashAttention::Off || m.contains("has 16")), "{m}")
            }
            Err(e) => panic!("{fa:?} {k:?}/{v:?}: expected a setting error, got {e}"),
            Ok(_) => panic!("{fa:?} {k:?}/{v:?} loaded"),
        }
    }
    // Nothing was left half-made: the next load decides.
    let mut p = load(DecodeMode::Fast);
    let o = &obs[0];
    assert!(decide(&mut p, &o.rgb, o.width, o.height, o.hint, o.description).is_ok());
}

#[test]
fn a_warm_up_decides_and_leaves_no_draft() {
    let mut p = load(DecodeMode::Fast);
    let ms = p.warm_up(2, 96, 192, "a red water tower").unwrap();
    assert_eq!(ms.len(), 2);
    assert!(ms.iter().all(|&t| t > 0.0 && t.is_finite()), "{ms:?}");
    let o = &synthetic_observations(4, 1, 96)[0];
    let turn = UserTurn::new(o.hint, o.description).unwrap();
    let ob = Observation::new(&o.rgb, o.width, o.height, &turn).unwrap();
    let first = p.decide(&ob).unwrap();
    assert_eq!(first.drafted_tokens, 0, "the warm-up's actions are forgotten");
    assert!(p.warm_up(1, 0, 192, "a red water tower").is_err());
    assert!(p.warm_up(1, 96, 192, "   ").is_err(), "an empty description");
    assert_eq!(p.decide(&ob).unwrap().decision, first.decision);
    assert!(p.warm_up(0, 96, 192, "a red water tower").unwrap().is_empty());
}

/// The fixture's copy whose projector declares `aerodpo.image_fit = fit`.
fn fixture_with_fit(fit: &'static str) -> tempfile::TempDir {
    let d = fixture_copy();
    let kvs = [(aerodpo_core::FIT_KEY, Kv::Str(fit))];
    rewrite_gguf_with(&fixture_dir().join("mmproj.gguf"), &d.path().join("mmproj.gguf"), &kvs, |t, data| {
        (t.dims.clone(), data)
    });
    d
}

#[test]
fn a_stretch_projector_is_given_the_mosaic_stretched_to_its_square() {
    let d = fixture_with_fit("stretch");
    let mut plain = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Plain)).unwrap();
    let mut fast = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap();
    assert_eq!(plain.summary().image_fit, aerodpo_core::ImageFit::Stretch);
    assert_eq!(plain.summary().image_size, 192);
    // The same weights without the key: llama.cpp pads the mosaic, and uses a square as it is.
    let mut padded = load(DecodeMode::Plain);
    assert_eq!(padded.summary().image_fit, aerodpo_core::ImageFit::Pad);
    let mut fit_matters = false;
    for o in synthetic_observations(7, 12, 96) {
        let sq = aerodpo_core::ImageFit::Stretch.apply(&o.rgb, 96, 192, 192).unwrap().rgb;
        let want = decide(&mut padded, &sq, 192, 192, o.hint, o.description).unwrap();
        assert_eq!(decide(&mut plain, &o.rgb, 96, 192, o.hint, o.description).unwrap(), want);
        assert_eq!(decide(&mut fast, &o.rgb, 96, 192, o.hint, o.description).unwrap(), want);
        fit_matters |= decide(&mut padded, &o.rgb, 96, 192, o.hint, o.description).unwrap() != want;
    }
    assert!(fit_matters, "padding and stretching gave the same decision on every observation");
    // A frame that does not stretch to the square by whole pixels is named, and the policy stays usable.
    let o = &synthetic_observations(8, 1, 96)[0];
    let before = decide(&mut fast, &o.rgb, 96, 192, o.hint, o.description).unwrap();
    let odd = vec![90u8; 80 * 160 * 3];
    let e = decide(&mut fast, &odd, 80, 160, o.hint, o.description).unwrap_err();
    assert!(matches!(e, DecideError::Fit(_)) && e.to_string().contains("80×160"), "{e}");
    assert_eq!(decide(&mut fast, &o.rgb, 96, 192, o.hint, o.description).unwrap(), before);
}

#[test]
fn an_unknown_image_fit_is_refused_by_name() {
    let d = fixture_with_fit("fill");
    let e = LlamaPolicy::load(d.path(), &cfg(DecodeMode::Fast)).unwrap_err();
    assert!(matches!(e, LoadError::ModelDir(ModelDirError::WrongKind { .. })), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("mmproj.gguf") && msg.contains("aerodpo.image_fit") && msg.contains("\"fill\""), "{msg}");
}
