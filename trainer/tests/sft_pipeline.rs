//! Demonstrations → SFT → export → eval on tiny data: resumable and deterministic
//! recording, resumed training identical to an uninterrupted run, loss that falls,
//! clear errors on bad input, and eval's JSON in the shape of `aerodpo-sim fly`.
//!
//! Why ~700 lines: every test here builds on the same small recorded data set and run
//! directory helpers; split, the files would share their fixtures through a module of their own.

mod common;

use aerodpo_sim::{Catalog, GreedyDirection, Split};
use aerodpo_trainer::demos::{self, DataError, DemoOptions, Flight, Sample};
use aerodpo_trainer::sft::{self, SftError, SftOptions};
use aerodpo_trainer::ModelConfig;
use candle_core::Device;
use std::path::Path;
use std::process::Command;

fn opts(routes: u32, seed: u64) -> DemoOptions {
    DemoOptions { routes, shard_routes: 1, perturb_prob: 0.4, seed, ..Default::default() }
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    demos::shard_files(dir)
        .unwrap()
        .into_iter()
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
        .collect()
}

fn fixture_cfg() -> ModelConfig {
    ModelConfig::from_file(&common::repo().join("configs/fixture.toml")).unwrap()
}

#[test]
fn demos_are_deterministic_and_resume_without_loss_or_duplicates() {
    let t = tempfile::tempdir().unwrap();
    let (a, b) = (t.path().join("a"), t.path().join("b"));
    let s = demos::record(&a, &opts(3, 7), |_| {}).unwrap();
    assert_eq!((s.shards, s.written), (3, 3));
    assert!(s.perturbed > 0 && s.perturbed < s.samples, "{s:?}");
    let full = files(&a);
    // A "killed" recording: shard 1 never written, shard 2 truncated mid-write.
    demos::record(&b, &opts(3, 7), |_| {}).unwrap();
    std::fs::remove_file(b.join(demos::shard_name(1))).unwrap();
    let p2 = b.join(demos::shard_name(2));
    let bytes = std::fs::read(&p2).unwrap();
    std::fs::write(&p2, &bytes[..bytes.len() / 2]).unwrap();
    assert!(matches!(demos::read_dir(&b), Err(DataError::Corrupt { .. })));
    let s2 = demos::record(&b, &opts(3, 7), |_| {}).unwrap();
    assert_eq!(s2.written, 2, "only the missing and the corrupt shard are recorded again");
    assert_eq!(files(&b), full, "resumed bytes equal an uninterrupted run");
    // Every (route, step, perturbed) appears once per recorded state; routes 0..3 all present.
    let samples = demos::read_dir(&b).unwrap();
    assert_eq!(samples.len(), s.samples);
    let routes: std::collections::BTreeSet<u32> = samples.iter().map(|s| s.route).collect();
    assert_eq!(routes.into_iter().collect::<Vec<_>>(), vec![0, 1, 2]);
    let expert: Vec<(u32, u32)> = samples.iter().filter(|s| !s.perturbed).map(|s| (s.route, s.step)).collect();
    let mut dedup = expert.clone();
    dedup.dedup();
    assert_eq!(expert, dedup, "one expert sample per step");
    // HF datasets image convention and valid PNG mosaics of the contract size.
    let (rgb, w, h) = samples[0].decode_rgb().unwrap();
    assert_eq!((w, h, rgb.len()), (96, 192, 96 * 192 * 3));
    assert!(samples.iter().all(|s| s.action.parse::<aerodpo_core::Decision>().is_ok()));
    // Another seed perturbs differently; other options in the same directory are refused.
    let c = t.path().join("c");
    demos::record(&c, &opts(1, 8), |_| {}).unwrap();
    assert_ne!(files(&c)[0].1, full[0].1);
    assert!(matches!(demos::record(&a, &opts(3, 8), |_| {}), Err(DataError::OptionsMismatch { .. })));
}

fn near(routes: u32, flight: Flight) -> DemoOptions {
    DemoOptions { near_target: 6, land_radius_m: 12.0, flight, ..opts(routes, 5) }
}

