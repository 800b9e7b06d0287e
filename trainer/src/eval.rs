//! Closed-loop evaluation of an exported model in the world, through the
//! runtime's [`LlamaPolicy`] in-process: the deployed artifact (GGUF + mmproj,
//! grammar-constrained greedy decoding) is what is judged, not the candle model.

use aerodpo_core::{Decision, UserTurn};
use aerodpo_runtime::{LlamaConfig, LlamaPolicy};
use aerodpo_sim::PolicyPilot;
use anyhow::Context;
use std::path::Path;

/// The world's pilot flying a [`LlamaPolicy`] (the one adapter, [`PolicyPilot`]).
pub type LlamaPilot = PolicyPilot<LlamaPolicy>;

/// Loads the model directory `dir` (model.gguf + mmproj.gguf) as a pilot for
/// views of `view_size` px, with `threads` llama.cpp threads.
pub fn load_pilot(dir: &Path, view_size: u32, threads: u32) -> anyhow::Result<LlamaPilot> {
    let cfg = LlamaConfig {
        n_threads: Some(threads.max(1)),
        n_threads_batch: Some(threads.max(1)),
        n_ctx: 512,
        ..Default::default()
    };
    let policy =
        LlamaPolicy::load(dir, &cfg).with_context(|| format!("loading the model directory {}", dir.display()))?;
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "model".into());
    PolicyPilot::new(policy, view_size, name)
}

/// The policy's decision on a recorded sample (its mosaic and prompt).
pub fn decide_sample(pilot: &mut LlamaPilot, sample: &crate::demos::Sample) -> anyhow::Result<Decision> {
    let (rgb, w, h) = sample.decode_rgb()?;
    let turn = UserTurn::new(sample.hint, &sample.description).context("building the prompt")?;
    pilot.decide_image(&rgb, w as u32, h as u32, &turn)
}

/// The pilots the trainer's commands fly: a model through the runtime, or a
/// non-learning baseline.
pub enum AnyPilot {
    /// A model directory through the runtime's `LlamaPolicy`.
    Model(Box<LlamaPilot>),
    /// `greedy-direction`.
    Greedy(aerodpo_sim::GreedyDirection),
    /// The planner-based `expert`.
    Expert(aerodpo_sim::Expert),
    /// The `reactive` expert.
    Reactive(aerodpo_sim::ReactiveExpert),
}

impl AnyPilot {
    /// `--model DIR` (views of `view_size` px, default the model's
    /// `config.toml`, else 96) or `--baseline greedy-direction|expert|reactive`.
    pub fn choose(
        model: Option<&Path>,
        baseline: Option<&str>,
        view_size: Option<u32>,
        threads: u32,
    ) -> anyhow::Result<Self> {
        Ok(match (model, baseline) {
            (Some(model), _) => {
                let view = match view_size {
                    Some(v) => v,
                    None => {
                        let c = model.join(crate::checkpoint::CONFIG_FILE);
                        if c.is_file() {
                            crate::config::ModelConfig::from_file(&c)?.mosaic.view_size as u32
                        } else {
                            96
                        }
                    }
                };
                AnyPilot::Model(Box::new(load_pilot(model, view, threads)?))
            }
            (None, Some("greedy-direction")) => AnyPilot::Greedy(aerodpo_sim::GreedyDirection),
            (None, Some("expert")) => AnyPilot::Expert(aerodpo_sim::Expert::new()),
            (None, Some("reactive")) => AnyPilot::Reactive(aerodpo_sim::ReactiveExpert::new()),
            (None, Some(b)) => anyhow::bail!("unknown --baseline {b:?}: expected greedy-direction, expert or reactive"),
            (None, None) => anyhow::bail!("give --model DIR or --baseline NAME"),
        })
    }

    /// As a world pilot.
    pub fn pilot(&mut self) -> &mut dyn aerodpo_sim::Pilot {
        match self {
            AnyPilot::Model(p) => p.as_mut(),
            AnyPilot::Greedy(p) => p,
            AnyPilot::Expert(p) => p,
            AnyPilot::Reactive(p) => p,
        }
    }

    /// The model's pilot, when it is one.
    pub fn model(&self) -> Option<&LlamaPilot> {
        match self {
            AnyPilot::Model(p) => Some(p),
            _ => None,
        }
    }
}

/// Offline agreement of a policy with the labels of recorded samples, with the
/// stop decision as a binary classification (stop = ` LAND` or bins `00 49 49`).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Agreement {
    /// Samples scored.
    pub samples: usize,
    /// Identical action texts.
    pub exact: usize,
    /// Samples labelled stop.
    pub label_stops: usize,
    /// Samples the policy stops on.
    pub policy_stops: usize,
    /// Both stop.
    pub both_stop: usize,
}

impl Agreement {
    /// Adds one (label, policy) pair.
    pub fn add(&mut self, label: &Decision, got: &Decision) {
        self.samples += 1;
        self.exact += usize::from(label == got);
        self.label_stops += usize::from(label.is_stop());
        self.policy_stops += usize::from(got.is_stop());
        self.both_stop += usize::from(label.is_stop() && got.is_stop());
    }
}

/// ROC AUC of scores against binary labels, `(score, label)` pairs (the
/// probability that a random positive scores above a random negative; ties
/// count by rank order): 0.5 carries no information, NaN when one class is
/// absent.
pub fn roc_auc(scored: &[(f64, bool)]) -> f64 {
    let mut v = scored.to_vec();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut rank_sum, mut n_pos) = (0f64, 0f64);
    for (i, (_, y)) in v.iter().enumerate() {
        if *y {
            rank_sum += (i + 1) as f64;
            n_pos += 1.0;
        }
    }
    let n_neg = v.len() as f64 - n_pos;
    if n_pos == 0.0 || n_neg == 0.0 {
        return f64::NAN;
    }
    (rank_sum - n_pos * (n_pos + 1.0) / 2.0) / (n_pos * n_neg)
}

#[cfg(test)]
mod tests {
    use super::roc_auc;

    #[test]
    fn roc_auc_ranks_positives_above_negatives() {
        assert_eq!(roc_auc(&[(0.1, false), (0.4, false), (0.6, true), (0.9, true)]), 1.0);
        assert_eq!(roc_auc(&[(0.1, true), (0.4, true), (0.6, false), (0.9, false)]), 0.0);
        // One of the four (positive, negative) pairs is ordered wrongly.
        assert_eq!(roc_auc(&[(0.1, false), (0.5, true), (0.6, false), (0.9, true)]), 0.75);
        assert!(roc_auc(&[(0.1, true), (0.2, true)]).is_nan());
        assert!(roc_auc(&[]).is_nan());
    }
}
