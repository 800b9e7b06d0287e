//! Closed-loop evaluation of an exported model in the world, through the
//! runtime's [`LlamaPolicy`] in-process: the deployed artifact (GGUF + mmproj,
//! grammar-constrained greedy decoding) is what is judged, not the candle model.

use aerodpo_core::{Decision, UserTurn};
use aerodpo_runtime::{LlamaConfig, LlamaPolicy, Observation, Policy};
use aerodpo_sim::{Episode, Pilot};
use anyhow::Context;
use std::path::Path;

/// A [`Pilot`] flying with a [`LlamaPolicy`]: render the mosaic, prompt with the
/// episode's hint and description, decide.
pub struct LlamaPilot {
    policy: LlamaPolicy,
    view_size: u32,
    rgb: Vec<u8>,
    name: String,
    /// Decisions made.
    pub decisions: u64,
    /// Sum of decision wall times, ms (reports only).
    pub decide_ms: f64,
    /// Sums over the decisions: action tokens, decoder calls while generating,
    /// draft tokens decoded and kept (reports only).
    pub generated_tokens: u64,
    /// See `generated_tokens`.
    pub decode_calls: u64,
    /// See `generated_tokens`.
    pub drafted_tokens: u64,
    /// See `generated_tokens`.
    pub accepted_draft_tokens: u64,
}

impl std::fmt::Debug for LlamaPilot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LlamaPilot").field("name", &self.name).field("view_size", &self.view_size).finish()
    }
}

impl LlamaPilot {
    /// Loads the model directory `dir` (model.gguf + mmproj.gguf) for views of
    /// `view_size` px, with `threads` llama.cpp threads.
    pub fn load(dir: &Path, view_size: u32, threads: u32) -> anyhow::Result<Self> {
        if view_size == 0 {
            anyhow::bail!("view size must be at least 1 px");
        }
        let cfg = LlamaConfig {
            n_threads: Some(threads.max(1)),
            n_threads_batch: Some(threads.max(1)),
            n_ctx: 512,
            ..Default::default()
        };
        let policy =
            LlamaPolicy::load(dir, &cfg).with_context(|| format!("loading the model directory {}", dir.display()))?;
        let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "model".into());
        Ok(LlamaPilot {
            policy,
            view_size,
            rgb: vec![0; (view_size * 2 * view_size * 3) as usize],
            name,
            decisions: 0,
            decide_ms: 0.0,
            generated_tokens: 0,
            decode_calls: 0,
            drafted_tokens: 0,
            accepted_draft_tokens: 0,
        })
    }
}

impl LlamaPilot {
    /// One line on how the decisions went: ms, decoder calls and the action
    /// tokens that came from drafts, per decision.
    pub fn decode_summary(&self) -> String {
        let n = self.decisions.max(1) as f64;
        format!(
            "{:.1} ms/decision, {:.2} decoder calls and {:.2} of {:.2} action tokens from drafts per decision",
            self.decide_ms / n,
            self.decode_calls as f64 / n,
            self.accepted_draft_tokens as f64 / n,
            self.generated_tokens as f64 / n
        )
    }

    /// The policy's decision on a recorded sample (its mosaic and prompt).
    pub fn decide_sample(&mut self, sample: &crate::demos::Sample) -> anyhow::Result<Decision> {
        let (rgb, w, h) = sample.decode_rgb()?;
        let turn = UserTurn::new(sample.hint, &sample.description).context("building the prompt")?;
        let obs = Observation::new(&rgb, w as u32, h as u32, &turn)?;
        self.policy.begin_episode();
        Ok(self.policy.decide(&obs)?.decision)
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

impl Pilot for LlamaPilot {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, _episode: &Episode) {
        self.policy.begin_episode();
    }

    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        ep.render(self.view_size, &mut self.rgb, None).context("rendering the mosaic")?;
        let turn = UserTurn::new(ep.hint(), ep.description()).context("building the prompt")?;
        let obs = Observation::new(&self.rgb, self.view_size, 2 * self.view_size, &turn)?;
        let out = self.policy.decide(&obs)?;
        self.decisions += 1;
        self.decide_ms += out.timings.total_ms;
        self.generated_tokens += u64::from(out.generated_tokens);
        self.decode_calls += u64::from(out.decode_calls);
        self.drafted_tokens += u64::from(out.drafted_tokens);
        self.accepted_draft_tokens += u64::from(out.accepted_draft_tokens);
        Ok(out.decision)
    }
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