#[test]
fn near_target_states_are_seeded_resumable_and_leave_the_flight_unchanged() {
    let t = tempfile::tempdir().unwrap();
    let (a, b) = (t.path().join("a"), t.path().join("b"));
    let s = demos::record(&a, &near(3, Flight::None), |_| {}).unwrap();
    // Only near-target states: every one relabelled, some stops and some moves.
    assert_eq!(s.perturbed, s.samples);
    assert!(s.samples > 9 && s.samples <= 18, "{s:?}");
    assert!(s.stops > 0 && s.stops < s.samples, "{s:?}");
    // Every state carries the target's body-frame offset, consistent with the
    // prompt's hint and with the LAND label (within 12 m, 3-D).
    for x in demos::read_dir(&a).unwrap() {
        let [f, r, d] = x.target_frd_m.expect("target offset recorded");
        let hint = aerodpo_core::DirectionHint::from_bearing_rad(r.atan2(f) as f64).unwrap();
        assert!(f.hypot(r) < 0.02 || hint == x.hint, "{:?} vs offset {f} {r}", x.hint);
        assert_eq!(x.action.ends_with("LAND"), (f * f + r * r + d * d).sqrt() <= 12.0, "{} at {f} {r} {d}", x.action);
    }
    let full = files(&a);
    demos::record(&b, &near(3, Flight::None), |_| {}).unwrap();
    std::fs::remove_file(b.join(demos::shard_name(2))).unwrap();
    assert_eq!(demos::record(&b, &near(3, Flight::None), |_| {}).unwrap().written, 1);
    assert_eq!(files(&b), full, "resumed bytes equal an uninterrupted run");
    // Adding near-target states to an expert flight leaves the flight's samples as they were.
    let plain = demos::record(&t.path().join("p"), &opts(1, 5), |_| {}).unwrap();
    let both_dir = t.path().join("n");
    let both = demos::record(&both_dir, &near(1, Flight::Expert), |_| {}).unwrap();
    let flight: Vec<_> = demos::read_dir(&t.path().join("p")).unwrap();
    let with_near = demos::read_dir(&both_dir).unwrap();
    assert_eq!(with_near.len(), plain.samples + s_first_route(&a));
    assert_eq!(&with_near[with_near.len() - flight.len()..], &flight[..]);
    assert_eq!(both.samples, with_near.len());
    // --flight none without near-target states, or a learner flight without a learner, is refused.
    let e = demos::record(&t.path().join("x"), &DemoOptions { near_target: 0, ..near(1, Flight::None) }, |_| {});
    assert!(matches!(e, Err(DataError::Options(_))));
    let e = demos::record(&t.path().join("y"), &near(1, Flight::Learner), |_| {});
    assert!(matches!(e, Err(DataError::Options(_))));
}

fn s_first_route(dir: &Path) -> usize {
    demos::read_shard(&dir.join(demos::shard_name(0))).unwrap().len()
}

#[test]
fn learner_flights_are_relabelled_by_the_expert_and_resumable() {
    let t = tempfile::tempdir().unwrap();
    let o = DemoOptions {
        flight: Flight::Learner,
        learner: Some("greedy-direction".into()),
        perturb_prob: 0.0,
        land_radius_m: 12.0,
        ..opts(2, 1)
    };
    let a = t.path().join("a");
    let s = demos::record_with(&a, &o, Some(&mut GreedyDirection), |_| {}).unwrap();
    let samples = demos::read_dir(&a).unwrap();
    assert_eq!((s.samples, s.perturbed), (samples.len(), samples.len()));
    // The labels are the expert's, not the learner's: greedy-direction never climbs
    // by more than it descends towards the target, the expert plans around buildings.
    let expert_only = demos::read_dir(&{
        let e = t.path().join("e");
        demos::record(&e, &DemoOptions { perturb_prob: 0.0, ..opts(2, 1) }, |_| {}).unwrap();
        e
    })
    .unwrap();
    assert_ne!(samples, expert_only, "the learner's states differ from the expert's");
    let full = files(&a);
    let b = t.path().join("b");
    demos::record_with(&b, &o, Some(&mut GreedyDirection), |_| {}).unwrap();
    std::fs::remove_file(b.join(demos::shard_name(0))).unwrap();
    let s2 = demos::record_with(&b, &o, Some(&mut GreedyDirection), |_| {}).unwrap();
    assert_eq!(s2.written, 1);
    assert_eq!(files(&b), full, "same learner, same bytes");
    // The directory is pinned to its learner.
    let other = DemoOptions { learner: Some("another".into()), ..o.clone() };
    let e = demos::record_with(&b, &other, Some(&mut GreedyDirection), |_| {});
    assert!(matches!(e, Err(DataError::OptionsMismatch { .. })));
}

#[test]
fn bad_data_gives_clear_errors() {
    let t = tempfile::tempdir().unwrap();
    let e = demos::read_dir(t.path()).unwrap_err();
    assert!(matches!(e, DataError::Empty(_)) && e.to_string().contains("no demonstrations"), "{e}");
    let p = t.path().join(demos::shard_name(0));
    std::fs::write(&p, b"PAR1 definitely not parquet").unwrap();
    let e = demos::read_dir(t.path()).unwrap_err();
    assert!(e.to_string().contains("demos-00000.parquet"), "{e}");
    assert!(matches!(demos::read_dir(&t.path().join("missing")), Err(DataError::Io { .. })));
    // Out-of-range routes and empty requests.
    let e = demos::record(&t.path().join("x"), &DemoOptions { start: 1999, routes: 5, ..opts(1, 0) }, |_| {});
    assert!(matches!(e, Err(DataError::Options(_))));
    // An empty dataset refused by SFT.
    let e = sft::run(
        &fixture_cfg(),
        vec![],
        &t.path().join("r"),
        &SftOptions::default(),
        None,
        false,
        &Device::Cpu,
        |_| true,
    );
    assert!(matches!(e, Err(SftError::Data(DataError::Empty(_)))));
}

fn small_opts(steps: u64) -> SftOptions {
    SftOptions {
        steps,
        batch_size: 4,
        lr: 3e-3,
        warmup_steps: 2,
        checkpoint_every: 2,
        val_every_route: 0,
        ..Default::default()
    }
}

fn weights(dir: &Path) -> Vec<u8> {
    std::fs::read(dir.join(sft::CKPT_DIR).join("model.safetensors")).unwrap()
}

