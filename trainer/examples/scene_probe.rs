//! What a checkpoint trained with `sft --scene-aux` sees: its scene head
//! (`ckpt/scene_head.safetensors`) scored on demonstrations recorded with
//! `demos --scene-cells` that it was not trained on.
//!
//! * nearness per patch (front and down views apart): mean squared error and
//!   R² against always answering the evaluation set's mean;
//! * the target per patch: ROC AUC of the head's logit against "a quarter or
//!   more of the patch is the target";
//! * the stop: ROC AUC of the largest target logit in the down view against
//!   "the sample's action is a stop" — is the described object below when
//!   the teacher lands?
//!
//! `cargo run -p aerodpo-trainer --example scene_probe -- CKPT EVAL_DIR [MAX]`
use aerodpo_trainer::scene::{self, SceneHead};
use aerodpo_trainer::{checkpoint, demos, eval::roc_auc, llama::Tokenizer, sft, sft::Shown, train};
use anyhow::{bail, Context, Result};
use candle_core::Device;

/// Running sums of squared error and of the target for R².
#[derive(Default)]
struct Fit {
    n: f64,
    se: f64,
    sum: f64,
    sum2: f64,
}

impl Fit {
    fn add(&mut self, pred: f64, want: f64) {
        self.n += 1.0;
        self.se += (pred - want).powi(2);
        self.sum += want;
        self.sum2 += want * want;
    }
    fn report(&self, name: &str) {
        let var = self.sum2 / self.n - (self.sum / self.n).powi(2);
        let mse = self.se / self.n;
        println!("{name:<22} patches {:>7}  MSE {mse:.4}  R² {:.3}", self.n, 1.0 - mse / var.max(1e-12));
    }
}

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 3 {
        bail!("usage: scene_probe CKPT EVAL_DIR [MAX]");
    }
    let dev = Device::Cpu;
    let (cfg, vm) = checkpoint::load(std::path::Path::new(&a[1]), &dev)?;
    let head_file = std::path::Path::new(&a[1]).join(scene::SCENE_HEAD_FILE);
    let head = SceneHead::from_file(&head_file, cfg.text.hidden_size, &dev)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{} has no scene head: was it trained with --scene-aux?", a[1]))?;
    let max: usize = a.get(3).map(|s| s.parse()).transpose()?.unwrap_or(usize::MAX);
    let samples: Vec<demos::Sample> =
        demos::read_dir(std::path::Path::new(&a[2]))?.into_iter().filter(|s| s.scene.is_some()).take(max).collect();
    if samples.is_empty() {
        bail!("{}: no sample has scene cells (record with demos --scene-cells)", a[2]);
    }
    let tok = Tokenizer::for_config(&cfg)?;
    let n = cfg.image_tokens();
    // Image tokens are row-major over the square: the front view's rows are the first half.
    let half = n / 2;
    let (mut front, mut down) = (Fit::default(), Fit::default());
    let (mut patches, mut stops) = (Vec::new(), Vec::new());
    for chunk in (0..samples.len()).collect::<Vec<_>>().chunks(16) {
        let obs = chunk
            .iter()
            .map(|&i| Ok(sft::shown_sample(&samples[i], Shown::AsRecorded)?.0))
            .collect::<Result<Vec<_>>>()?;
        let acts = vec!["98 49 49".to_string(); chunk.len()];
        let b = train::ActionBatch::new(&vm.model, &tok, &obs, &acts, &dev)?;
        let y = head.forward(&vm.model.vision.forward(&b.pixels)?)?.to_vec3::<f32>()?;
        let t = scene::scene_targets(&cfg, &samples, chunk, &dev).map_err(anyhow::Error::msg)?.context("no cells")?;
        let (near, object, mask) = (t.near.to_vec2::<f32>()?, t.object.to_vec2::<f32>()?, t.mask.to_vec2::<f32>()?);
        for (j, &i) in chunk.iter().enumerate() {
            let mut best_down = f64::NEG_INFINITY;
            for p in (0..n).filter(|&p| mask[j][p] > 0.0) {
                let (pn, pz) = (f64::from(y[j][p][0]), f64::from(y[j][p][1]));
                let fit = if p < half { &mut front } else { &mut down };
                fit.add(pn, f64::from(near[j][p]));
                patches.push((pz, object[j][p] >= 0.25));
                if p >= half {
                    best_down = best_down.max(pz);
                }
            }
            stops.push((best_down, samples[i].is_landing()));
        }
    }
    println!("{} samples of {} ({} stops)", samples.len(), a[2], stops.iter().filter(|s| s.1).count());
    front.report("nearness, front view");
    down.report("nearness, down view");
    let pos = patches.iter().filter(|p| p.1).count();
    println!("target per patch       patches {:>7}  with target {pos}  AUC {:.3}", patches.len(), roc_auc(&patches));
    println!("stop from the down view                          AUC {:.3}", roc_auc(&stops));
    Ok(())
}
