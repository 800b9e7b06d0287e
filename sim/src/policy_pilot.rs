//! [`PolicyPilot`]: the one adapter from an onboard [`Policy`] to the world's
//! [`Pilot`] — render the episode's mosaic, prompt with its hint and
//! description, decide. Evaluation, the quantizer's report, HIL parity and
//! mining all fly a policy through it.

use crate::{Episode, Pilot};
use aerodpo_core::policy::{Observation, Policy, PolicyOutput};
use aerodpo_core::{Decision, UserTurn};
use anyhow::Context;

/// Sums over the decisions a [`PolicyPilot`] made (reports only).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct DecisionStats {
    /// Decisions made.
    pub decisions: u64,
    /// Sum of decision wall times, ms.
    pub decide_ms: f64,
    /// Action tokens produced.
    pub generated_tokens: u64,
    /// Decoder calls while generating.
    pub decode_calls: u64,
    /// Draft tokens decoded.
    pub drafted_tokens: u64,
    /// Draft tokens kept.
    pub accepted_draft_tokens: u64,
}

impl DecisionStats {
    fn add(&mut self, out: &PolicyOutput) {
        self.decisions += 1;
        self.decide_ms += out.timings.total_ms;
        self.generated_tokens += u64::from(out.generated_tokens);
        self.decode_calls += u64::from(out.decode_calls);
        self.drafted_tokens += u64::from(out.drafted_tokens);
        self.accepted_draft_tokens += u64::from(out.accepted_draft_tokens);
    }

    /// One line on how the decisions went: ms, decoder calls and the action
    /// tokens that came from drafts, per decision.
    pub fn summary(&self) -> String {
        let n = self.decisions.max(1) as f64;
        format!(
            "{:.1} ms/decision, {:.2} decoder calls and {:.2} of {:.2} action tokens from drafts per decision",
            self.decide_ms / n,
            self.decode_calls as f64 / n,
            self.accepted_draft_tokens as f64 / n,
            self.generated_tokens as f64 / n
        )
    }
}

/// A [`Pilot`] flying a [`Policy`] that sees `view`-px views (front over down).
pub struct PolicyPilot<P> {
    policy: P,
    view: u32,
    rgb: Vec<u8>,
    name: String,
    stats: DecisionStats,
}

impl<P> std::fmt::Debug for PolicyPilot<P> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyPilot").field("name", &self.name).field("view", &self.view).finish_non_exhaustive()
    }
}

impl<P: Policy> PolicyPilot<P> {
    /// Wraps `policy` for views of `view` px (at least 1).
    pub fn new(policy: P, view: u32, name: impl Into<String>) -> anyhow::Result<Self> {
        if view == 0 {
            anyhow::bail!("view size must be at least 1 px");
        }
        let rgb = vec![0u8; view as usize * 2 * view as usize * 3];
        Ok(PolicyPilot { policy, view, rgb, name: name.into(), stats: DecisionStats::default() })
    }

    /// The policy.
    pub fn policy(&self) -> &P {
        &self.policy
    }

    /// The policy, to change its settings.
    pub fn policy_mut(&mut self) -> &mut P {
        &mut self.policy
    }

    /// The view size, px.
    pub fn view(&self) -> u32 {
        self.view
    }

    /// Sums over the decisions made so far.
    pub fn stats(&self) -> &DecisionStats {
        &self.stats
    }

    /// The policy's whole output on the episode's current observation.
    pub fn decide_output(&mut self, ep: &Episode) -> anyhow::Result<PolicyOutput> {
        ep.render(self.view, &mut self.rgb, None).context("rendering the mosaic")?;
        let turn = UserTurn::new(ep.hint(), ep.description()).context("building the prompt")?;
        let obs = Observation::new(&self.rgb, self.view, 2 * self.view, &turn)?;
        let out = self.policy.decide(&obs)?;
        self.stats.add(&out);
        Ok(out)
    }

    /// The policy's decision on a given mosaic and prompt (a recorded sample).
    pub fn decide_image(
        &mut self,
        rgb: &[u8],
        width: u32,
        height: u32,
        turn: &UserTurn<'_>,
    ) -> anyhow::Result<Decision> {
        let obs = Observation::new(rgb, width, height, turn)?;
        self.policy.begin_episode();
        Ok(self.policy.decide(&obs)?.decision)
    }
}

impl<P: Policy> Pilot for PolicyPilot<P> {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, _episode: &Episode) {
        self.policy.begin_episode();
    }

    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        Ok(self.decide_output(ep)?.decision)
    }
}