#[test]
fn resumed_training_equals_an_uninterrupted_run_and_mismatches_are_refused() {
    let t = tempfile::tempdir().unwrap();
    let data = t.path().join("data");
    demos::record(&data, &opts(1, 3), |_| {}).unwrap();
    let samples = demos::read_dir(&data).unwrap();
    let cfg = fixture_cfg();
    let dev = Device::Cpu;
    let o = small_opts(6);
    let straight = t.path().join("straight");
    let (r, _) = sft::run(&cfg, samples.clone(), &straight, &o, None, false, &dev, |_| true).unwrap();
    assert_eq!(r.state.step, 6);
    // Interrupted after step 3 (a checkpoint is written there), then resumed.
    let split = t.path().join("split");
    let (r1, _) = sft::run(&cfg, samples.clone(), &split, &o, None, false, &dev, |s| s.step < 3).unwrap();
    assert_eq!(r1.state.step, 3);
    let e = sft::run(&cfg, samples.clone(), &split, &o, None, false, &dev, |_| true).unwrap_err();
    assert!(e.to_string().contains("--resume"), "{e}");
    let (r2, _) = sft::run(&cfg, samples.clone(), &split, &o, None, true, &dev, |_| true).unwrap();
    assert_eq!((r2.resumed_from, r2.state.step), (3, 6));
    assert_eq!(r2.state.losses, r.state.losses, "same samples in the same order");
    assert!(weights(&split) == weights(&straight), "resumed weights equal the uninterrupted run's");
    // Resuming with other options, other data or another model config is refused.
    let e = sft::run(&cfg, samples.clone(), &split, &small_opts(8), None, true, &dev, |_| true).unwrap_err();
    assert!(matches!(e, SftError::Resume { .. }), "{e}");
    let e = sft::run(&cfg, samples[1..].to_vec(), &split, &o, None, true, &dev, |_| true).unwrap_err();
    assert!(e.to_string().contains("training samples"), "{e}");
    let mut other = cfg.clone();
    other.text.intermediate_size += 32;
    let e = sft::run(&other, samples, &split, &o, None, true, &dev, |_| true).unwrap_err();
    assert!(e.to_string().contains("model config"), "{e}");
    let e = sft::run(&cfg, vec![], &t.path().join("none"), &o, None, true, &dev, |_| true).unwrap_err();
    assert!(matches!(e, SftError::Data(_)), "{e}");
}

#[test]
fn a_frozen_vision_encoder_keeps_its_weights_while_the_rest_trains() {
    let t = tempfile::tempdir().unwrap();
    let data = t.path().join("data");
    demos::record(&data, &opts(1, 5), |_| {}).unwrap();
    let samples = demos::read_dir(&data).unwrap();
    let cfg = fixture_cfg();
    let dev = Device::Cpu;
    let o = SftOptions { freeze_vision: true, ..small_opts(4) };
    let init = aerodpo_trainer::init::init(&cfg, o.seed, &dev).unwrap();
    let before = named(&init.varmap);
    let (_, vm) = sft::run(&cfg, samples, &t.path().join("frozen"), &o, None, false, &dev, |_| true).unwrap();
    assert!(vm.model.vision.is_frozen());
    let after = named(&vm.varmap);
    assert_eq!(before.keys().collect::<Vec<_>>(), after.keys().collect::<Vec<_>>());
    let (mut encoder, mut projector, mut text) = (0, 0, 0);
    for (name, w0) in &before {
        let same = after[name] == *w0;
        if name.starts_with("v.") {
            assert!(same, "{name} changed although the encoder is frozen");
            encoder += 1;
        } else if name.starts_with("mm.") {
            projector += usize::from(!same);
        } else {
            text += usize::from(!same);
        }
    }
    assert!(
        encoder > 0 && projector > 0 && text > 0,
        "encoder {encoder} kept, {projector} projector and {text} text weights moved"
    );
}

