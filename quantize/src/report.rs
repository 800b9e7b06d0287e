//! The quality report: what quantization does to the *policy*, not to the
//! logits. On `N` observations recorded from the world (the expert's flights
//! over a split, a fixed set for a given seed), each quantized form decides and
//! is compared with the unquantized model: action agreement (identical
//! `FF DD YY[ LAND]`), mean |Δbin| per axis, file sizes and decision latency —
//! and, when asked, closed-loop SR/CR of each form on a test split.

use crate::modeldir::quantize_model_dir;
use crate::QuantType;
use aerodpo_core::{Axis, Decision, UserTurn};
use aerodpo_runtime::model_dir::{MMPROJ_FILE, MODEL_FILE};
use aerodpo_runtime::{LlamaConfig, LlamaPolicy, Observation, Policy};
use aerodpo_sim::metrics::{evaluate, EvalReport};
use aerodpo_sim::{expert_observations, Catalog, PolicyPilot, RecordedObservation, Split};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The figures of one form.
#[derive(Debug, Clone, Serialize)]
pub struct FormReport {
    /// `reference` for the unquantized model, else the type name.
    pub form: String,
    /// model.gguf bytes.
    pub model_bytes: u64,
    /// mmproj.gguf bytes.
    pub mmproj_bytes: u64,
    /// Fraction of observations with exactly the reference's action text.
    pub agreement: f64,
    /// Mean |Δbin| against the reference per axis: forward, down, yaw.
    pub mean_abs_dbin: [f64; 3],
    /// Fraction with the same LAND flag.
    pub land_agreement: f64,
    /// Median decision latency, ms.
    pub latency_ms_median: f64,
    /// 90th percentile decision latency, ms.
    pub latency_ms_p90: f64,
    /// Closed-loop metrics, when episodes were asked for.
    pub closed_loop: Option<EvalReport>,
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct QualityReport {
    /// The model directory judged.
    pub model: PathBuf,
    /// Observations compared.
    pub observations: usize,
    /// Split they were recorded on.
    pub observation_split: String,
    /// View size, px.
    pub view_size: u32,
    /// Decoder threads.
    pub threads: u32,
    /// The unquantized model first, then each type.
    pub forms: Vec<FormReport>,
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct ReportConfig {
    /// The unquantized model directory.
    pub model: PathBuf,
    /// Types to quantize to and judge.
    pub types: Vec<QuantType>,
    /// Observations to compare on.
    pub observations: usize,
    /// Split the observations are recorded on.
    pub observation_split: Split,
    /// View size the model expects.
    pub view_size: u32,
    /// Closed-loop episodes per form (0 = none) and their split.
    pub episodes: u32,
    /// Split of the closed-loop episodes.
    pub split: Split,
    /// Decoder threads (None = physical cores).
    pub threads: Option<u32>,
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template("{msg:>18} [{bar:30}] {pos}/{len} {per_sec} ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    b.set_message(what.to_string());
    b
}

fn judge(
    dir: &Path,
    form: &str,
    obs: &[RecordedObservation],
    reference: Option<&[Decision]>,
    cfg: &ReportConfig,
    catalog: &Catalog,
) -> Result<(FormReport, Vec<Decision>)> {
    let lc = LlamaConfig { n_threads: cfg.threads, n_threads_batch: cfg.threads, ..LlamaConfig::default() };
    let mut policy =
        LlamaPolicy::load(dir, &lc).with_context(|| format!("loading the {form} model from {}", dir.display()))?;
    let mut decisions = Vec::with_capacity(obs.len());
    let mut lat = Vec::with_capacity(obs.len());
    let pb = bar(obs.len() as u64, form);
    for o in obs {
        let turn = UserTurn::new(o.hint, &o.description)?;
        let ob = Observation::new(&o.rgb, o.view, o.view * 2, &turn)?;
        let out = policy.decide(&ob).with_context(|| format!("{form} model deciding"))?;
        decisions.push(out.decision);
        lat.push(out.timings.total_ms);
        pb.inc(1);
    }
    pb.finish_and_clear();
    let reference = reference.unwrap_or(&decisions);
    let n = obs.len().max(1) as f64;
    let same = decisions.iter().zip(reference).filter(|(a, b)| a == b).count() as f64 / n;
    let land = decisions.iter().zip(reference).filter(|(a, b)| a.land == b.land).count() as f64 / n;
    let mut dbin = [0.0; 3];
    for (a, b) in decisions.iter().zip(reference) {
        for (k, axis) in Axis::ALL.iter().enumerate() {
            dbin[k] += (a.bins.get(*axis) as f64 - b.bins.get(*axis) as f64).abs() / n;
        }
    }
    let closed_loop = if cfg.episodes > 0 {
        let mut pilot = PolicyPilot::new(policy, cfg.view_size, form)?;
        let pb = bar(cfg.episodes as u64, &format!("{form} flights"));
        let (rep, _) = evaluate(catalog, cfg.split, cfg.episodes, &mut pilot, |_, _| pb.inc(1))?;
        pb.finish_and_clear();
        Some(rep)
    } else {
        None
    };
    let size = |f: &str| std::fs::metadata(dir.join(f)).map(|m| m.len()).unwrap_or(0);
    Ok((
        FormReport {
            form: form.to_string(),
            model_bytes: size(MODEL_FILE),
            mmproj_bytes: size(MMPROJ_FILE),
            agreement: same,
            mean_abs_dbin: dbin,
            land_agreement: land,
            latency_ms_median: quantile(&mut lat.clone(), 0.5),
            latency_ms_p90: quantile(&mut lat, 0.9),
            closed_loop,
        },
        decisions,
    ))
}

/// Quantizes the model to each type (in a temporary directory) and judges every form.
pub fn quality_report(cfg: &ReportConfig) -> Result<QualityReport> {
    let catalog = Catalog::new();
    let obs = expert_observations(&catalog, cfg.observation_split, cfg.observations, cfg.view_size)
        .context("recording observations from the world")?;
    let work = tempfile::tempdir().context("creating a temporary directory for the quantized forms")?;
    // Work on a copy so the source card is not touched by a report.
    let src = work.path().join("reference");
    std::fs::create_dir(&src)?;
    for e in std::fs::read_dir(&cfg.model).with_context(|| format!("reading {}", cfg.model.display()))? {
        let p = e?.path();
        if p.is_file() {
            if let Some(name) = p.file_name() {
                std::fs::copy(&p, src.join(name)).with_context(|| format!("copying {}", p.display()))?;
            }
        }
    }
    let (reference, ref_decisions) = judge(&src, "reference", &obs, None, cfg, &catalog)?;
    let mut forms = vec![reference];
    let dirs = quantize_model_dir(&src, &cfg.types, work.path(), false, cfg.threads.unwrap_or(0) as usize)?;
    for d in dirs {
        let (f, _) = judge(&d.dir, d.ty.name(), &obs, Some(&ref_decisions), cfg, &catalog)?;
        forms.push(f);
    }
    Ok(QualityReport {
        model: cfg.model.clone(),
        observations: obs.len(),
        observation_split: cfg.observation_split.to_string(),
        view_size: cfg.view_size,
        threads: cfg.threads.unwrap_or_else(aerodpo_runtime::llama::physical_cores),
        forms,
    })
}

impl QualityReport {
    /// A Markdown table of the forms (for model cards).
    pub fn table(&self) -> String {
        let mut s = String::from(
            "| form | model.gguf | agreement | mean \\|Δbin\\| (fwd, down, yaw) | LAND agreement | latency median / p90 | SR | CR |\n|---|---|---|---|---|---|---|---|\n",
        );
        for f in &self.forms {
            let (sr, cr) = match &f.closed_loop {
                Some(r) => (format!("{:.3}", r.sr), format!("{:.3}", r.cr)),
                None => ("–".into(), "–".into()),
            };
            s.push_str(&format!(
                "| {} | {} B | {:.1} % | {:.2}, {:.2}, {:.2} | {:.1} % | {:.2} / {:.2} ms | {} | {} |\n",
                f.form,
                f.model_bytes,
                100.0 * f.agreement,
                f.mean_abs_dbin[0],
                f.mean_abs_dbin[1],
                f.mean_abs_dbin[2],
                100.0 * f.land_agreement,
                f.latency_ms_median,
                f.latency_ms_p90,
                sr,
                cr
            ));
        }
        s
    }
}
