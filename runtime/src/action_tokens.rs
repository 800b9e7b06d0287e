//! The action grammar as a token automaton, for the fast decoding path.
//!
//! The language of [`aerodpo_core::grammar::ACTION_GBNF`] is tiny — `FF DD YY`
//! with bins `00..=98`, optionally ` LAND` — so instead of asking llama.cpp's
//! grammar sampler to walk the whole vocabulary at every step, the runtime keeps
//! the few tokens whose pieces can occur in an action text and checks them
//! against the text so far. It admits exactly what the grammar sampler admits
//! (same pieces, EOG only on a complete text), which is what makes the fast
//! path's greedy choice equal to the plain path's; the unit tests prove the
//! prefix test against the core grammar.

use aerodpo_core::action::{BINS_TEXT_LEN, LAND_SUFFIX, MAX_ACTION_TEXT_LEN};

/// The text of an action being generated (fixed capacity, no allocation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ActionText {
    buf: [u8; MAX_ACTION_TEXT_LEN],
    len: usize,
}

/// True when `s` is a prefix of some valid action text (the empty text included).
pub fn is_action_prefix(s: &[u8]) -> bool {
    if s.len() > MAX_ACTION_TEXT_LEN {
        return false;
    }
    let land = LAND_SUFFIX.as_bytes();
    s.iter().enumerate().all(|(i, &c)| match i {
        0 | 3 | 6 => c.is_ascii_digit(),
        1 | 4 | 7 => c.is_ascii_digit() && !(s[i - 1] == b'9' && c == b'9'),
        2 | 5 => c == b' ',
        _ => c == land[i - BINS_TEXT_LEN],
    })
}

/// True when `s` is a complete action text.
pub fn is_action_complete(s: &[u8]) -> bool {
    (s.len() == BINS_TEXT_LEN || s.len() == MAX_ACTION_TEXT_LEN) && is_action_prefix(s)
}

impl ActionText {
    /// The bytes so far.
    pub fn as_bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }
    /// The text so far (always ASCII).
    pub fn as_str(&self) -> &str {
        // Only pieces that passed `is_action_prefix` (ASCII) are ever appended.
        std::str::from_utf8(self.as_bytes()).unwrap_or("")
    }
    /// Whether `piece` may follow.
    pub fn admits(&self, piece: &[u8]) -> bool {
        let n = self.len + piece.len();
        if piece.is_empty() || n > MAX_ACTION_TEXT_LEN {
            return false;
        }
        let mut tmp = self.buf;
        tmp[self.len..n].copy_from_slice(piece);
        is_action_prefix(&tmp[..n])
    }
    /// Appends a piece that [`ActionText::admits`].
    pub fn push(&mut self, piece: &[u8]) -> bool {
        if !self.admits(piece) {
            return false;
        }
        self.buf[self.len..self.len + piece.len()].copy_from_slice(piece);
        self.len += piece.len();
        true
    }
    /// A complete action text (end of generation is allowed).
    pub fn is_complete(&self) -> bool {
        is_action_complete(self.as_bytes())
    }
    /// Nothing can follow (` LAND` written).
    pub fn is_final(&self) -> bool {
        self.len == MAX_ACTION_TEXT_LEN
    }
}

#[derive(Debug, Clone, Copy)]
struct Entry {
    id: i32,
    /// `None` for an end-of-generation token.
    piece: Option<([u8; MAX_ACTION_TEXT_LEN], u8)>,
}

/// The tokens that can take part in an action text, in id order.
#[derive(Debug, Clone)]
pub struct ActionVocab {
    entries: Vec<Entry>,
}

/// What the automaton allows next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    /// Exactly one non-EOG token is allowed: take it without looking at logits.
    Forced(i32),
    /// Only end of generation is allowed: the text is done.
    Done,
    /// A choice: look at the logits.
    Choose,
    /// Nothing is allowed (cannot happen for a vocabulary with digits and a space).
    Stuck,
}

