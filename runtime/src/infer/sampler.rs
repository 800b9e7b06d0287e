//! [`Sampler`]: llama.cpp's logit-bias, GBNF grammar and greedy samplers as
//! one chain, applied to the candidates a caller chooses among.

use super::error::InferError;
use super::ffi::{candidate, Candidate, RawSampler};
use super::model::Model;

/// A llama.cpp sampler chain: logit bias (optional), a GBNF grammar, greedy (optional).
pub struct Sampler {
    raw: RawSampler,
    cands: Vec<Candidate>,
}

impl std::fmt::Debug for Sampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sampler").finish_non_exhaustive()
    }
}

impl Sampler {
    /// The grammar `gbnf` (start rule `root`) over `model`'s vocabulary, after
    /// the logit `bias` (token, added logit), followed by greedy when `greedy`.
    pub fn grammar(
        model: &Model,
        gbnf: &str,
        root: &str,
        bias: &[(i32, f32)],
        greedy: bool,
    ) -> Result<Self, InferError> {
        let raw = RawSampler::new(model.raw(), bias, Some((gbnf, root)), greedy)
            .map_err(|reason| InferError::Grammar { path: model.path().to_path_buf(), reason })?;
        Ok(Sampler { raw, cands: Vec::new() })
    }

    /// Plain greedy over whatever it is given.
    pub fn greedy(model: &Model) -> Result<Self, InferError> {
        let raw = RawSampler::new(model.raw(), &[], None, true)
            .map_err(|reason| InferError::Grammar { path: model.path().to_path_buf(), reason })?;
        Ok(Sampler { raw, cands: Vec::new() })
    }

    /// Applies the chain to `candidates` (token, logit) and returns the token
    /// it selects, if the chain selects one with a finite logit.
    pub fn choose(&mut self, candidates: impl IntoIterator<Item = (i32, f32)>) -> Option<i32> {
        self.cands.clear();
        self.cands.extend(candidates.into_iter().map(|(id, l)| candidate(id, l)));
        let sel = self.raw.apply(&mut self.cands)?;
        let c = self.cands[sel];
        c.logit.is_finite().then_some(c.id)
    }

    /// The tokens of `ids` the chain leaves a finite logit (all given logit 0),
    /// in the order given: what the grammar admits next.
    pub fn admitted(&mut self, ids: impl IntoIterator<Item = i32>) -> Vec<i32> {
        self.cands.clear();
        self.cands.extend(ids.into_iter().map(|id| candidate(id, 0.0)));
        self.raw.apply(&mut self.cands);
        self.cands.iter().filter(|c| c.logit.is_finite()).map(|c| c.id).collect()
    }

    /// Advances the grammar past `token`.
    pub fn accept(&mut self, token: i32) {
        self.raw.accept(token)
    }

    /// Back to the grammar's start.
    pub fn reset(&mut self) {
        self.raw.reset()
    }
}