#[test]
fn the_stop_probe_trains_beside_the_model_resumes_exactly_and_is_not_exported() {
    let t = tempfile::tempdir().unwrap();
    let data = t.path().join("data");
    demos::record(&data, &opts(1, 2), |_| {}).unwrap();
    let samples = demos::read_dir(&data).unwrap();
    assert!(samples.iter().any(|s| s.action.ends_with("LAND")) && samples.iter().any(|s| !s.action.ends_with("LAND")));
    let cfg = fixture_cfg();
    let dev = Device::Cpu;
    let o = SftOptions { stop_probe: 1.0, ..small_opts(6) };
    let plain = t.path().join("plain");
    let (rp, _) = sft::run(&cfg, samples.clone(), &plain, &small_opts(6), None, false, &dev, |_| true).unwrap();
    let straight = t.path().join("straight");
    let (r, _) = sft::run(&cfg, samples.clone(), &straight, &o, None, false, &dev, |_| true).unwrap();
    assert!(r.state.losses.iter().all(|l| l.is_finite()));
    // The probe's term adds to the loss (it starts at ln 2 per sample) and moves the weights differently.
    assert!(r.state.losses[0] > rp.state.losses[0] + 0.5, "{} vs {}", r.state.losses[0], rp.state.losses[0]);
    assert!(weights(&straight) != weights(&plain));
    let probe_file = straight.join(sft::CKPT_DIR).join(sft::STOP_PROBE_FILE);
    assert!(probe_file.is_file(), "the checkpoint keeps the probe for --resume");
    // The model's own weights (what is exported) hold no probe tensor.
    assert!(!String::from_utf8_lossy(&weights(&straight)).contains("stop_probe"));
    // Interrupted after step 3 and resumed: the same losses and weights (probe state included).
    let split = t.path().join("split");
    sft::run(&cfg, samples.clone(), &split, &o, None, false, &dev, |s| s.step < 3).unwrap();
    let (r2, _) = sft::run(&cfg, samples.clone(), &split, &o, None, true, &dev, |_| true).unwrap();
    assert_eq!(r2.state.losses, r.state.losses);
    assert!(weights(&split) == weights(&straight));
    assert_eq!(
        std::fs::read(split.join(sft::CKPT_DIR).join(sft::STOP_PROBE_FILE)).unwrap(),
        std::fs::read(&probe_file).unwrap()
    );
    // A checkpoint whose probe file is gone cannot be resumed.
    let broken = t.path().join("broken");
    sft::run(&cfg, samples.clone(), &broken, &o, None, false, &dev, |s| s.step < 2).unwrap();
    std::fs::remove_file(broken.join(sft::CKPT_DIR).join(sft::STOP_PROBE_FILE)).unwrap();
    let e = sft::run(&cfg, samples, &broken, &o, None, true, &dev, |_| true).unwrap_err();
    assert!(matches!(e, SftError::Resume { .. }) && e.to_string().contains(sft::STOP_PROBE_FILE), "{e}");
}

#[test]
fn scene_cells_are_recorded_and_the_scene_task_trains_resumes_and_is_not_exported() {
    let t = tempfile::tempdir().unwrap();
    let (data, plain_data) = (t.path().join("scene"), t.path().join("plain-data"));
    let with = DemoOptions { scene_cells: true, ..opts(1, 2) };
    demos::record(&data, &with, |_| {}).unwrap();
    demos::record(&plain_data, &opts(1, 2), |_| {}).unwrap();
    let samples = demos::read_dir(&data).unwrap();
    let plain = demos::read_dir(&plain_data).unwrap();
    // The labels change nothing else: the same states, images and actions.
    assert_eq!(samples.len(), plain.len());
    for (a, b) in samples.iter().zip(&plain) {
        assert!(b.scene.is_none());
        assert_eq!(Sample { scene: None, ..a.clone() }, *b);
    }
    // 8-px cells of the 96 x 192 mosaic, inverse depths within (1/300 m, 1/0.5 m], shares in 0..1.
    for s in &samples {
        let c = s.scene.as_ref().expect("every sample has scene cells");
        assert_eq!((c.inv_depth.len(), c.target.len()), (288, 288));
        assert!(c.inv_depth.iter().all(|v| (1.0 / 300.0 - 1e-6..=2.0).contains(v)), "{:?}", c.inv_depth);
        assert!(c.target.iter().all(|&v| (0.0..=1.0).contains(&v)));
        // The down view (cells 144..) sees the ground or something above it: nothing is sky.
        assert!(c.inv_depth[144..].iter().all(|&v| v > 1.0 / 300.0 + 1e-6));
    }
    // The expert lands at the target: the last states see it, the first (far) do not fill a cell with it.
    let last = samples.iter().rfind(|s| !s.perturbed).unwrap();
    assert!(last.is_landing());
    assert!(last.scene.as_ref().unwrap().target.iter().sum::<f32>() > 1.0, "the target is in view at the landing");
    // A view size that is not made of whole cells is refused by name.
    let bad = DemoOptions { view_size: 20, ..with.clone() };
    let e = demos::record(&t.path().join("bad"), &bad, |_| {}).unwrap_err();
    assert!(e.to_string().contains("--scene-cells"), "{e}");

    let cfg = fixture_cfg();
    let dev = Device::Cpu;
    let o = SftOptions { scene_aux: 1.0, ..small_opts(6) };
    let base = t.path().join("base");
    let (rp, _) = sft::run(&cfg, samples.clone(), &base, &small_opts(6), None, false, &dev, |_| true).unwrap();
    assert!(rp.state.scene_losses.is_empty());
    let straight = t.path().join("straight");
    let (r, _) = sft::run(&cfg, samples.clone(), &straight, &o, None, false, &dev, |_| true).unwrap();
    // The scene term adds to the loss (a zero head starts at ln 2 for the target's share) and falls.
    assert_eq!(r.state.scene_losses.len(), 6);
    let first = r.state.scene_losses[0];
    assert!((first.object_bce - std::f32::consts::LN_2).abs() < 1e-4, "{first:?}");
    assert!(r.state.losses[0] > rp.state.losses[0] + 0.5, "{} vs {}", r.state.losses[0], rp.state.losses[0]);
    let total = |l: &aerodpo_trainer::scene::SceneLoss| l.near_mse + l.object_bce;
    assert!(total(&r.state.scene_losses[5]) < total(&first), "{:?}", r.state.scene_losses);
    assert!(weights(&straight) != weights(&base), "the task moves the model's weights");
    let head = straight.join(sft::CKPT_DIR).join(aerodpo_trainer::scene::SCENE_HEAD_FILE);
    assert!(head.is_file(), "the checkpoint keeps the head for --resume");
    assert!(!String::from_utf8_lossy(&weights(&straight)).contains("scene_head"), "the head is not the model's");
    // Interrupted after step 3 and resumed: the same losses, weights and head.
    let split = t.path().join("split");
    sft::run(&cfg, samples.clone(), &split, &o, None, false, &dev, |s| s.step < 3).unwrap();
    let (r2, _) = sft::run(&cfg, samples.clone(), &split, &o, None, true, &dev, |_| true).unwrap();
    assert_eq!(r2.state.losses, r.state.losses);
    assert_eq!(r2.state.scene_losses, r.state.scene_losses);
    assert!(weights(&split) == weights(&straight));
    assert_eq!(
        std::fs::read(split.join(sft::CKPT_DIR).join(aerodpo_trainer::scene::SCENE_HEAD_FILE)).unwrap(),
        std::fs::read(&head).unwrap()
    );
    // Demonstrations without scene cells cannot feed the task.
    let e = sft::run(&cfg, plain, &t.path().join("none"), &o, None, false, &dev, |_| true).unwrap_err();
    assert!(matches!(e, SftError::Options(_)) && e.to_string().contains("--scene-cells"), "{e}");

    // Colour jitter changes what training sees (the losses), not the scene
    // targets' shape, and a jittered run resumes exactly: the draws are a
    // function of the seed and the step.
    let oj = SftOptions { colour_jitter: 1.0, ..o.clone() };
    let jit = t.path().join("jitter");
    let (rj, _) = sft::run(&cfg, samples.clone(), &jit, &oj, None, false, &dev, |_| true).unwrap();
    assert_eq!(rj.state.scene_losses.len(), 6);
    assert_ne!(rj.state.losses, r.state.losses, "the jitter is applied");
    assert!(weights(&jit) != weights(&straight));
    let jsplit = t.path().join("jitter-split");
    sft::run(&cfg, samples.clone(), &jsplit, &oj, None, false, &dev, |s| s.step < 3).unwrap();
    let (rj2, _) = sft::run(&cfg, samples.clone(), &jsplit, &oj, None, true, &dev, |_| true).unwrap();
    assert_eq!(rj2.state.losses, rj.state.losses);
    assert!(weights(&jsplit) == weights(&jit));
    // A resume with another jitter is refused: the options are the checkpoint's.
    let other = SftOptions { colour_jitter: 0.5, ..oj };
    assert!(sft::run(&cfg, samples, &jsplit, &other, None, true, &dev, |_| true).is_err());
}

