//! Where a label is lost: linear probes of a checkpoint's features against the
//! stop label (`stop`, the default) or against "the teacher climbs" (`climb`:
//! a move climbing at least 1 m, [`sft::is_climb`]). For every sample: the image
//! embeddings (projector output) averaged over the image tokens, the same
//! averaged per view (front, down), the front view's embeddings pooled over a
//! 3 × 3 grid (where in the view a wall is), and the decoder's final hidden state
//! at the position that predicts the first action token (what the answer is read
//! from). A ridge regression on each feature set is fitted on `TRAIN_DIR`'s
//! samples (its strength chosen on the last fifth of them) and scored by ROC AUC
//! on `EVAL_DIR`, beside the model's own score (the log-probability of the stop
//! `00 49 49 LAND`, or of the 5 m climb forward `98 00 49`).
//!
//! A checkpoint trained with `sft --stop-probe` also gets its own probe scored.
//!
//! `cargo run -p aerodpo-trainer --example hidden_probe -- CKPT TRAIN_DIR EVAL_DIR [MAX_TRAIN] [stop|climb]`
use aerodpo_trainer::{checkpoint, demos, llama::Tokenizer, obs::Observation, sft, sft::Shown, train, TinyVla};
use anyhow::{bail, Context, Result};
use candle_core::{Device, IndexOp, Tensor};

/// ROC AUC of `score` against `label` (0.5: no information).
fn auc(score: &[f64], label: &[bool]) -> f64 {
    aerodpo_trainer::eval::roc_auc(&score.iter().copied().zip(label.iter().copied()).collect::<Vec<_>>())
}

/// Features of the samples: (mean image embedding, front mean ‖ down mean,
/// front pooled 3 × 3, answer-position hidden), and the model's log-probability of `own_action`.
type Feats = (Vec<Vec<f64>>, Vec<Vec<f64>>, Vec<Vec<f64>>, Vec<Vec<f64>>, Vec<f64>);

fn features(
    model: &TinyVla,
    tok: &Tokenizer,
    samples: &[demos::Sample],
    own_action: &str,
    dev: &Device,
) -> Result<Feats> {
    let (mut img, mut views, mut grid3, mut hid, mut own) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let cfg = model.config().clone();
    let grid = cfg.vision.image_size / cfg.vision.patch_size;
    for chunk in samples.chunks(16) {
        let obs = chunk
            .iter()
            .map(|s| Ok(sft::shown_sample(s, Shown::AsRecorded)?.0))
            .collect::<Result<Vec<Observation>>>()?;
        let acts = vec![own_action.to_string(); chunk.len()];
        let b = train::ActionBatch::new(model, tok, &obs, &acts, dev)?;
        own.extend(train::action_logps(model, &b)?.to_vec1::<f32>()?.into_iter().map(f64::from));
        // Image embeddings (B, N, D): the 96 × 192 mosaic padded to a square is
        // the middle half of the columns (stretched, all of them); the front view
        // is the top half of the rows.
        let e = model.vision.forward(&b.pixels)?;
        let (bsz, _, d) = e.dims3()?;
        let e4 = e.reshape((bsz, grid, grid, d))?;
        let (c0, c1) = match cfg.mosaic.fit {
            aerodpo_core::ImageFit::Pad => (grid / 4, grid - grid / 4),
            aerodpo_core::ImageFit::Stretch => (0, grid),
        };
        let fv = e4.i((.., ..grid / 2, c0..c1, ..))?;
        let front = fv.mean((1, 2))?;
        let down = e4.i((.., grid / 2.., c0..c1, ..))?.mean((1, 2))?;
        let mean = e.mean(1)?;
        // The front view's (grid/2)² tokens pooled over a 3 × 3 grid of regions.
        let (rows, cols) = ((grid / 2) / 3, (c1 - c0) / 3);
        let mut regions = Vec::with_capacity(9);
        for r in 0..3 {
            for c in 0..3 {
                regions.push(fv.i((.., r * rows..(r + 1) * rows, c * cols..(c + 1) * cols, ..))?.mean((1, 2))?);
            }
        }
        let h = model.hidden(&b.pixels, &b.prefix, &b.suffix)?;
        let (_, l, dh) = h.dims3()?;
        let at = h.reshape((bsz * l, dh))?.index_select(&b.answer_rows, 0)?;
        let rows2 = |t: &Tensor| -> Result<Vec<Vec<f64>>> {
            Ok(t.to_vec2::<f32>()?.into_iter().map(|r| r.into_iter().map(f64::from).collect()).collect())
        };
        img.extend(rows2(&mean)?);
        views.extend(rows2(&Tensor::cat(&[front, down], 1)?)?);
        grid3.extend(rows2(&Tensor::cat(&regions, 1)?)?);
        hid.extend(rows2(&at)?);
    }
    Ok((img, views, grid3, hid, own))
}

