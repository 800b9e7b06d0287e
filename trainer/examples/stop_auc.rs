//! How well a checkpoint ranks stops: for every sample of a demonstration
//! directory, the log-probability of the stop `00 49 49 LAND` with the sample's
//! hint and without it, and the ROC AUC of that score against the label
//! (threshold-free: 0.5 = the stop is not seen at all).
//!
//! `cargo run -p aerodpo-trainer --example stop_auc -- CKPT DATA_DIR [MAX]`
//! (`--text-first` anywhere for a model trained with `sft --text-first`)
use aerodpo_trainer::{
    checkpoint, demos, infer, llama::Tokenizer, obs::Observation, sft, sft::Shown, train, MAX_ACTION_TOKENS,
};
use candle_core::Device;

fn auc(scores: &[(f32, bool)]) -> f64 {
    aerodpo_trainer::eval::roc_auc(&scores.iter().map(|&(s, y)| (f64::from(s), y)).collect::<Vec<_>>())
}

fn main() -> anyhow::Result<()> {
    let mut a: Vec<String> = std::env::args().collect();
    let text_first = a.iter().any(|x| x == "--text-first");
    a.retain(|x| x != "--text-first");
    if a.len() < 3 {
        anyhow::bail!("usage: stop_auc CHECKPOINT DEMOS_DIR [MAX_SAMPLES]");
    }
    let dev = Device::Cpu;
    let (cfg, vm) = checkpoint::load(std::path::Path::new(&a[1]), &dev)?;
    let mut tok = Tokenizer::for_config(&cfg)?;
    tok.set_text_first(text_first);
    let mut samples = demos::read_dir(std::path::Path::new(&a[2]))?;
    if let Some(m) = a.get(3) {
        samples.truncate(m.parse()?);
    }
    let (mut with, mut without) = (Vec::new(), Vec::new());
    for chunk in samples.chunks(16) {
        for drop in [false, true] {
            let shown = if drop { Shown::WithoutHint } else { Shown::AsRecorded };
            let obs = chunk
                .iter()
                .map(|s| Ok(sft::shown_sample(s, shown)?.0))
                .collect::<anyhow::Result<Vec<Observation>>>()?;
            let acts = vec!["00 49 49 LAND".to_string(); chunk.len()];
            let lp = train::PrefixGroups::new(&vm.model, &tok, &obs, &acts, &dev)?.action_logps(&vm.model)?;
            for (s, l) in chunk.iter().zip(lp) {
                let y = s.action.ends_with("LAND");
                if drop {
                    without.push((l, y))
                } else {
                    with.push((l, y))
                }
            }
        }
    }
    let mean = |v: &[(f32, bool)], y: bool| {
        let f: Vec<f32> = v.iter().filter(|p| p.1 == y).map(|p| p.0).collect();
        f.iter().sum::<f32>() / f.len().max(1) as f32
    };
    println!(
        "samples {} stops {} | AUC with hint {:.3} without {:.3} | mean logp stop|stop {:.2} stop|move {:.2}",
        with.len(),
        with.iter().filter(|p| p.1).count(),
        auc(&with),
        auc(&without),
        mean(&with, true),
        mean(&with, false)
    );
    aux_errors(&vm.model, &tok, &samples, &dev)?;
    Ok(())
}

/// Mean |Δ| of the distance and bearing bins of the auxiliary answer.
fn aux_errors(
    model: &aerodpo_trainer::TinyVla,
    tok: &Tokenizer,
    samples: &[demos::Sample],
    dev: &Device,
) -> anyhow::Result<()> {
    let with: Vec<&demos::Sample> = samples.iter().filter(|s| s.target_frd_m.is_some()).take(100).collect();
    if with.is_empty() {
        return Ok(());
    }
    let bins = |t: &str| -> Vec<f64> { t.split(' ').take(3).filter_map(|x| x.parse().ok()).collect() };
    let truth: Vec<Vec<f64>> =
        with.iter().map(|s| bins(&sft::aux_answer(s.target_frd_m.unwrap_or_default()))).collect();
    let mean: Vec<f64> = (0..3).map(|k| truth.iter().map(|t| t[k]).sum::<f64>() / truth.len() as f64).collect();
    let (mut err, mut base) = ([0f64; 3], [0f64; 3]);
    for (s, t) in with.iter().zip(&truth) {
        let (o, _) = sft::shown_sample(s, Shown::AuxTarget)?;
        let got = bins(&infer::greedy(model, tok, &o, MAX_ACTION_TOKENS, dev)?.text);
        for k in 0..3 {
            // Bearing bins wrap around (00 and 98 are both behind).
            let d = (got.get(k).copied().unwrap_or(mean[k]) - t[k]).abs();
            let m = (mean[k] - t[k]).abs();
            let (d, m) = if k == 2 { (d.min(98.0 - d), m.min(98.0 - m)) } else { (d, m) };
            err[k] += d / with.len() as f64;
            base[k] += m / with.len() as f64;
        }
    }
    println!(
        "aux ({} samples): mean |error| distance {:.1} m (mean answer {:.1}), height {:.1} (mean {:.1}), bearing {:.1} bins (mean {:.1})",
        with.len(),
        err[0],
        base[0],
        err[1],
        base[1],
        err[2],
        base[2]
    );
    Ok(())
}
