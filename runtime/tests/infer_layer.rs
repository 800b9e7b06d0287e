//! The inference layer on its own: objects dropped in every order a user can
//! write (checked by glibc's heap checks in a child process), teacher-forced
//! scores against the decoder's logits, and named errors for bad files.

mod common;

use aerodpo_core::grammar::{action_gbnf, ACTION_GBNF_ROOT};
use aerodpo_core::UserTurn;
use aerodpo_runtime::bench::synthetic_observations;
use aerodpo_runtime::infer::{image_marker, InferError, Model, ModelParams, Sampler, Session, SessionParams};
use common::*;
use std::path::Path;

const CHILD: &str = "AERODPO_INFER_DROP_CHILD";

/// The observation's mosaic as the fixture's projector takes it.
fn fitted(dir: &Path, rgb: &[u8]) -> (Vec<u8>, u32, u32) {
    let h = aerodpo_runtime::gguf::GgufHeader::read(&dir.join("mmproj.gguf")).unwrap();
    let (fit, size) = aerodpo_runtime::model_dir::projector_fit(&h).unwrap();
    let f = fit.apply(rgb, 96, 192, size).unwrap();
    (f.rgb.into_owned(), f.width, f.height)
}

fn params() -> SessionParams {
    SessionParams { n_ctx: 512, n_batch: 512, n_threads: 1, n_threads_batch: 1, ..SessionParams::default() }
}

/// One object graph (model, adapter, session, sampler, tokenized chunks),
/// used once and dropped in the order `order` names (a permutation of 0..5).
fn build_and_drop(dir: &Path, order: &[usize]) {
    let model = Model::load(&dir.join("model.gguf"), &ModelParams::default()).unwrap();
    let adapter = model.adapter(&dir.join("adapter.gguf")).unwrap();
    let mut session = Session::new(&model, &dir.join("mmproj.gguf"), &[(adapter.clone(), 0.5)], &params()).unwrap();
    let sampler = Sampler::grammar(&model, action_gbnf(), ACTION_GBNF_ROOT, &[], true).unwrap();
    let o = &synthetic_observations(3, 1, 96)[0];
    let turn = UserTurn::new(o.hint, o.description).unwrap();
    let prompt = model.chat_prompt(&turn.with_image_marker(image_marker()).unwrap()).unwrap();
    let (rgb, w, h) = fitted(dir, &o.rgb);
    let chunks = session.tokenize(&prompt, true, Some((&rgb, w, h))).unwrap();
    session.eval_chunks(&chunks, 0, true).unwrap();
    assert_eq!(session.logits(-1).unwrap().len(), model.n_vocab());
    let mut slots: Vec<Option<Box<dyn std::any::Any>>> = vec![
        Some(Box::new(model)),
        Some(Box::new(adapter)),
        Some(Box::new(session)),
        Some(Box::new(sampler)),
        Some(Box::new(chunks)),
    ];
    for &i in order {
        drop(slots[i].take());
    }
}

fn permutations(n: usize) -> Vec<Vec<usize>> {
    if n == 0 {
        return vec![Vec::new()];
    }
    let mut out = Vec::new();
    for p in permutations(n - 1) {
        for at in 0..=p.len() {
            let mut q = p.clone();
            q.insert(at, n - 1);
            out.push(q);
        }
    }
    out
}

fn fixture_with_adapter() -> tempfile::TempDir {
    let d = fixture_copy();
    let targets = block_weights("ffn_down.weight");
    write_lora(&d.path().join("adapter.gguf"), "qwen3", &targets, 8, |i| ((i * 13 % 7) as f32 - 3.0) * 0.5);
    d
}