fn named(vm: &candle_nn::VarMap) -> std::collections::BTreeMap<String, Vec<f32>> {
    let data = vm.data().lock().unwrap();
    data.iter().map(|(k, v)| (k.clone(), v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect()
}

#[test]
fn sft_cli_learns_exports_and_eval_prints_the_fly_report_shape() {
    let t = tempfile::tempdir().unwrap();
    let data = t.path().join("data");
    let bin = env!("CARGO_BIN_EXE_aerodpo-train");
    let out = Command::new(bin)
        .args(["demos", "--routes", "2", "--shard-routes", "1", "--json", "--out"])
        .arg(&data)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run = t.path().join("run");
    let out = Command::new(bin)
        .args(["sft", "--config"])
        .arg(common::repo().join("configs/fixture.toml"))
        .args(["--steps", "40", "--batch-size", "4", "--lr", "3e-3", "--warmup", "4", "--checkpoint-every", "20"])
        .args(["--val-every-route", "0", "--dtype", "f32", "--json", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(run.join("metrics.json")).unwrap()).unwrap();
    let losses: Vec<f32> = {
        let st: sft::RunState =
            serde_json::from_slice(&std::fs::read(run.join("ckpt").join(sft::STATE_FILE)).unwrap()).unwrap();
        st.losses
    };
    let head = losses[..5].iter().sum::<f32>() / 5.0;
    let tail = losses[35..].iter().sum::<f32>() / 5.0;
    assert!(tail < 0.5 * head, "loss falls: first {head}, last {tail}");
    assert_eq!(m["steps"], 40);
    assert!(std::fs::metadata(run.join("loss.png")).unwrap().len() > 1000);
    // Offline agreement with the recorded labels through the runtime.
    let out = Command::new(bin)
        .args(["score", "--max", "20", "--json", "--model"])
        .arg(run.join("model"))
        .arg("--data")
        .arg(&data)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let sc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(sc["agreement"]["samples"], 20);
    let exact = sc["agreement"]["exact"].as_u64().unwrap();
    assert!(exact <= 20 && (sc["exact_rate"].as_f64().unwrap() - exact as f64 / 20.0).abs() < 1e-12);
    // The exported model flies in the world through the runtime.
    let plots = t.path().join("plots");
    let out = Command::new(bin)
        .args(["eval", "--split", "seen", "--episodes", "2", "--json", "--model"])
        .arg(run.join("model"))
        .arg("--plot")
        .arg(&plots)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let report: aerodpo_sim::EvalReport = serde_json::from_value(got.clone()).unwrap();
    assert_eq!((report.split, report.episodes), (Split::Seen, 2));
    assert!((report.sr + report.cr + report.ncf - 1.0).abs() < 1e-9);
    let (reference, _) =
        aerodpo_sim::evaluate(&Catalog::new(), Split::Seen, 1, &mut GreedyDirection, |_, _| {}).unwrap();
    let keys = |v: &serde_json::Value| v.as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    assert_eq!(keys(&got), keys(&serde_json::to_value(&reference).unwrap()));
    assert_eq!(std::fs::read_dir(&plots).unwrap().count(), 2);
    // --start and --baseline: greedy-direction on seen route 1 equals the library's run of that route.
    let out = Command::new(bin)
        .args([
            "eval",
            "--split",
            "seen",
            "--episodes",
            "1",
            "--start",
            "1",
            "--baseline",
            "greedy-direction",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: aerodpo_sim::EvalReport = serde_json::from_slice(&out.stdout).unwrap();
    let (_, two) = aerodpo_sim::evaluate(&Catalog::new(), Split::Seen, 2, &mut GreedyDirection, |_, _| {}).unwrap();
    let want = aerodpo_sim::EvalReport::from_results(Split::Seen, &two[1..]);
    assert_eq!(serde_json::to_value(&got).unwrap(), serde_json::to_value(&want).unwrap());
    let out = Command::new(bin)
        .args(["eval", "--split", "seen", "--episodes", "1", "--start", "300", "--baseline", "expert"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("--start 300"));
    // --oracle-stop: greedy-direction's stop is the oracle's, so the report is its
    // own; the text says what the oracle did; a radius that is no distance is refused.
    let oracle = |extra: &[&str]| {
        Command::new(bin)
            .args(["eval", "--split", "seen", "--episodes", "2", "--baseline", "greedy-direction"])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = oracle(&["--oracle-stop", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: aerodpo_sim::EvalReport = serde_json::from_slice(&out.stdout).unwrap();
    let greedy = aerodpo_sim::EvalReport::from_results(Split::Seen, &two);
    assert_eq!(serde_json::to_value(&got).unwrap(), serde_json::to_value(&greedy).unwrap());
    let out = oracle(&["--oracle-stop", "19.5"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("greedy-direction+oracle-stop") && text.contains("replaced by a hover"), "{text}");
    let out = oracle(&["--oracle-stop=-3"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--oracle-stop"));
    // Bad input: a model directory without the files.
    let out = Command::new(bin)
        .args(["eval", "--split", "seen", "--episodes", "1", "--model"])
        .arg(t.path())
        .output()
        .unwrap();
    assert!(!out.status.success() && !String::from_utf8_lossy(&out.stderr).contains("panicked"));
    let out = Command::new(bin)
        .args(["eval", "--split", "nope", "--episodes", "1", "--model"])
        .arg(t.path())
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown split"));
}

#[test]
fn the_reactive_teacher_labels_turns_by_the_hint_and_pins_its_directory() {
    let t = tempfile::tempdir().unwrap();
    let a = t.path().join("a");
    let o = DemoOptions { teacher: demos::Teacher::Reactive, ..opts(2, 3) };
    let s = demos::record(&a, &o, |_| {}).unwrap();
    assert!(s.perturbed > 0 && s.stops == 2, "one landing per route: {s:?}");
    let samples = demos::read_dir(&a).unwrap();
    let mut turns = 0;
    for x in &samples {
        let [f, r, _] = x.target_frd_m.expect("target offset recorded");
        let turn = aerodpo_sim::ReactiveExpert::hint_turn(x.hint);
        if turn != 0.0 && f.hypot(r) > 3.0 && !x.action.ends_with("LAND") {
            let want = aerodpo_core::Action { forward_m: 0.0, down_m: 0.0, yaw_rad: turn };
            let want = aerodpo_core::Decision::from_action(&want, false).unwrap().to_string();
            assert_eq!(x.action, want, "{:?} at {f} {r}", x.hint);
            turns += 1;
        }
    }
    assert!(turns > 0, "perturbed states need turns");
    // Not the planner's labels; and a directory keeps the teacher it was recorded with.
    let p = t.path().join("p");
    demos::record(&p, &opts(2, 3), |_| {}).unwrap();
    assert_ne!(demos::read_dir(&p).unwrap(), samples);
    assert!(matches!(demos::record(&a, &opts(2, 3), |_| {}), Err(DataError::OptionsMismatch { .. })));
    assert!("reactive".parse::<demos::Teacher>().is_ok() && "astar".parse::<demos::Teacher>().is_err());
}

#[test]
fn start_headings_are_the_teachers_turns_at_the_start_and_leave_the_flight_alone() {
    let t = tempfile::tempdir().unwrap();
    let base = DemoOptions { teacher: demos::Teacher::Reactive, ..opts(2, 3) };
    let o = DemoOptions { start_headings: 6, ..base.clone() };
    let with = demos::record_route(&Catalog::new(), &o, 1).unwrap();
    let without = demos::record_route(&Catalog::new(), &base, 1).unwrap();
    // The start states come first, then exactly the flight recorded without them.
    let (start, flight) = with.split_at(6);
    assert_eq!(flight, &without[..]);
    let d0 = start[0].target_distance_m().unwrap();
    let mut hints = std::collections::BTreeSet::new();
    for x in start {
        assert!(x.perturbed && x.step == 0, "relabelled start states");
        assert!((x.target_distance_m().unwrap() - d0).abs() < 1e-3, "same position, other headings");
        let turn = aerodpo_sim::ReactiveExpert::hint_turn(x.hint);
        if turn != 0.0 {
            let want = aerodpo_core::Action { forward_m: 0.0, down_m: 0.0, yaw_rad: turn };
            assert_eq!(x.action, aerodpo_core::Decision::from_action(&want, false).unwrap().to_string());
        }
        assert!(!x.is_landing(), "the start is far from the target");
        hints.insert(x.hint.name());
    }
    assert!(hints.len() >= 3, "random headings give several hints: {hints:?}");
    // Alone (no flight), and deterministic for a seed.
    let a = t.path().join("a");
    let only = DemoOptions { flight: demos::Flight::None, ..o.clone() };
    let s = demos::record(&a, &only, |_| {}).unwrap();
    assert_eq!((s.samples, s.perturbed, s.stops), (2 * 6, 2 * 6, 0));
    assert_eq!(demos::read_dir(&a).unwrap()[6..], start[..]);
    let none = DemoOptions { start_headings: 0, ..only };
    assert!(matches!(demos::record(&t.path().join("b"), &none, |_| {}), Err(DataError::Options(_))));
}

#[test]
fn the_look_ahead_and_the_overhead_landing_change_the_reactive_labels_and_are_refused_elsewhere() {
    let t = tempfile::tempdir().unwrap();
    let base = DemoOptions { teacher: demos::Teacher::Reactive, perturb_prob: 0.0, ..opts(1, 3) };
    let ahead = DemoOptions { lookahead_m: 15.0, ..base.clone() };
    let cat = Catalog::new();
    let plain = demos::record_route(&cat, &base, 3).unwrap();
    let early = demos::record_route(&cat, &ahead, 3).unwrap();
    assert!(plain.last().unwrap().is_landing() && early.last().unwrap().is_landing(), "both land");
    assert_ne!(plain, early, "the look-ahead flies another path");
    // A directory keeps its look-ahead.
    let a = t.path().join("a");
    demos::record(&a, &ahead, |_| {}).unwrap();
    assert!(matches!(demos::record(&a, &base, |_| {}), Err(DataError::OptionsMismatch { .. })));
    // Only the reactive teacher has one, and it is a distance.
    let planner = DemoOptions { lookahead_m: 15.0, ..opts(1, 3) };
    let e = demos::record(&t.path().join("p"), &planner, |_| {}).unwrap_err();
    assert!(matches!(e, DataError::Options(ref m) if m.contains("--lookahead")), "{e}");
    let nan = DemoOptions { lookahead_m: f32::NAN, ..base.clone() };
    assert!(matches!(demos::record(&t.path().join("n"), &nan, |_| {}), Err(DataError::Options(_))));
    let e = demos::record_route(&cat, &DemoOptions { overhead_landing_m: -1.0, ..base.clone() }, 3).unwrap_err();
    assert!(matches!(e, DataError::Options(ref m) if m.contains("--overhead-landing")), "{e}");
    // With the overhead landing every stop, the expert's and the relabelled ones,
    // is over the target.
    let over = DemoOptions { overhead_landing_m: 3.0, perturb_prob: 0.4, ..ahead.clone() };
    let samples = demos::record_route(&cat, &over, 3).unwrap();
    let stops: Vec<_> = samples.iter().filter(|s| s.is_landing()).collect();
    assert!(!stops.is_empty());
    for s in stops {
        let [f, r, _] = s.target_frd_m.unwrap();
        assert!(f.hypot(r) <= 3.0 + 1e-3, "a stop {f} m ahead, {r} m right");
    }
    let planner = DemoOptions { overhead_landing_m: 3.0, ..opts(1, 3) };
    assert!(matches!(demos::record(&t.path().join("q"), &planner, |_| {}), Err(DataError::Options(_))));
    // The look-ahead's corridor: recorded with the directory, the reactive teacher's only.
    let wide = DemoOptions { lookahead_width_m: 5.0, ..over.clone() };
    let w = t.path().join("w");
    demos::record(&w, &wide, |_| {}).unwrap();
    assert!(matches!(demos::record(&w, &over, |_| {}), Err(DataError::OptionsMismatch { .. })));
    let planner = DemoOptions { lookahead_width_m: 2.0, ..opts(1, 3) };
    let e = demos::record(&t.path().join("pw"), &planner, |_| {}).unwrap_err();
    assert!(matches!(e, DataError::Options(ref m) if m.contains("--lookahead-width")), "{e}");
    let e = demos::record_route(&cat, &DemoOptions { lookahead_width_m: f32::NAN, ..base.clone() }, 3).unwrap_err();
    assert!(matches!(e, DataError::Options(ref m) if m.contains("--lookahead-width")), "{e}");
    // The teacher's own landing radius: its stop comes farther out, the directory
    // keeps it, and it is the reactive teacher's only.
    let wider = DemoOptions { teacher_land_radius_m: 14.0, ..ahead.clone() };
    let samples = demos::record_route(&cat, &wider, 3).unwrap();
    let stop = samples.last().unwrap();
    assert!(stop.is_landing());
    let d = stop.target_distance_m().unwrap();
    assert!(d > aerodpo_sim::pilot::EXPERT_LAND_RADIUS_M && d <= 14.0 + 1e-3, "stopped {d} m away");
    assert!(samples.len() < early.len(), "an earlier stop ends the flight sooner");
    let r = t.path().join("r");
    demos::record(&r, &wider, |_| {}).unwrap();
    assert!(matches!(demos::record(&r, &ahead, |_| {}), Err(DataError::OptionsMismatch { .. })));
    let planner = DemoOptions { teacher_land_radius_m: 14.0, ..opts(1, 3) };
    let e = demos::record(&t.path().join("pr"), &planner, |_| {}).unwrap_err();
    assert!(matches!(e, DataError::Options(ref m) if m.contains("--teacher-land-radius")), "{e}");
    let e = demos::record_route(&cat, &DemoOptions { teacher_land_radius_m: 25.0, ..base.clone() }, 3).unwrap_err();
    assert!(matches!(e, DataError::Options(ref m) if m.contains("--teacher-land-radius")), "{e}");
}

#[test]
fn an_approach_range_beyond_the_map_labels_descents_far_from_the_target() {
    let base = DemoOptions { teacher: demos::Teacher::Reactive, perturb_prob: 0.0, ..opts(1, 3) };
    let cat = Catalog::new();
    // Descending labels (the down bin above level) farther than the default range.
    let far_descents = |o: &DemoOptions| {
        let samples = demos::record_route(&cat, o, 3).unwrap();
        assert!(samples.last().unwrap().is_landing());
        let far = |s: &&Sample| {
            s.target_frd_m.is_some_and(|[f, r, _]| f.hypot(r) > aerodpo_sim::REACTIVE_APPROACH_RANGE_M + 5.0)
        };
        let down = |s: &&Sample| s.action.split(' ').nth(1).and_then(|d| d.parse::<u32>().ok()).is_some_and(|d| d > 49);
        samples.iter().filter(far).filter(down).count()
    };
    assert_eq!(far_descents(&base), 0, "the default expert holds its altitude far from the goal");
    let always = DemoOptions { approach_range_m: 1000.0, ..base.clone() };
    assert!(far_descents(&always) > 0, "all the way, it descends towards the goal's height");
    for bad in [0.0, f32::NAN] {
        let e = demos::record_route(&cat, &DemoOptions { approach_range_m: bad, ..base.clone() }, 3).unwrap_err();
        assert!(matches!(e, DataError::Options(ref m) if m.contains("--approach-range")), "{e}");
    }
    let t = tempfile::tempdir().unwrap();
    let planner = DemoOptions { approach_range_m: 1000.0, ..opts(1, 3) };
    let e = demos::record(&t.path().join("p"), &planner, |_| {}).unwrap_err();
    assert!(matches!(e, DataError::Options(ref m) if m.contains("--approach-range")), "{e}");
}

#[test]
fn a_cruise_altitude_labels_climbs_far_from_the_target() {
    let base = DemoOptions { teacher: demos::Teacher::Reactive, perturb_prob: 0.0, lookahead_m: 15.0, ..opts(1, 3) };
    let cat = Catalog::new();
    // A route that starts low, far from its target.
    let route = (0..40)
        .find(|&i| {
            let r = cat.route(aerodpo_sim::Split::Train, i).unwrap();
            -r.start.position.down < 20.0 && (r.target - r.start.position).horizontal_norm() > 150.0
        })
        .expect("a low, long route among the first 40");
    // Forward moves that climb (the down bin below level), farther than the approach range.
    let far_climbs = |o: &DemoOptions| {
        let samples = demos::record_route(&cat, o, route).unwrap();
        assert!(samples.last().unwrap().is_landing());
        let far = |s: &&Sample| {
            s.target_frd_m.is_some_and(|[f, r, _]| f.hypot(r) > aerodpo_sim::REACTIVE_APPROACH_RANGE_M + 5.0)
        };
        let climbs = |s: &&Sample| {
            let bins: Vec<u32> = s.action.split(' ').take(3).filter_map(|b| b.parse().ok()).collect();
            bins.len() == 3 && bins[0] > 49 && bins[1] < 49
        };
        samples.iter().filter(far).filter(climbs).count()
    };
    let cruising = DemoOptions { cruise_altitude_m: 40.0, ..base.clone() };
    let (level, cruised) = (far_climbs(&base), far_climbs(&cruising));
    assert!(
        cruised >= level + 3,
        "climbing forward moves far from the target: {cruised} with a cruise, {level} without"
    );
    let e = demos::record_route(&cat, &DemoOptions { cruise_altitude_m: f32::NAN, ..base.clone() }, route).unwrap_err();
    assert!(matches!(e, DataError::Options(ref m) if m.contains("--cruise-altitude")), "{e}");
    let t = tempfile::tempdir().unwrap();
    let planner = DemoOptions { cruise_altitude_m: 40.0, ..opts(1, 3) };
    let e = demos::record(&t.path().join("p"), &planner, |_| {}).unwrap_err();
    assert!(matches!(e, DataError::Options(ref m) if m.contains("--cruise-altitude")), "{e}");
}
