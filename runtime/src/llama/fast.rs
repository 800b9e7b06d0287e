//! The fast decoding path: the prompt head kept in the KV cache, the action
//! automaton choosing among the canonical action tokens, forced tokens taken
//! without logits, earlier actions as drafts, early stop.

use super::error::DecideError;
use super::policy::{join_chunks, Counts, LlamaPolicy, Prefix, Stages, MAX_ACTION_TOKENS};
use crate::action_tokens::{ActionText, Next};
use crate::infer::Image;
use crate::policy::{Observation, PolicyOutput};
use std::time::Instant;

impl LlamaPolicy {
    /// `tokens` then `draft` from position `start` in one decoder call, with
    /// logits for the last of `tokens` and for every draft token after which the
    /// grammar leaves a choice (`text` is the action text the draft continues; a
    /// row before a forced token or after the final one is never read). With
    /// `lead` > 0 the call starts with that many embedding rows pending in the
    /// session (the image's) and takes `tokens` and `draft` as their input
    /// embeddings after them.
    pub(super) fn decode_drafted(
        &mut self,
        lead: usize,
        tokens: &[i32],
        draft: &[i32],
        text: &ActionText,
        start: i32,
    ) -> Result<(), DecideError> {
        self.ids.clear();
        self.ids.extend(tokens.iter().chain(draft));
        self.flags.clear();
        self.flags.resize(lead + tokens.len(), false);
        if let Some(f) = self.flags.last_mut() {
            *f = true;
        }
        let mut t = *text;
        for &d in draft {
            let ok = self.vocab.piece(d).is_some_and(|p| t.push(p));
            self.flags.push(!ok || self.vocab.next(&t) == Next::Choose);
        }
        let flags = &self.flags;
        if lead == 0 {
            Ok(self.session.decode_tokens(&self.ids, start, |i| flags[i])?)
        } else {
            self.session.push_token_rows(&self.ids)?;
            Ok(self.session.decode_rows(start, |i| flags[i])?)
        }
    }

    /// Whether `tail` (the image marker, then `rest`) tokenizes as the marker
    /// alone followed by `rest` tokenized as plain text.
    pub(super) fn rest_split_is_exact(&self, tail: &str, rest: &str, bitmap: Image<'_>) -> Result<bool, DecideError> {
        let whole = self.tokenize(tail, false, Some(bitmap))?;
        let image = self.tokenize(&self.marker, false, Some(bitmap))?;
        let r = self.model.tokenize(rest, false, true);
        let mut joined = image.flat();
        let n = r.len();
        join_chunks(&mut joined, vec![(true, r, n)]);
        Ok(!joined.is_empty() && n > 0 && joined == whole.flat())
    }

    /// Walks `draft` the way greedy decoding under the grammar goes: the choice
    /// before the draft's first token is read from batch row `row`, each later
    /// one from the row of the draft token before it. Appends the tokens it
    /// keeps to `text` and `last_tokens`; returns how many it kept and the token
    /// that comes next (`None` when the text is final).
    pub(super) fn walk_draft(
        &mut self,
        text: &mut ActionText,
        draft: &[i32],
        mut row: i32,
    ) -> Result<(usize, Option<i32>), DecideError> {
        let mut k = 0;
        loop {
            let want = match self.vocab.next(text) {
                Next::Done => return Ok((k, None)),
                Next::Forced(f) => f,
                Next::Choose => self.choose(text, row)?,
                Next::Stuck => return Err(DecideError::Stuck { text: text.as_str().to_string() }),
            };
            if k == draft.len() || want != draft[k] {
                return Ok((k, Some(want)));
            }
            if !self.vocab.piece(want).is_some_and(|p| text.push(p)) {
                return Err(DecideError::Stuck { text: text.as_str().to_string() });
            }
            self.last_tokens.push(draft[k]);
            k += 1;
            row += 1;
        }
    }

