//! Supervised fine-tuning (behaviour cloning) on expert demonstrations.
//!
//! Loss: mean NLL of the action tokens only (the prompt and image positions are
//! masked, as the paper's SFT), see [`crate::train::action_loss`]. Optimiser:
//! AdamW (decoupled weight decay on matrices only; norms and biases are not
//! decayed) with linear warmup then cosine decay to `min_lr`, and global-norm
//! gradient clipping. The optimiser ([`crate::optim`]) is our own rather than
//! candle-nn's because its moments must be saved and restored for `--resume`.
//!
//! **Order of samples.** Epoch `e` visits the training samples in a permutation
//! drawn from `ChaCha8(seed, e)`; step `s` takes positions `s·B .. (s+1)·B` of the
//! concatenated epochs. The order is thus a pure function of the seed, and a run
//! resumed from a checkpoint at step `s` sees exactly the samples an uninterrupted
//! run would have seen from there: none lost, none repeated.
//!
//! **Checkpoints.** `OUT/ckpt/` holds the weights (`model.safetensors`,
//! `config.toml`), the AdamW moments (`optim.safetensors`) and `state.json` (step,
//! loss history, options). It is written into `OUT/ckpt.tmp/` and swapped in by
//! renames, so a kill at any moment leaves a whole checkpoint (`ckpt/`, or
//! `ckpt.old/` during the swap).

mod batch;
mod ckpt;
mod curation;
mod error;
mod options;
mod plot;
mod probe;

pub use batch::*;
pub use ckpt::*;
pub use curation::*;
pub use error::*;
pub use options::*;
pub use plot::*;
pub use probe::*;

use crate::augment::jitter_at;
use crate::checkpoint;
use crate::config::ModelConfig;
use crate::demos::{DataError, Sample};
use crate::llama::Tokenizer;
pub use crate::optim::{softplus, AdamW, AdamWParams};
use crate::train::action_loss;
use candle_core::Device;
use serde::Serialize;
use std::path::Path;

/// Progress of one step, for the caller's progress bar.
#[derive(Debug, Clone, Copy)]
pub struct StepInfo {
    /// Steps done.
    pub step: u64,
    /// Total steps.
    pub steps: u64,
    /// Loss of this step.
    pub loss: f32,
    /// Learning rate used.
    pub lr: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f32,
    /// Seconds of this step.
    pub seconds: f64,
}

/// The result of a run.
#[derive(Debug, Clone, Serialize)]
pub struct SftReport {
    /// Final state (options, losses, …).
    pub state: RunState,
    /// Step the run started at (0, or the resumed step).
    pub resumed_from: u64,
    /// Validation samples.
    pub val_samples: usize,
    /// Final validation loss.
    pub final_val_loss: Option<f32>,
    /// Mean of the last 50 training losses.
    pub final_train_loss: f32,
    /// Mean seconds per step in this invocation.
    pub step_seconds: f64,
    /// Samples per second in this invocation.
    pub samples_per_second: f64,
}

