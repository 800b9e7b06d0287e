//! [`LlamaPolicy`]: the GGUF policy through llama.cpp (`llama-cpp-2` with `mtmd`).
//!
//! One decision: apply the GGUF's chat template to the user turn (image first),
//! tokenize it with the mmproj's tokenizer, evaluate the image and the text, and
//! greedily decode under the action grammar. Two decoding paths give the same
//! decision:
//!
//! * [`DecodeMode::Plain`] — the whole prompt every step, llama.cpp's grammar
//!   sampler (`action_gbnf()`) chained with greedy, one token per decoder call,
//!   until end of generation.
//! * [`DecodeMode::Fast`] — the constant prompt head (everything before the image)
//!   stays in the KV cache across steps; the action automaton of
//!   [`crate::action_tokens`] chooses among the canonical action tokens, takes
//!   forced tokens (separators, the end after ` LAND`) without looking at logits
//!   (decoded with the chosen token in one batch where that is cheaper, see
//!   [`LlamaConfig::batch_forced`]); generation stops as soon as the text is final.
//!   Where an earlier action starts like the one being generated, the rest of it
//!   is decoded as a draft in one call and the prefix that greedy decoding
//!   confirms is kept ([`LlamaConfig::action_drafts`], [`DraftBook`]).

mod config;
mod error;
mod fast;
mod plain;
mod policy;

pub use crate::infer::{CacheType, FlashAttention};
pub use config::{physical_cores, DecodeMode, LlamaConfig, MAX_ACTION_DRAFTS};
pub use error::{DecideError, LoadError};
pub use policy::{backend, LlamaPolicy};

use crate::policy::{Observation, Policy, PolicyOutput};

impl Policy for LlamaPolicy {
    type Error = DecideError;

    fn decide(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, DecideError> {
        self.check_obs(obs)?;
        let r = match self.mode {
            DecodeMode::Plain => self.decide_plain(obs),
            DecodeMode::Fast => self.decide_fast(obs),
        };
        if r.is_err() {
            // Leave no half-evaluated state behind: the next call starts clean.
            self.session.clear();
            self.session.clear_rows();
            self.prefix = None;
        }
        r
    }

    fn begin_episode(&mut self) {
        // The head is constant across episodes too; nothing to reset. Kept explicit
        // so a policy with per-episode state has the hook.
    }
}