    /// Decodes `tokens` (the end of the prompt, or action tokens already in
    /// `text`) and after them, in the same call, the draft that continues
    /// `last_tokens` under instruction `key` (as much as the call holds); walks
    /// the draft ([`LlamaPolicy::walk_draft`]) and drops its rejected rest from
    /// the cache. With `lead` > 0 the call starts with that many embedding rows
    /// already in the session (the image) and takes the tokens as rows after
    /// them. The call's first entry is at position `start`. Returns (draft
    /// tokens decoded, kept, the token that comes next).
    pub(super) fn decode_with_draft(
        &mut self,
        key: u64,
        tokens: &[i32],
        text: &mut ActionText,
        start: i32,
        lead: usize,
    ) -> Result<(usize, usize, Option<i32>), DecideError> {
        let mut draft = [0; MAX_ACTION_TOKENS];
        let cont = self.drafts.continuation(key, &self.last_tokens);
        // (The context takes at most `n_batch` entries per call.)
        let room = (self.n_batch as usize).saturating_sub(lead + tokens.len());
        let nd = cont.len().min(MAX_ACTION_TOKENS).min(room);
        draft[..nd].copy_from_slice(&cont[..nd]);
        self.decode_drafted(lead, tokens, &draft[..nd], text, start)?;
        let (k, next) = self.walk_draft(text, &draft[..nd], (lead + tokens.len()) as i32 - 1)?;
        if k < nd {
            // The cache holds the rejected rest of the draft.
            let from = start + (lead + tokens.len() + k) as i32;
            self.session.trim(from)?;
        }
        Ok((nd, k, next))
    }