/// Every drop order of model, adapter, session, sampler and chunks (120 of
/// them) runs clean in a child process under glibc's heap consistency checks:
/// `MALLOC_CHECK_=3` (with glibc's malloc debugging library preloaded where
/// the system has it, as glibc ≥ 2.34 needs) aborts on a double free or a
/// corrupted chunk, and `MALLOC_PERTURB_` fills freed memory, so a use after
/// free reads garbage and the asserts on the logits fail.
#[test]
fn every_drop_order_is_clean_under_the_allocators_checks() {
    if let Ok(dir) = std::env::var(CHILD) {
        for order in permutations(5) {
            build_and_drop(Path::new(&dir), &order);
        }
        return;
    }
    let d = fixture_with_adapter();
    let mut cmd = std::process::Command::new(std::env::current_exe().unwrap());
    cmd.args(["--exact", "every_drop_order_is_clean_under_the_allocators_checks", "--nocapture", "--test-threads=1"])
        .env(CHILD, d.path())
        .env("MALLOC_CHECK_", "3")
        .env("MALLOC_PERTURB_", "165");
    let debug = ["/lib/x86_64-linux-gnu/libc_malloc_debug.so.0", "/lib/aarch64-linux-gnu/libc_malloc_debug.so.0"];
    if let Some(lib) = debug.iter().find(|p| Path::new(p).is_file()) {
        cmd.env("LD_PRELOAD", lib);
    }
    let out = cmd.output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{:?}\n{text}", out.status);
    assert!(text.contains("1 passed"), "{text}");
    assert_eq!(permutations(5).len(), 120);
}

/// Teacher-forced log-probabilities equal the log-softmax of the logits the
/// decoder gives when the same tokens are decoded one by one, and scoring
/// leaves the cache holding the prompt only (a second score is identical).
#[test]
fn scores_are_the_log_softmax_of_one_by_one_decoding() {
    let dir = fixture_dir();
    let model = Model::load(&dir.join("model.gguf"), &ModelParams::default()).unwrap();
    let mut s = Session::new(&model, &dir.join("mmproj.gguf"), &[], &params()).unwrap();
    let texts: Vec<Vec<i32>> = ["12 49 49", "00 49 49 LAND", "98 00 98"]
        .iter()
        .map(|t| {
            let mut v = model.tokenize(t, false, false);
            v.push((0..model.n_vocab() as i32).find(|&i| model.is_eog(i)).unwrap());
            v
        })
        .collect();
    for o in synthetic_observations(11, 4, 96) {
        let turn = UserTurn::new(o.hint, o.description).unwrap();
        let prompt = model.chat_prompt(&turn.with_image_marker(image_marker()).unwrap()).unwrap();
        let (rgb, w, h) = fitted(&dir, &o.rgb);
        let pre = s.prefill(&prompt, (&rgb, w, h)).unwrap();
        assert!(pre.image_tokens > 0 && !pre.before.is_empty() && !pre.after.is_empty());
        let refs: Vec<&[i32]> = texts.iter().map(|t| t.as_slice()).collect();
        let scored = s.score(&refs).unwrap();
        assert_eq!(s.score(&refs).unwrap(), scored, "the cache held only the prompt");
        for (text, lp) in texts.iter().zip(&scored) {
            assert_eq!(lp.len(), text.len());
            // One by one: the prompt again, then each token with its logits.
            let pre = s.prefill(&prompt, (&rgb, w, h)).unwrap();
            for (i, &t) in text.iter().enumerate() {
                let row = s.logits(-1).unwrap();
                let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
                let lse = max + row.iter().map(|&l| (l as f64 - max).exp()).sum::<f64>().ln();
                let want = row[t as usize] as f64 - lse;
                assert!((lp[i] as f64 - want).abs() < 2e-3, "token {i} of {text:?}: {} vs {want}", lp[i]);
                assert!(lp[i] <= 0.0);
                s.decode_tokens(&[t], pre.n_past + i as i32, |_| true).unwrap();
            }
            // One-by-one decoding went past the prompt: scoring now still works
            // (the text is trimmed off first) …
            assert_eq!(s.score(&[text.as_slice()]).unwrap()[0], *lp);
        }
        // … but not once the prompt itself is gone.
        s.clear();
        assert!(s.score(&refs).is_err());
    }
}

