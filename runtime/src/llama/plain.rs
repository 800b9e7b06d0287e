//! The plain decoding path: the whole prompt every step, llama.cpp's grammar
//! sampler chained with greedy, one token per decoder call.

use super::error::DecideError;
use super::policy::{join_chunks, Counts, LlamaPolicy, Stages, MAX_ACTION_TOKENS};
use crate::action_tokens::ActionText;
use crate::infer::{Chunks, Image};
use crate::policy::{Observation, PolicyOutput};
use std::time::Instant;

impl LlamaPolicy {
    pub(super) fn decide_plain(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, DecideError> {
        let t0 = Instant::now();
        self.prompt = self.prompt_text(obs)?;
        let img = self.fitted(obs)?;
        let bitmap: Image<'_> = (&img.rgb, img.width, img.height);
        // The head (template text before the image) is evaluated as its own call
        // so that llama.cpp's decode timer stops before the vision encoder runs;
        // the tokens are the same as the whole prompt's (checked once). The whole
        // prompt is evaluated every step; only the head's tokenization is kept.
        let full = std::mem::take(&mut self.prompt);
        let cut = full.find(&self.marker);
        if let (None, Some(c)) = (self.prefix_ok, cut) {
            self.prefix_ok = Some(self.split_is_exact(&full, &full[..c], &full[c..], bitmap)?);
        }
        enum Prompt {
            Split((String, Chunks), Chunks),
            Whole(Chunks),
        }
        let chunks = match cut {
            Some(c) if c > 0 && self.prefix_ok == Some(true) => {
                Prompt::Split(self.take_head(&full[..c])?, self.tokenize(&full[c..], false, Some(bitmap))?)
            }
            _ => Prompt::Whole(self.tokenize(&full, true, Some(bitmap))?),
        };
        self.prompt = full;
        let tokenize_ms = t0.elapsed().as_secs_f64() * 1e3;
        self.session.clear();
        self.prefix = None;
        let (mut n_past, encode_ms, prefill_ms, n_prompt) = match chunks {
            Prompt::Split(h, rest) => {
                let r0 = self.eval(&h.1, 0, false);
                self.keep_head(h);
                let (n0, e0, p0) = r0?;
                let (n1, e1, p1) = self.eval(&rest, n0, true)?;
                (n1, e0 + e1, p0 + p1, n1)
            }
            Prompt::Whole(w) => {
                let (n, e, p) = self.eval(&w, 0, true)?;
                (n, e, p, n)
            }
        };
        let t1 = Instant::now();
        self.plain_sampler.reset();
        self.last_tokens.clear();
        let mut text = ActionText::default();
        let mut calls = 0u32;
        loop {
            // llama.cpp's logit-bias, grammar and greedy samplers, applied to the
            // canonical action tokens that may start here (plus end of
            // generation): the grammar decides which of them the text admits.
            // Every other token is either rejected by the grammar anyway or a
            // non-canonical spelling (see `grammar_allowed` and its test), so no
            // walk over the whole vocabulary per token.
            let logits = self.session.logits(-1)?;
            let cands = self.vocab.candidates(&text).filter_map(|id| logits.get(id as usize).map(|&l| (id, l)));
            let Some(tok) = self.plain_sampler.choose(cands) else {
                return Err(DecideError::Stuck { text: text.as_str().to_string() });
            };
            self.plain_sampler.accept(tok);
            if self.vocab.is_eog(tok) {
                break;
            }
            let piece = self.vocab.piece(tok).unwrap_or_default();
            if !text.push(piece) || self.last_tokens.len() >= MAX_ACTION_TOKENS {
                let mut s = text.as_str().to_string();
                s.push_str(&String::from_utf8_lossy(piece));
                return Err(DecideError::Stuck { text: s });
            }
            self.last_tokens.push(tok);
            self.decode_one(&[tok], n_past)?;
            n_past += 1;
            calls += 1;
        }
        let stages = Stages { t0, t1, tokenize_ms, encode_ms, prefill_ms };
        let counts = Counts { prompt_tokens: n_prompt as u32, decode_calls: calls, ..Counts::default() };
        self.output(text.as_str(), stages, counts)
    }

    /// Checks once that tokenizing the head and the rest separately gives the
    /// same tokens as tokenizing the whole prompt (true for every template that
    /// puts the image after a special token or a newline; checked, not assumed).
    pub(super) fn split_is_exact(
        &self,
        full: &str,
        head: &str,
        tail: &str,
        bitmap: Image<'_>,
    ) -> Result<bool, DecideError> {
        let whole = self.tokenize(full, true, Some(bitmap))?;
        let h = self.tokenize(head, true, None)?;
        let t = self.tokenize(tail, false, Some(bitmap))?;
        let mut joined = h.flat();
        join_chunks(&mut joined, t.flat());
        Ok(joined == whole.flat() && h.len() == 1)
    }
}