impl ActionVocab {
    /// Builds the table from `(token id, piece bytes, is_eog)` of the whole vocabulary.
    pub fn new(tokens: impl IntoIterator<Item = (i32, Vec<u8>, bool)>) -> Self {
        let mut entries: Vec<Entry> = tokens
            .into_iter()
            .filter_map(|(id, piece, eog)| {
                if eog {
                    return Some(Entry { id, piece: None });
                }
                let ok = !piece.is_empty()
                    && piece.len() <= MAX_ACTION_TEXT_LEN
                    && piece.iter().all(|c| c.is_ascii_digit() || b" LAND".contains(c));
                ok.then(|| {
                    let mut b = [0u8; MAX_ACTION_TEXT_LEN];
                    b[..piece.len()].copy_from_slice(&piece);
                    Entry { id, piece: Some((b, piece.len() as u8)) }
                })
            })
            .collect();
        entries.sort_by_key(|e| e.id);
        ActionVocab { entries }
    }

    /// Number of tokens kept.
    pub fn len(&self) -> usize {
        self.entries.len()
    }
    /// True when no token is kept.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    fn allowed(&self, text: &ActionText, e: &Entry) -> bool {
        match &e.piece {
            None => text.is_complete(),
            Some((b, n)) => text.admits(&b[..*n as usize]),
        }
    }

    /// Every kept token id (end-of-generation tokens included), ascending.
    pub fn ids(&self) -> impl Iterator<Item = i32> + '_ {
        self.entries.iter().map(|e| e.id)
    }

    /// The kept tokens the automaton admits after `text` (end of generation included), ascending.
    pub fn allowed_ids(&self, text: &ActionText) -> Vec<i32> {
        self.entries.iter().filter(|e| self.allowed(text, e)).map(|e| e.id).collect()
    }

    /// The piece of a kept token.
    pub fn piece(&self, id: i32) -> Option<&[u8]> {
        let i = self.entries.binary_search_by_key(&id, |e| e.id).ok()?;
        self.entries[i].piece.as_ref().map(|(b, n)| &b[..*n as usize])
    }

    /// Whether `id` is an end-of-generation token.
    pub fn is_eog(&self, id: i32) -> bool {
        self.entries.binary_search_by_key(&id, |e| e.id).is_ok_and(|i| self.entries[i].piece.is_none())
    }

    /// What may follow `text`.
    pub fn next(&self, text: &ActionText) -> Next {
        let (mut pieces, mut eog, mut only) = (0usize, false, 0i32);
        for e in &self.entries {
            if self.allowed(text, e) {
                if e.piece.is_none() {
                    eog = true;
                } else {
                    pieces += 1;
                    only = e.id;
                }
                if pieces > 1 || (pieces == 1 && eog) {
                    return Next::Choose;
                }
            }
        }
        match (pieces, eog) {
            (0, true) => Next::Done,
            (1, false) => Next::Forced(only),
            (0, false) => Next::Stuck,
            _ => Next::Choose,
        }
    }

    /// The greedy choice among allowed tokens: the first (lowest id) with the
    /// largest `logit + bias`, exactly like llama.cpp's grammar + greedy samplers.
    pub fn choose(&self, text: &ActionText, logits: &[f32], bias: impl Fn(i32) -> f32) -> Option<i32> {
        let mut best: Option<(i32, f32)> = None;
        for e in &self.entries {
            if !self.allowed(text, e) {
                continue;
            }
            let Some(&l) = logits.get(e.id as usize) else { continue };
            let v = l + bias(e.id);
            if best.is_none_or(|(_, b)| v > b) {
                best = Some((e.id, v));
            }
        }
        best.map(|(id, _)| id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerodpo_core::grammar::{Grammar, ACTION_GBNF, ACTION_GBNF_ROOT};

    #[test]
    fn prefix_test_agrees_with_the_core_grammar() {
        let g = Grammar::parse(ACTION_GBNF).unwrap();
        // Every prefix of every valid text is a prefix; the complete ones are accepted.
        for f in [0u8, 9, 49, 89, 90, 98] {
            for d in [0u8, 49, 98] {
                for y in [0u8, 19, 98] {
                    for land in [false, true] {
                        let t = format!("{f:02} {d:02} {y:02}{}", if land { " LAND" } else { "" });
                        for k in 0..=t.len() {
                            assert!(is_action_prefix(&t.as_bytes()[..k]), "{:?}", &t[..k]);
                        }
                        assert!(is_action_complete(t.as_bytes()));
                        assert!(g.accepts(ACTION_GBNF_ROOT, &t).unwrap());
                    }
                }
            }
        }
        // Exhaustive over a small alphabet up to 6 characters: a string is complete
        // exactly when the grammar accepts it, and a prefix exactly when some
        // completion of it is accepted.
        let alpha = b"089 LD";
        let mut s = Vec::new();
        fn rec(g: &Grammar, alpha: &[u8], s: &mut Vec<u8>, left: usize) {
            let text = std::str::from_utf8(s).unwrap();
            assert_eq!(is_action_complete(s), g.accepts(ACTION_GBNF_ROOT, text).unwrap(), "{text:?}");
            if is_action_prefix(s) {
                // Some completion is accepted: pad with a valid tail.
                let tail = &b"00 00 00"[s.len().min(8)..];
                let mut c = s.clone();
                c.extend_from_slice(tail);
                if s.len() <= 8 {
                    assert!(g.accepts(ACTION_GBNF_ROOT, std::str::from_utf8(&c).unwrap()).unwrap(), "{text:?}");
                }
            }
            if left == 0 {
                return;
            }
            for &ch in alpha {
                s.push(ch);
                rec(g, alpha, s, left - 1);
                s.pop();
            }
        }
        rec(&g, alpha, &mut s, 6);
        assert!(!is_action_prefix(b"99"));
        assert!(!is_action_prefix(b"0a"));
        assert!(!is_action_prefix(b"00 00 00 LANDX"));
    }

    #[test]
    fn automaton_forces_separators_and_stops_after_land() {
        let mut toks: Vec<(i32, Vec<u8>, bool)> = (0..10).map(|d| (d, vec![b'0' + d as u8], false)).collect();
        toks.push((10, b" ".to_vec(), false));
        toks.push((11, b"LAND".to_vec(), false));
        toks.push((12, b"<eos>".to_vec(), true));
        toks.push((14, b"<|im_end|>".to_vec(), true));
        toks.push((13, b"hello".to_vec(), false));
        let v = ActionVocab::new(toks);
        assert_eq!(v.len(), 14);
        let mut t = ActionText::default();
        assert_eq!(v.next(&t), Next::Choose);
        t.push(b"4");
        t.push(b"2");
        assert_eq!(v.next(&t), Next::Forced(10));
        t.push(b" ");
        for p in [b"1", b"1", b" ", b"9"] {
            t.push(p);
        }
        // After a 9 only 0..8 are allowed: still a choice.
        assert_eq!(v.next(&t), Next::Choose);
        let logits: Vec<f32> = (0..15).map(|i| i as f32).collect();
        // 9 has the largest logit among digits but is not allowed after 9.
        assert_eq!(v.choose(&t, &logits, |_| 0.0), Some(8));
        t.push(b"8");
        // Complete: EOG or " " — a choice; with " " forced-then LAND forced.
        assert_eq!(v.next(&t), Next::Choose);
        t.push(b" ");
        assert_eq!(v.next(&t), Next::Forced(11));
        t.push(b"LAND");
        assert!(t.is_final());
        assert_eq!(v.next(&t), Next::Done);
        assert_eq!(t.as_str(), "42 11 98 LAND");
        // Ties go to the lowest id, like llama.cpp's greedy sampler.
        let flat = vec![1.0f32; 15];
        assert_eq!(v.choose(&ActionText::default(), &flat, |_| 0.0), Some(0));
        assert_eq!(v.choose(&ActionText::default(), &flat, |id| if id == 7 { 0.5 } else { 0.0 }), Some(7));
    }
}
