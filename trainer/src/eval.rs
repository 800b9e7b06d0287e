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
        })
    }
}

impl LlamaPilot {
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
        Ok(out.decision)
    }
}