    pub(super) fn decide_fast(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, DecideError> {
        let t0 = Instant::now();
        let full = self.prompt_text(obs)?;
        let Some(cut) = full.find(&self.marker) else {
            return Err(DecideError::Template("the chat template dropped the image marker".into()));
        };
        let img = self.fitted(obs)?;
        let bitmap: Image<'_> = (&img.rgb, img.width, img.height);
        let (head, tail) = full.split_at(cut);
        if self.prefix_ok.is_none() {
            self.prefix_ok = Some(self.split_is_exact(&full, head, tail, bitmap)?);
            if self.prefix_ok == Some(false) {
                tracing::warn!("prompt head does not tokenize apart from the image; KV prefix reuse disabled");
            }
        }
        let reuse = self.prefix_ok == Some(true) && !head.is_empty();
        // Drafts are looked up by the instruction: the text after the image.
        let key = {
            use std::hash::{Hash, Hasher};
            let mut h = std::collections::hash_map::DefaultHasher::new();
            tail.hash(&mut h);
            h.finish()
        };
        // With the head reused, the text after the image can go through the
        // decoder in one call with a draft of the action after it.
        let rest_text = &tail[self.marker.len()..];
        if reuse && self.rest_ok.is_none() {
            self.rest_ok = Some(self.rest_split_is_exact(tail, rest_text, bitmap)?);
        }
        let mut rest = std::mem::take(&mut self.rest);
        if reuse && self.rest_ok == Some(true) && rest.0 != rest_text {
            rest.0.clear();
            rest.0.push_str(rest_text);
            rest.1 = self.model.tokenize(rest_text, false, true);
        }
        // (One call takes at most `n_batch` tokens; a longer text goes the usual way.)
        let merge = reuse && self.rest_ok == Some(true) && rest.1.len() < self.n_batch as usize;
        let (chunks, mut tokenize_ms, mut prefill_ms, mut encode_ms, start, reused);
        if reuse {
            let head_chunks = if self.prefix.as_ref().is_some_and(|p| p.text == head) {
                None
            } else {
                Some(self.tokenize(head, true, None)?)
            };
            chunks = self.tokenize(if merge { &self.marker } else { tail }, false, Some(bitmap))?;
            tokenize_ms = t0.elapsed().as_secs_f64() * 1e3;
            prefill_ms = 0.0;
            encode_ms = 0.0;
            if let Some(hc) = head_chunks {
                self.session.clear();
                self.prefix = None;
                let (n, e, p) = self.eval(&hc, 0, false)?;
                encode_ms += e;
                prefill_ms += p;
                self.prefix = Some(Prefix { text: head.to_string(), n_pos: n });
                reused = 0;
            } else {
                reused = self.prefix.as_ref().map_or(0, |p| p.n_pos as u32);
            }
            start = self.prefix.as_ref().map_or(0, |p| p.n_pos);
            // Drop everything after the head (the previous step's image, text and action).
            self.session.trim(start)?;
        } else {
            chunks = self.tokenize(&full, true, Some(bitmap))?;
            tokenize_ms = t0.elapsed().as_secs_f64() * 1e3;
            prefill_ms = 0.0;
            encode_ms = 0.0;
            self.session.clear();
            self.prefix = None;
            start = 0;
            reused = 0;
        }
        tokenize_ms = tokenize_ms.max(0.0);
        self.last_tokens.clear();
        let mut text = ActionText::default();
        let mut pending: [i32; MAX_ACTION_TOKENS] = [0; MAX_ACTION_TOKENS];
        let (mut calls, mut drafted, mut accepted) = (0u32, 0u32, 0u32);
        let mut chosen: Option<i32> = None;
        let mut done = false;
        let mut prompt_positions = chunks.total_positions() as u32;
        let mut n_past;
        if merge {
            let need = start as u32 + prompt_positions + (rest.1.len() + MAX_ACTION_TOKENS) as u32;
            if need > self.n_ctx {
                return Err(DecideError::ContextFull { need, n_ctx: self.n_ctx });
            }
            // The image alone, as one chunk whose embeddings and the text after
            // them fit one call: then image, text and draft are one decoder call.
            let image = (chunks.len() == 1)
                .then(|| chunks.get(0))
                .flatten()
                .filter(|c| !c.is_text() && c.n_tokens() + rest.1.len() < self.n_batch as usize);
            // (Where the call after the image starts, and how many image rows it carries.)
            let (first, rows) = match image {
                Some(img) if self.session.can_merge() => {
                    let t = Instant::now();
                    self.session.clear_rows();
                    self.session.encode_into_rows(img)?;
                    encode_ms += t.elapsed().as_secs_f64() * 1e3;
                    (start, self.session.pending_rows())
                }
                _ => {
                    let (np, e, p) = self.eval(&chunks, start, false)?;
                    encode_ms += e;
                    prefill_ms += p;
                    (np, 0)
                }
            };
            // The text after the image, then the newest earlier action as a draft
            // (with the image's rows when they are pending).
            let t = Instant::now();
            let (nd, k, next) = self.decode_with_draft(key, &rest.1, &mut text, first, rows)?;
            n_past = first + (rows + rest.1.len() + k) as i32;
            prompt_positions += rest.1.len() as u32;
            drafted += nd as u32;
            accepted += k as u32;
            prefill_ms += t.elapsed().as_secs_f64() * 1e3;
            chosen = next;
            // No next token: the draft was a whole final action (it ended in ` LAND`).
            done = next.is_none();
        } else {
            let (np, e, p) = self.eval(&chunks, start, true)?;
            encode_ms += e;
            prefill_ms += p;
            n_past = np;
        }
        self.rest = rest;
        let t1 = Instant::now();
        while !done {
            // A choice read while walking a draft, else from the last decoded row.
            let tok = match chosen.take() {
                Some(t) => t,
                None => self.choose(&text, -1)?,
            };
            if self.vocab.is_eog(tok) {
                break;
            }
            let mut n = 0;
            let mut push = |t: i32, text: &mut ActionText, n: &mut usize| -> bool {
                let ok = self.vocab.piece(t).is_some_and(|p| text.push(p));
                pending[*n] = t;
                *n += 1;
                ok
            };
            if !push(tok, &mut text, &mut n) {
                return Err(DecideError::Stuck { text: text.as_str().to_string() });
            }
            // Take every forced token without looking at logits.
            let final_text = loop {
                match self.vocab.next(&text) {
                    Next::Forced(f) => {
                        if !push(f, &mut text, &mut n) {
                            return Err(DecideError::Stuck { text: text.as_str().to_string() });
                        }
                    }
                    Next::Done => break true,
                    Next::Choose => break false,
                    Next::Stuck => return Err(DecideError::Stuck { text: text.as_str().to_string() }),
                }
            };
            self.last_tokens.extend_from_slice(&pending[..n]);
            if final_text {
                break;
            }
            if self.drafts.continuation(key, &self.last_tokens).is_empty() || n >= self.n_batch as usize {
                if self.batch_forced {
                    self.decode_one(&pending[..n], n_past)?;
                    calls += 1;
                } else {
                    for (i, &t) in pending[..n].iter().enumerate() {
                        self.decode_one(&[t], n_past + i as i32)?;
                    }
                    calls += n as u32;
                }
                n_past += n as i32;
                continue;
            }
            let (nd, k, next) = self.decode_with_draft(key, &pending[..n], &mut text, n_past, 0)?;
            calls += 1;
            drafted += nd as u32;
            accepted += k as u32;
            n_past += (n + k) as i32;
            chosen = next;
            done = next.is_none();
        }
        self.drafts.record(key, &self.last_tokens);
        let stages = Stages { t0, t1, tokenize_ms, encode_ms, prefill_ms };
        let counts = Counts {
            prompt_tokens: prompt_positions,
            reused_tokens: reused,
            decode_calls: calls,
            drafted_tokens: drafted,
            accepted_draft_tokens: accepted,
        };
        self.output(text.as_str(), stages, counts)
    }
}