/// Runs SFT: from `init` (a checkpoint) or a fresh seeded init of `cfg`, or from
/// the run's own checkpoint when `resume`. Writes checkpoints into `out`.
/// `on_step` returns `false` to stop after the current step (a checkpoint is
/// written first, as at an interruption the run is resumed from).
#[allow(clippy::too_many_arguments)]
pub fn run(
    cfg: &ModelConfig,
    samples: Vec<Sample>,
    out: &Path,
    o: &SftOptions,
    init: Option<&Path>,
    resume: bool,
    dev: &Device,
    mut on_step: impl FnMut(&StepInfo) -> bool,
) -> Result<(SftReport, crate::init::VarModel), SftError> {
    o.validate()?;
    if samples.is_empty() {
        return Err(SftError::Data(DataError::Empty(out.to_path_buf())));
    }
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let (train, val) = split_samples(samples, o);
    let mut tok = Tokenizer::for_config(cfg)?;
    tok.set_text_first(o.text_first);
    let (mut vm, mut opt, mut state) = match (resume, latest_checkpoint(out)) {
        (true, Some(ck)) => {
            let rerr = |m: String| SftError::Resume { path: ck.clone(), message: m };
            let ccfg = ModelConfig::from_file(&ck.join(checkpoint::CONFIG_FILE)).map_err(|e| rerr(e.to_string()))?;
            if &ccfg != cfg {
                return Err(rerr("the checkpoint's model config differs from --config".into()));
            }
            let (_, vm) = checkpoint::load(&ck, dev)?;
            let st: RunState = serde_json::from_slice(
                &std::fs::read(ck.join(STATE_FILE)).map_err(|e| rerr(format!("{STATE_FILE}: {e}")))?,
            )
            .map_err(|e| rerr(format!("{STATE_FILE}: {e}")))?;
            if st.options != *o {
                return Err(rerr(format!("the run was started with other options: {:?}", st.options)));
            }
            if st.train_samples != train.len() {
                return Err(rerr(format!(
                    "the run was started on {} training samples, the data now has {}",
                    st.train_samples,
                    train.len()
                )));
            }
            let mut opt = AdamW::new(&vm.varmap)?;
            opt.load_state(&ck.join(OPTIM_FILE), dev).map_err(rerr)?;
            (vm, opt, st)
        }
        (true, None) => {
            return Err(SftError::Resume { path: out.join(CKPT_DIR), message: "no checkpoint to resume from".into() })
        }
        (false, existing) => {
            if let Some(ck) = existing {
                return Err(SftError::Resume {
                    path: ck,
                    message: "the output already holds a run; pass --resume to continue it or choose another --out"
                        .into(),
                });
            }
            let vm = match init {
                Some(p) => {
                    let (icfg, vm) = checkpoint::load(p, dev)?;
                    if &icfg != cfg {
                        return Err(SftError::Options(format!("--init {} has another model config", p.display())));
                    }
                    vm
                }
                None => crate::init::init(cfg, o.seed, dev)?,
            };
            let opt = AdamW::new(&vm.varmap)?;
            let st = RunState {
                options: o.clone(),
                step: 0,
                train_samples: train.len(),
                losses: Vec::new(),
                val_losses: Vec::new(),
                train_seconds: 0.0,
                scene_losses: Vec::new(),
            };
            (vm, opt, st)
        }
    };
    vm.model.vision.set_frozen(o.freeze_vision);
    // Training-only heads, restored from the checkpoint on a resume.
    let resume_head = |h: &mut crate::scene::LinearHead, file: &str| -> Result<(), SftError> {
        match latest_checkpoint(out) {
            Some(ck) if state.step > 0 => {
                h.load(&ck.join(file), dev).map_err(|message| SftError::Resume { path: ck.clone(), message })
            }
            _ => Ok(()),
        }
    };
    let mut probe = if o.stop_probe > 0.0 {
        let mut p = StopProbe::new(cfg.text.hidden_size, dev)?;
        resume_head(&mut p.head, STOP_PROBE_FILE)?;
        Some(p)
    } else {
        None
    };
    let mut scene = if o.scene_aux > 0.0 {
        if !train.iter().any(|s| s.scene.is_some()) {
            return Err(SftError::Options(
                "--scene-aux needs demonstrations recorded with `demos --scene-cells`: no training sample has scene cells"
                    .into(),
            ));
        }
        let mut h = crate::scene::SceneHead::new(cfg.text.hidden_size, dev)?;
        resume_head(&mut h.head, crate::scene::SCENE_HEAD_FILE)?;
        Some(h)
    } else {
        None
    };
    // Fail early on a sample that does not fit the model rather than mid-run.
    make_batch(&vm.model, &tok, &train, &[0], dev)?;
    let resumed_from = state.step;
    let t_start = std::time::Instant::now();
    while state.step < o.steps {
        let t0 = std::time::Instant::now();
        let idx = batch_indices(train.len(), o.batch_size, o.seed, state.step);
        let shown = shown_at(idx.len(), o.seed, state.step, o.hint_dropout, o.aux_target);
        let jitter =
            jitter_at(idx.len(), o.seed, state.step, o.colour_jitter, o.jitter_tint, o.jitter_keep_colour_words);
        let loss = if probe.is_none() && scene.is_none() {
            if o.text_first {
                make_groups_shown(&vm.model, &tok, &train, &idx, &shown, &jitter, dev)?.action_loss(&vm.model)?
            } else {
                action_loss(&vm.model, &make_batch_shown(&vm.model, &tok, &train, &idx, &shown, &jitter, dev)?)?
            }
        } else {
            let batch = make_batch_shown(&vm.model, &tok, &train, &idx, &shown, &jitter, dev)?;
            let parts = crate::train::action_loss_parts(&vm.model, &batch)?;
            let mut loss = parts.loss;
            if let Some(p) = &probe {
                // The probe sees the samples shown as actions (not the auxiliary question).
                let mask: Vec<f32> = shown.iter().map(|s| f32::from(u8::from(*s != Shown::AuxTarget))).collect();
                let stop: Vec<f32> = idx.iter().map(|&i| f32::from(u8::from(train[i].is_landing()))).collect();
                loss = (loss + (p.loss(&parts.answer, &stop, &mask)? * o.stop_probe)?)?;
            }
            if let Some(h) = &scene {
                let targets = crate::scene::scene_targets(cfg, &train, &idx, dev).map_err(|message| {
                    SftError::Sample { index: idx[0], route: train[idx[0]].route, step: train[idx[0]].step, message }
                })?;
                let mut sl = crate::scene::SceneLoss::default();
                if let Some(t) = targets {
                    let (l, p) = h.loss(&parts.image, &t)?;
                    sl = p;
                    loss = (loss + (l * o.scene_aux)?)?;
                }
                state.scene_losses.push(sl);
            }
            loss
        };
        let lv = loss.to_scalar::<f32>()?;
        if !lv.is_finite() {
            return Err(SftError::Diverged(state.step));
        }
        let grads = loss.backward()?;
        let lr = o.lr_at(state.step);
        let grad_norm = opt.step(&grads, o, lr, state.step + 1)?;
        if let Some(p) = probe.as_mut() {
            p.head.step(&grads, o, lr, state.step + 1)?;
        }
        if let Some(h) = scene.as_mut() {
            h.head.step(&grads, o, lr, state.step + 1)?;
        }
        state.step += 1;
        state.losses.push(lv);
        let dt = t0.elapsed().as_secs_f64();
        state.train_seconds += dt;
        let go_on = on_step(&StepInfo { step: state.step, steps: o.steps, loss: lv, lr, grad_norm, seconds: dt });
        if !go_on || state.step % o.checkpoint_every == 0 || state.step == o.steps {
            if !val.is_empty() {
                let vl = mean_loss(&vm.model, &tok, &val, o.batch_size, dev)?;
                state.val_losses.push((state.step, vl));
            }
            let mut heads = Vec::new();
            if let Some(p) = &probe {
                heads.push((STOP_PROBE_FILE, &p.head));
            }
            if let Some(h) = &scene {
                heads.push((crate::scene::SCENE_HEAD_FILE, &h.head));
            }
            save_checkpoint(out, cfg, &vm.varmap, &opt, &heads, &state)?;
        }
        if !go_on {
            break;
        }
    }
    let done = state.step - resumed_from;
    let secs = t_start.elapsed().as_secs_f64();
    let tail = &state.losses[state.losses.len().saturating_sub(50)..];
    let report = SftReport {
        resumed_from,
        val_samples: val.len(),
        final_val_loss: state.val_losses.last().map(|x| x.1),
        final_train_loss: tail.iter().sum::<f32>() / tail.len().max(1) as f32,
        step_seconds: if done > 0 { secs / done as f64 } else { 0.0 },
        samples_per_second: if secs > 0.0 { (done as usize * o.batch_size) as f64 / secs } else { 0.0 },
        state,
    };
    Ok((report, vm))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::ColourJitter;
    use candle_core::DType;

    #[test]
    fn schedule_warms_up_then_decays() {
        let o = SftOptions { steps: 100, warmup_steps: 10, lr: 1e-3, min_lr: 1e-5, ..Default::default() };
        assert!((o.lr_at(0) - 1e-4).abs() < 1e-12);
        assert!((o.lr_at(9) - 1e-3).abs() < 1e-12);
        assert!((o.lr_at(10) - 1e-3).abs() < 1e-12);
        assert!(o.lr_at(55) < o.lr_at(30));
        assert!((o.lr_at(100) - 1e-5).abs() < 1e-9);
    }

    /// A sample with no image: what the sample-mix functions look at.
    fn labelled(route: u32, hint: aerodpo_core::DirectionHint, action: &str) -> Sample {
        Sample {
            png: vec![],
            hint,
            description: "x".into(),
            action: action.into(),
            split: "train".into(),
            route,
            step: 0,
            perturbed: false,
            target_frd_m: None,
            scene: None,
        }
    }

    #[test]
    fn climbing_moves_are_repeated() {
        let mk = |action: &str| labelled(0, aerodpo_core::DirectionHint::StraightAhead, action);
        // Down bins: 00 = 5 m up, 39 ≈ 1 m up, 44 ≈ 0.5 m up, 49 level, 98 = 5 m down.
        let data = vec![mk("98 00 49"), mk("00 00 49"), mk("98 39 49"), mk("98 44 49"), mk("98 49 49"), mk("98 98 49")];
        let climbs: Vec<bool> = data.iter().map(is_climb).collect();
        assert_eq!(climbs, [true, true, true, false, false, false]);
        assert!(!is_climb(&mk("00 00 49 LAND")) && !is_climb(&mk("not an action")));
        let o = SftOptions { val_every_route: 0, climb_repeat: 3, ..Default::default() };
        let (train, _) = split_samples(data.clone(), &o);
        assert_eq!(train.len(), 6 + 3 * 2);
        assert_eq!(train.iter().filter(|s| s.action == "98 00 49").count(), 3);
        assert_eq!(train.iter().filter(|s| s.action == "98 49 49").count(), 1);
        let (once, _) = split_samples(data, &SftOptions { climb_repeat: 1, ..o });
        assert_eq!(once.len(), 6);
    }

    #[test]
    fn stops_are_repeated_and_validation_is_held_out_by_route() {
        let mk = |route: u32, action: &str| labelled(route, aerodpo_core::DirectionHint::Here, action);
        let data = vec![mk(0, "10 49 49"), mk(0, "00 49 49 LAND"), mk(1, "10 49 49"), mk(1, "00 49 49 LAND")];
        let o = SftOptions { val_every_route: 2, land_repeat: 3, ..Default::default() };
        let (train, val) = split_samples(data.clone(), &o);
        assert_eq!(val.len(), 2);
        assert!(val.iter().all(|s| s.route == 1));
        assert_eq!(train.len(), 4);
        assert_eq!(train.iter().filter(|s| s.action.ends_with("LAND")).count(), 3);
        let (train, val) = split_samples(data.clone(), &SftOptions { val_every_route: 0, land_repeat: 2, ..o.clone() });
        assert_eq!((train.len(), val.len()), (6, 0));
        // Relabelled stops can be repeated differently from the expert's own.
        let mut data = data;
        data[3].perturbed = true;
        let o2 = SftOptions { val_every_route: 0, land_repeat: 4, relabelled_land_repeat: Some(1), ..o };
        let (train, _) = split_samples(data, &o2);
        let stops = |p: bool| train.iter().filter(|s| s.action.ends_with("LAND") && s.perturbed == p).count();
        assert_eq!((stops(false), stops(true)), (4, 1));
    }

    #[test]
    fn relabelled_samples_near_the_target_can_be_left_out() {
        let at = |perturbed: bool, frd: Option<[f32; 3]>, action: &str| Sample {
            perturbed,
            target_frd_m: frd,
            scene: None,
            ..labelled(0, aerodpo_core::DirectionHint::StraightAhead, action)
        };
        let data = vec![
            at(false, Some([3.0, 0.0, 4.0]), "00 49 49 LAND"), // the expert's own landing, 5 m: kept
            at(true, Some([3.0, 0.0, 4.0]), "00 49 49 LAND"),  // relabelled, 5 m: out
            at(true, Some([0.0, 24.0, 7.0]), "40 49 49"),      // relabelled, 25 m: kept (not closer)
            at(true, Some([20.0, 0.0, 0.0]), "40 49 49"),      // relabelled, 20 m: out
            at(true, None, "00 49 49 LAND"),                   // no recorded offset: kept
        ];
        let o = SftOptions { val_every_route: 0, relabelled_min_target_m: 25.0, ..Default::default() };
        let (train, _) = split_samples(data.clone(), &o);
        let kept: Vec<_> = train.iter().map(|s| (s.perturbed, s.target_distance_m())).collect();
        assert_eq!(kept, vec![(false, Some(5.0)), (true, Some(25.0)), (true, None)]);
        let (all, _) = split_samples(data, &SftOptions { relabelled_min_target_m: 0.0, ..o.clone() });
        assert_eq!(all.len(), 5);
        let bad = SftOptions { relabelled_min_target_m: f32::NAN, ..o };
        assert!(bad.validate().unwrap_err().to_string().contains("--relabelled-min-target"));
    }

    #[test]
    fn stops_with_other_hints_can_be_left_out() {
        use aerodpo_core::DirectionHint::{ForwardLeft, RightRear, StraightAhead};
        let mk = |hint, action: &str| labelled(0, hint, action);
        let data = vec![
            mk(StraightAhead, "00 49 49 LAND"),
            mk(RightRear, "00 49 49 LAND"),
            mk(RightRear, "00 49 98"),
            mk(ForwardLeft, "00 49 49 LAND"),
        ];
        let keep = Some(vec![StraightAhead, ForwardLeft]);
        let o = SftOptions { val_every_route: 0, stop_hints: keep, land_repeat: 2, ..Default::default() };
        let (train, _) = split_samples(data, &o);
        let got: Vec<_> = train.iter().map(|s| (s.hint, s.is_landing())).collect();
        // The right-rear stop is gone (its move stays); the kept stops are repeated.
        assert_eq!(
            got,
            vec![
                (StraightAhead, true),
                (RightRear, false),
                (ForwardLeft, true),
                (StraightAhead, true),
                (ForwardLeft, true)
            ]
        );
        let none = SftOptions { stop_hints: Some(vec![]), ..o };
        assert!(none.validate().unwrap_err().to_string().contains("--stop-hints"));
    }

    #[test]
    fn hint_balance_makes_no_hint_predict_the_stop() {
        use aerodpo_core::DirectionHint::{Left, StraightAhead};
        let mk = |hint, action: &str| labelled(0, hint, action);
        // 2 stops and 18 moves straight ahead, 2 stops and 2 turns to the left:
        // alone, "to your left" is a coin toss between landing and turning.
        let mut data: Vec<Sample> = (0..18).map(|_| mk(StraightAhead, "50 49 49")).collect();
        data.extend([mk(StraightAhead, "00 49 49 LAND"), mk(StraightAhead, "00 49 49 LAND")]);
        data.extend([mk(Left, "00 49 00"), mk(Left, "00 49 00"), mk(Left, "00 49 49 LAND"), mk(Left, "00 49 49 LAND")]);
        let f = balance_stops_by_hint(&mut data);
        let i = |h| aerodpo_core::DirectionHint::ALL.iter().position(|&x| x == h).unwrap();
        // The mix stops on 4 of 20 moves (0.2); "left" needs 2 / 0.2 = 10 moves: 5× its 2.
        assert_eq!((f[i(StraightAhead)], f[i(Left)]), (1, 5));
        let left = data.iter().filter(|s| s.hint == Left).count();
        assert_eq!((data.len(), left), (24 + 8, 12));
        assert_eq!(data.iter().filter(|s| s.action.ends_with("LAND")).count(), 4, "stops are not repeated");
        // Nothing to balance without stops.
        let mut moves = vec![mk(Left, "00 49 00")];
        assert_eq!(balance_stops_by_hint(&mut moves), [1; 8]);
        assert_eq!(moves.len(), 1);
    }

    #[test]
    fn batches_cover_each_epoch_once_and_are_seeded() {
        let n = 13;
        let mut seen = vec![0; n];
        // 13 samples × 2 epochs = 26 positions = 13 steps of 2.
        for s in 0..13 {
            for i in batch_indices(n, 2, 5, s) {
                seen[i] += 1;
            }
        }
        assert!(seen.iter().all(|&c| c == 2), "{seen:?}");
        assert_eq!(batch_indices(n, 4, 5, 3), batch_indices(n, 4, 5, 3));
        assert_ne!(batch_indices(n, 4, 5, 0), batch_indices(n, 4, 6, 0));
    }

    #[test]
    fn adamw_moments_keep_no_graph_alive() {
        // The gradient of a weight that multiplies an activation references that
        // activation's graph unless detached; moments built from it would chain
        // every step's forward graph (memory growing by a batch's activations per step).
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let w = vb.get_with_hints((3, 1), "w", candle_nn::Init::Const(0.5)).unwrap();
        let x = vb.get_with_hints((4, 3), "x", candle_nn::Init::Const(1.0)).unwrap();
        let mut opt = AdamW::new(&vm).unwrap();
        let o = SftOptions::default();
        for t in 1..=3 {
            let act = x.sqr().unwrap();
            let loss = act.matmul(&w).unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            assert!(grads.get(&w).unwrap().track_op(), "the case under test: a gradient that tracks its graph");
            opt.step(&grads, &o, 1e-2, t).unwrap();
        }
        assert!(opt.moments().all(|m| !m.track_op()), "a moment references a graph");
        assert!(vm.all_vars().iter().all(|v| v.as_tensor().is_variable()));
    }

    #[test]
    fn text_first_refuses_the_stop_probe() {
        let o = SftOptions { text_first: true, ..Default::default() };
        assert!(o.validate().is_ok());
        let e = SftOptions { stop_probe: 1.0, ..o }.validate().unwrap_err();
        assert!(e.to_string().contains("--text-first"), "{e}");
    }

    #[test]
    fn hint_dropout_is_seeded_and_near_its_rate() {
        assert_eq!(hint_dropped(8, 3, 10, 0.0), vec![false; 8]);
        assert_eq!(hint_dropped(8, 3, 10, 0.3), hint_dropped(8, 3, 10, 0.3));
        assert_ne!(
            (0..20).map(|s| hint_dropped(8, 3, s, 0.3)).collect::<Vec<_>>(),
            (0..20).map(|s| hint_dropped(8, 4, s, 0.3)).collect::<Vec<_>>()
        );
        let dropped: usize = (0..500).map(|s| hint_dropped(8, 1, s, 0.25).iter().filter(|&&d| d).count()).sum();
        let rate = dropped as f64 / 4000.0;
        assert!((0.22..0.28).contains(&rate), "rate {rate}");
        let bad = SftOptions { hint_dropout: 1.0, ..Default::default() };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn colour_jitter_changes_the_pixels_only_and_is_bounded() {
        let mut s = labelled(3, aerodpo_core::DirectionHint::Left, "05 00 00");
        let img = image::RgbImage::from_fn(8, 16, |x, y| image::Rgb([(x * 30) as u8, (y * 15) as u8, 90]));
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        s.png = png;
        s.description = "a large red cylindrical water tank on a rooftop".into();
        let samples = vec![s];
        let (plain, acts) = shown_inputs(&samples, &[0], &[], &[]).unwrap();
        let swap = ColourJitter { order: [2, 1, 0], ..ColourJitter::IDENTITY };
        let (jittered, acts_j) = shown_inputs(&samples, &[0], &[], &[swap]).unwrap();
        assert_eq!(acts, acts_j);
        // A shuffled image no longer shows the red: the description loses the word.
        assert_eq!(plain[0].description, "a large red cylindrical water tank on a rooftop");
        assert_eq!(jittered[0].description, "a large cylindrical water tank on a rooftop");
        let tint = ColourJitter { brightness: 5.0, ..ColourJitter::IDENTITY };
        assert_eq!(shown_inputs(&samples, &[0], &[], &[tint]).unwrap().0[0].description, plain[0].description);
        assert_eq!((plain[0].width, plain[0].height), (jittered[0].width, jittered[0].height));
        assert_eq!(plain[0].rgb, img.into_raw());
        for (a, b) in jittered[0].rgb.chunks_exact(3).zip(plain[0].rgb.chunks_exact(3)) {
            assert_eq!(a, [b[2], b[1], b[0]]);
        }
        for bad in [-0.1, 1.5, f64::NAN] {
            assert!(SftOptions { colour_jitter: bad, ..Default::default() }.validate().is_err(), "{bad}");
        }
        assert!(SftOptions { colour_jitter: 1.0, ..Default::default() }.validate().is_ok());
    }

    #[test]
    fn aux_answers_encode_the_offset_and_draws_are_seeded() {
        assert_eq!(aux_answer([10.0, 0.0, 5.0]), "10 54 49");
        assert_eq!(aux_answer([0.0, 3.0, -2.0]), "03 47 74");
        assert_eq!(aux_answer([-200.0, 0.0, 80.0]), "98 98 98");
        assert!(aux_answer([-5.0, -0.001, 0.0]).ends_with(" 00"));
        for t in [[1.0f32, 2.0, 3.0], [-40.0, 7.0, -60.0], [0.0, 0.0, 0.0]] {
            assert!(aux_answer(t).parse::<aerodpo_core::Decision>().is_ok(), "{t:?}");
        }
        assert_eq!(shown_at(8, 2, 5, 0.3, 0.0).iter().filter(|s| **s == Shown::AuxTarget).count(), 0);
        assert_eq!(shown_at(8, 2, 5, 0.3, 0.5), shown_at(8, 2, 5, 0.3, 0.5));
        // The hint draws do not depend on the auxiliary rate.
        let no_aux: Vec<bool> = shown_at(8, 2, 5, 0.3, 0.0).iter().map(|s| *s == Shown::WithoutHint).collect();
        assert_eq!(no_aux, hint_dropped(8, 2, 5, 0.3));
        let n: usize =
            (0..500).map(|st| shown_at(8, 1, st, 0.0, 0.4).iter().filter(|s| **s == Shown::AuxTarget).count()).sum();
        assert!((0.37..0.43).contains(&(n as f64 / 4000.0)), "{n}");
        assert!(SftOptions { aux_target: 1.0, ..Default::default() }.validate().is_err());
    }
}