/// Solves `a x = b` (a: n × n, row-major) by Gaussian elimination with partial pivoting.
fn solve(mut a: Vec<f64>, mut b: Vec<f64>, n: usize) -> Result<Vec<f64>> {
    for c in 0..n {
        let p = (c..n).max_by(|&i, &j| a[i * n + c].abs().total_cmp(&a[j * n + c].abs())).unwrap_or(c);
        if a[p * n + c].abs() < 1e-12 {
            bail!("singular system");
        }
        for k in 0..n {
            a.swap(c * n + k, p * n + k);
        }
        b.swap(c, p);
        for r in c + 1..n {
            let f = a[r * n + c] / a[c * n + c];
            for k in c..n {
                a[r * n + k] -= f * a[c * n + k];
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = vec![0.0; n];
    for r in (0..n).rev() {
        let s: f64 = (r + 1..n).map(|k| a[r * n + k] * x[k]).sum();
        x[r] = (b[r] - s) / a[r * n + r];
    }
    Ok(x)
}

/// Ridge regression of `y` (±1) on standardised `x` with an intercept: the weights and the standardisation.
struct Ridge {
    mean: Vec<f64>,
    scale: Vec<f64>,
    w: Vec<f64>,
}

impl Ridge {
    fn fit(x: &[Vec<f64>], y: &[bool], lambda: f64) -> Result<Self> {
        let d = x[0].len();
        let n = x.len() as f64;
        let mean: Vec<f64> = (0..d).map(|k| x.iter().map(|r| r[k]).sum::<f64>() / n).collect();
        let scale: Vec<f64> =
            (0..d).map(|k| (x.iter().map(|r| (r[k] - mean[k]).powi(2)).sum::<f64>() / n).sqrt().max(1e-9)).collect();
        let z: Vec<Vec<f64>> =
            x.iter().map(|r| (0..d).map(|k| (r[k] - mean[k]) / scale[k]).chain([1.0]).collect()).collect();
        let m = d + 1;
        let mut a = vec![0.0; m * m];
        let mut b = vec![0.0; m];
        for (r, &yy) in z.iter().zip(y) {
            let t = if yy { 1.0 } else { -1.0 };
            for i in 0..m {
                b[i] += r[i] * t;
                for j in 0..m {
                    a[i * m + j] += r[i] * r[j];
                }
            }
        }
        for i in 0..d {
            a[i * m + i] += lambda * n;
        }
        Ok(Ridge { w: solve(a, b, m)?, mean, scale })
    }

    fn score(&self, x: &[f64]) -> f64 {
        let d = self.mean.len();
        (0..d).map(|k| (x[k] - self.mean[k]) / self.scale[k] * self.w[k]).sum::<f64>() + self.w[d]
    }
}

/// Fits on the first four fifths of `train` for each λ, keeps the best on the last fifth, refits on all and scores `eval`.
fn probe(train: &[Vec<f64>], ytr: &[bool], eval: &[Vec<f64>], yev: &[bool]) -> Result<(f64, f64, f64)> {
    let cut = train.len() * 4 / 5;
    let mut best = (f64::NEG_INFINITY, 1.0);
    for lambda in [1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0] {
        let r = Ridge::fit(&train[..cut], &ytr[..cut], lambda)?;
        let s: Vec<f64> = train[cut..].iter().map(|x| r.score(x)).collect();
        let a = auc(&s, &ytr[cut..]);
        if a > best.0 {
            best = (a, lambda);
        }
    }
    let r = Ridge::fit(train, ytr, best.1)?;
    let s: Vec<f64> = eval.iter().map(|x| r.score(x)).collect();
    Ok((auc(&s, yev), best.1, best.0))
}

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 4 {
        bail!("usage: hidden_probe CHECKPOINT TRAIN_DIR EVAL_DIR [MAX_TRAIN] [stop|climb]");
    }
    let (label, own_action): (fn(&demos::Sample) -> bool, &str) = match a.get(5).map(String::as_str) {
        None | Some("stop") => (|s| s.action.ends_with("LAND"), "00 49 49 LAND"),
        Some("climb") => (sft::is_climb, "98 00 49"),
        Some(other) => bail!("unknown label {other:?}: expected stop or climb"),
    };
    let dev = Device::Cpu;
    let (cfg, vm) = checkpoint::load(std::path::Path::new(&a[1]), &dev)?;
    let tok = Tokenizer::for_config(&cfg)?;
    let mut tr = demos::read_dir(std::path::Path::new(&a[2]))?;
    let max: usize = a.get(4).map(|m| m.parse()).transpose().context("MAX_TRAIN")?.unwrap_or(3000);
    // Every k-th sample, so that the training set spans all routes of the directory.
    let step = (tr.len() / max.max(1)).max(1);
    tr = tr.into_iter().step_by(step).take(max).collect();
    let ev = demos::read_dir(std::path::Path::new(&a[3]))?;
    let ytr: Vec<bool> = tr.iter().map(label).collect();
    let yev: Vec<bool> = ev.iter().map(label).collect();
    let (ti, tv, tg, th, _) = features(&vm.model, &tok, &tr, own_action, &dev)?;
    let (ei, evw, eg, eh, own) = features(&vm.model, &tok, &ev, own_action, &dev)?;
    println!(
        "train {} ({} positive), eval {} ({} positive); model's own score ({own_action}) AUC {:.3}",
        tr.len(),
        ytr.iter().filter(|y| **y).count(),
        ev.len(),
        yev.iter().filter(|y| **y).count(),
        auc(&own, &yev)
    );
    let probe_file = std::path::Path::new(&a[1]).join(sft::STOP_PROBE_FILE);
    if own_action.ends_with("LAND") && probe_file.is_file() {
        let p = sft::StopProbe::from_file(&probe_file, cfg.text.hidden_size, &dev).map_err(anyhow::Error::msg)?;
        let rows: Vec<f32> = eh.iter().flatten().map(|&x| x as f32).collect();
        let h = Tensor::from_vec(rows, (eh.len(), cfg.text.hidden_size), &dev)?;
        let s: Vec<f64> = p.logits(&h)?.to_vec1::<f32>()?.into_iter().map(f64::from).collect();
        println!("the checkpoint's own stop probe          AUC {:.3}", auc(&s, &yev));
    }
    for (name, t, e) in [
        ("image embeddings, mean", &ti, &ei),
        ("image embeddings, front | down means", &tv, &evw),
        ("image embeddings, front 3 x 3 regions", &tg, &eg),
        ("decoder hidden at the answer", &th, &eh),
    ] {
        let (a_ev, lambda, a_val) = probe(t, &ytr, e, &yev)?;
        println!("{name:<38} probe AUC {a_ev:.3} (λ {lambda:e}, validation {a_val:.3})");
    }
    Ok(())
}