/// Files that are not what they claim give named errors, never a crash.
#[test]
fn bad_files_give_named_errors() {
    let d = tempfile::tempdir().unwrap();
    let junk = d.path().join("junk.gguf");
    std::fs::write(&junk, b"not a gguf at all").unwrap();
    match Model::load(&junk, &ModelParams::default()) {
        Err(InferError::Model { path }) => assert_eq!(path, junk),
        other => panic!("{other:?}"),
    }
    let dir = fixture_dir();
    let model = Model::load(&dir.join("model.gguf"), &ModelParams::default()).unwrap();
    match model.adapter(&junk) {
        Err(e @ InferError::Adapter { .. }) => assert!(e.to_string().contains("junk.gguf"), "{e}"),
        other => panic!("{other:?}"),
    }
    match Session::new(&model, &junk, &[], &params()) {
        Err(e @ InferError::Projector { .. }) => assert!(e.to_string().contains("junk.gguf"), "{e}"),
        other => panic!("{other:?}"),
    }
    // A vocabulary-only model tokenizes like the full one.
    let vocab = Model::load_vocab(&dir.join("model.gguf")).unwrap();
    assert_eq!(vocab.tokenize("12 49 49 LAND", false, false), model.tokenize("12 49 49 LAND", false, false));
    assert_eq!(vocab.chat_template(), model.chat_template());
    // Out-of-range tokens have no piece and end nothing.
    assert!(model.piece(-1, true).is_empty() && model.piece(model.n_vocab() as i32, true).is_empty());
    assert!(!model.is_eog(-5));
}

/// Scoring several texts in one decoder call (one sequence each over the prompt's
/// shared cells) gives the figures of scoring them one call each, and leaves the
/// cache holding the prompt alone.
#[test]
fn batched_scores_equal_one_text_per_call() {
    let dir = fixture_dir();
    let model = Model::load(&dir.join("model.gguf"), &ModelParams::default()).unwrap();
    let mut one = Session::new(&model, &dir.join("mmproj.gguf"), &[], &params()).unwrap();
    // Three sequences besides the prompt's: five texts take two calls.
    let batched = SessionParams { n_seq_max: 4, ..params() };
    let mut many = Session::new(&model, &dir.join("mmproj.gguf"), &[], &batched).unwrap();
    let eog = (0..model.n_vocab() as i32).find(|&i| model.is_eog(i)).unwrap();
    let texts: Vec<Vec<i32>> = ["12 49 49", "00 49 49 LAND", "98 00 98", "", "45 60 10"]
        .iter()
        .map(|t| {
            let mut v = model.tokenize(t, false, false);
            if !t.is_empty() {
                v.push(eog);
            }
            v
        })
        .collect();
    let refs: Vec<&[i32]> = texts.iter().map(|t| t.as_slice()).collect();
    for o in synthetic_observations(5, 3, 96) {
        let turn = UserTurn::new(o.hint, o.description).unwrap();
        let prompt = model.chat_prompt(&turn.with_image_marker(image_marker()).unwrap()).unwrap();
        let (rgb, w, h) = fitted(&dir, &o.rgb);
        one.prefill(&prompt, (&rgb, w, h)).unwrap();
        many.prefill(&prompt, (&rgb, w, h)).unwrap();
        let want = one.score(&refs).unwrap();
        let got = many.score(&refs).unwrap();
        assert_eq!(got.len(), texts.len());
        for (k, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(g.len(), texts[k].len());
            for (a, b) in g.iter().zip(w) {
                assert!((a - b).abs() < 1e-3, "text {k}: {g:?} vs {w:?}");
            }
        }
        assert_eq!(many.score(&refs).unwrap(), got, "the cache held only the prompt");
    }
}
