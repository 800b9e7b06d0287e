//! The action grammar as a token automaton, for the fast decoding path.
//!
//! Why ~630 lines: ~400 of code (the canonical spelling, the automaton, the drafts) and
//! ~230 of tests that pin the automaton to the grammar and to llama.cpp's tokenizer.
//!
//! The language of [`aerodpo_core::grammar::action_gbnf`] is tiny — `FF DD YY`
//! with bins `00..=98`, optionally ` LAND` — so instead of asking llama.cpp's
//! grammar sampler to walk the whole vocabulary at every step, the runtime keeps
//! the few tokens whose pieces can occur in an action text and checks them
//! against the text so far.
//!
//! A vocabulary usually spells the same text in several ways (a digit token and
//! its byte-fallback token, `▁` and `<0x20>`, `▁LAND` and `▁` + `LAND`). The
//! model was trained on one of them: the spelling llama.cpp's tokenizer gives
//! the action text. [`ActionVocab::canonical`] keeps exactly that spelling, as a
//! table of which token may start at which character offset, built by
//! tokenizing texts that put every bin value in every slot. Both decoding paths
//! choose among these tokens only, so separators and the end after ` LAND` are
//! forced (one candidate) and the fast path takes them without looking at
//! logits. The unit tests prove the prefix test against the core grammar; the
//! integration tests check the table against llama.cpp's tokenizer and grammar.

use aerodpo_core::action::{BIN_COUNT, MAX_ACTION_TEXT_LEN};
use aerodpo_core::{ActionBins, Decision};

pub use aerodpo_core::action_text::{is_action_complete, is_action_prefix, ActionText};

#[derive(Debug, Clone, Copy)]
struct Entry {
    id: i32,
    /// `None` for an end-of-generation token.
    piece: Option<([u8; MAX_ACTION_TEXT_LEN], u8)>,
    /// Bit `k` set: the token may start at character offset `k` of an action text.
    starts: u16,
}

/// Every character offset (`0..=MAX_ACTION_TEXT_LEN`).
const ANY_OFFSET: u16 = (1 << (MAX_ACTION_TEXT_LEN + 1)) - 1;

/// Why the canonical spelling of action texts could not be taken from a tokenizer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CanonicalError {
    /// The tokenizer spelled an action text with a token that is not an action piece.
    #[error("the tokenizer spells {text:?} with token {id}, whose piece is not part of an action text")]
    ForeignToken {
        /// The action text.
        text: String,
        /// The token.
        id: i32,
    },
    /// The tokenizer's pieces do not add up to the text.
    #[error("the tokenizer's tokens for {text:?} spell {got:?}")]
    Mismatch {
        /// The action text.
        text: String,
        /// What the pieces spell.
        got: String,
    },
    /// The table built from the tokenizer spells a text in more than one way (or none).
    #[error("the canonical token table spells {text:?} in {n} ways; the tokenizer is not position-consistent")]
    Ambiguous {
        /// The action text.
        text: String,
        /// How many spellings.
        n: usize,
    },
    /// The vocabulary has no end-of-generation token.
    #[error("the vocabulary has no end-of-generation token")]
    NoEog,
}

/// The action texts tokenized to build the canonical table: every bin value in
/// every slot (the other slots varied), with and without ` LAND`.
pub fn covering_texts() -> Vec<String> {
    let mut out = Vec::with_capacity(6 * BIN_COUNT as usize);
    for b in 0..BIN_COUNT {
        let (p, q) = ((b as u32 * 37 + 11) % BIN_COUNT as u32, (b as u32 * 53 + 29) % BIN_COUNT as u32);
        let (p, q) = (p as u8, q as u8);
        for (f, d, y) in [(b, p, q), (q, b, p), (p, q, b)] {
            let Ok(bins) = ActionBins::new(f, d, y) else { continue };
            for land in [false, true] {
                out.push(Decision { bins, land }.to_string());
            }
        }
    }
    out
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
    /// Builds the table from `(token id, piece bytes, is_eog)` of the whole
    /// vocabulary, keeping every token whose piece can occur in an action text
    /// at any offset (every spelling; see [`ActionVocab::canonical`] for the one
    /// the decoders use).
    pub fn new(tokens: impl IntoIterator<Item = (i32, Vec<u8>, bool)>) -> Self {
        let mut entries: Vec<Entry> = tokens
            .into_iter()
            .filter_map(|(id, piece, eog)| {
                if eog {
                    return Some(Entry { id, piece: None, starts: ANY_OFFSET });
                }
                let ok = !piece.is_empty()
                    && piece.len() <= MAX_ACTION_TEXT_LEN
                    && piece.iter().all(|c| c.is_ascii_digit() || b" LAND".contains(c));
                ok.then(|| {
                    let mut b = [0u8; MAX_ACTION_TEXT_LEN];
                    b[..piece.len()].copy_from_slice(&piece);
                    Entry { id, piece: Some((b, piece.len() as u8)), starts: ANY_OFFSET }
                })
            })
            .collect();
        entries.sort_by_key(|e| e.id);
        ActionVocab { entries }
    }

    /// The canonical table: like [`ActionVocab::new`], but a token may start
    /// only at the offsets where `tokenize` (the model's tokenizer, no special
    /// tokens) put it in some of the [`covering_texts`]. Fails when the tokenizer
    /// uses a token that is not an action piece, when its pieces do not spell the
    /// text, or when the resulting table spells a covering text in more than one way.
    pub fn canonical(
        tokens: impl IntoIterator<Item = (i32, Vec<u8>, bool)>,
        mut tokenize: impl FnMut(&str) -> Vec<i32>,
    ) -> Result<Self, CanonicalError> {
        let mut v = Self::new(tokens);
        if !v.entries.iter().any(|e| e.piece.is_none()) {
            return Err(CanonicalError::NoEog);
        }
        for e in v.entries.iter_mut().filter(|e| e.piece.is_some()) {
            e.starts = 0;
        }
        let texts = covering_texts();
        for text in &texts {
            let ids = tokenize(text);
            let mut at = 0usize;
            let mut got = Vec::new();
            for id in ids {
                let foreign = || CanonicalError::ForeignToken { text: text.clone(), id };
                let i = v.index(id).ok_or_else(foreign)?;
                let (b, n) = v.entries[i].piece.ok_or_else(foreign)?;
                let piece = &b[..n as usize];
                got.extend_from_slice(piece);
                if !text.as_bytes()[at.min(text.len())..].starts_with(piece) {
                    return Err(CanonicalError::Mismatch {
                        text: text.clone(),
                        got: String::from_utf8_lossy(&got).into_owned(),
                    });
                }
                v.entries[i].starts |= 1 << at;
                at += piece.len();
            }
            if at != text.len() {
                return Err(CanonicalError::Mismatch {
                    text: text.clone(),
                    got: String::from_utf8_lossy(&got).into_owned(),
                });
            }
        }
        // Drop the pieces the tokenizer never uses: they are no candidates at all.
        v.entries.retain(|e| e.starts != 0);
        for text in &texts {
            let n = v.count_spellings(text.as_bytes());
            if n != 1 {
                return Err(CanonicalError::Ambiguous { text: text.clone(), n });
            }
        }
        Ok(v)
    }

    fn index(&self, id: i32) -> Option<usize> {
        self.entries.binary_search_by_key(&id, |e| e.id).ok()
    }

    /// `suffix[k]`: the number of ways the table spells `text[k..]` from offset `k` (saturating).
    fn suffix_counts(&self, text: &[u8]) -> [usize; MAX_ACTION_TEXT_LEN + 1] {
        let mut suf = [0usize; MAX_ACTION_TEXT_LEN + 1];
        if text.len() > MAX_ACTION_TEXT_LEN {
            return suf;
        }
        suf[text.len()] = 1;
        for k in (0..text.len()).rev() {
            let mut n = 0usize;
            for e in &self.entries {
                if let Some((b, len)) = &e.piece {
                    let p = &b[..*len as usize];
                    if e.starts & (1 << k) != 0 && text[k..].starts_with(p) {
                        n = n.saturating_add(suf[k + p.len()]);
                    }
                }
            }
            suf[k] = n;
        }
        suf
    }

    /// In how many ways the table spells `text` (end of generation not counted).
    pub fn count_spellings(&self, text: &[u8]) -> usize {
        self.suffix_counts(text)[0]
    }

    /// The table's spelling of `text` when there is exactly one (end of generation not included).
    pub fn spell(&self, text: &[u8]) -> Option<Vec<i32>> {
        let suf = self.suffix_counts(text);
        if suf[0] != 1 {
            return None;
        }
        let mut out = Vec::new();
        let mut k = 0;
        while k < text.len() {
            let e = self.entries.iter().find(|e| {
                e.piece.as_ref().is_some_and(|(b, len)| {
                    let p = &b[..*len as usize];
                    e.starts & (1 << k) != 0 && text[k..].starts_with(p) && suf[k + p.len()] == 1
                })
            })?;
            out.push(e.id);
            k += e.piece.as_ref().map_or(0, |(_, len)| *len as usize);
        }
        Some(out)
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
            Some((b, n)) => e.starts & (1 << text.len()) != 0 && text.admits(&b[..*n as usize]),
        }
    }

    /// The kept tokens that may start at the current offset of `text` (end of
    /// generation included), ascending: the candidates llama.cpp's grammar
    /// sampler chooses among on the plain path. The grammar decides which of
    /// them the text admits.
    pub fn candidates<'a>(&'a self, text: &ActionText) -> impl Iterator<Item = i32> + 'a {
        let bit = 1u16 << text.len();
        self.entries.iter().filter(move |e| e.piece.is_none() || e.starts & bit != 0).map(|e| e.id)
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
        let i = self.index(id)?;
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

/// Earlier actions as drafts for the next one: prompt-lookup decoding over the
/// action history.
///
/// A drone's consecutive actions repeat (cruise, a held turn), and they repeat
/// most under the same instruction (the same direction hint and description), so
/// the draft for the action being generated is the newest earlier action taken
/// under the same instruction (`key`) that starts like it, else the newest one
/// under any instruction. The fast path decodes such a draft in one decoder call
/// and keeps the prefix that greedy decoding under the grammar confirms, position
/// by position, so the decision is the one without drafts. Buffers are reused:
/// recording allocates only until the book is full.
#[derive(Debug, Clone)]
pub struct DraftBook<T> {
    /// Newest first: (instruction key, tokens).
    entries: std::collections::VecDeque<(u64, Vec<T>)>,
    capacity: usize,
}

impl<T: Copy + PartialEq> DraftBook<T> {
    /// A book that keeps up to `capacity` distinct (instruction, action) pairs
    /// (0 keeps none: no drafts).
    pub fn new(capacity: usize) -> Self {
        DraftBook { entries: std::collections::VecDeque::with_capacity(capacity), capacity }
    }

    /// How many actions it holds.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Records a finished action's tokens, taken under instruction `key`, as the
    /// newest (an equal entry moves to the front instead of being stored twice;
    /// the oldest falls out when the book is full).
    pub fn record(&mut self, key: u64, tokens: &[T]) {
        if self.capacity == 0 || tokens.is_empty() {
            return;
        }
        if let Some(i) = self.entries.iter().position(|(k, e)| *k == key && e.as_slice() == tokens) {
            if let Some(e) = self.entries.remove(i) {
                self.entries.push_front(e);
            }
            return;
        }
        let mut buf = if self.entries.len() == self.capacity { self.entries.pop_back().map(|(_, b)| b) } else { None }
            .unwrap_or_else(|| Vec::with_capacity(tokens.len()));
        buf.clear();
        buf.extend_from_slice(tokens);
        self.entries.push_front((key, buf));
    }

    /// The continuation of the newest recorded action under `key` that starts
    /// with `prefix` and is longer than it, else of the newest such action under
    /// any key (empty when there is none).
    pub fn continuation(&self, key: u64, prefix: &[T]) -> &[T] {
        let fits = |e: &Vec<T>| e.len() > prefix.len() && e.starts_with(prefix);
        self.entries
            .iter()
            .find(|(k, e)| *k == key && fits(e))
            .or_else(|| self.entries.iter().find(|(_, e)| fits(e)))
            .map_or(&[], |(_, e)| &e[prefix.len()..])
    }

    /// Forgets every action.
    pub fn clear(&mut self) {
        self.entries.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerodpo_core::grammar::{action_gbnf, Grammar, ACTION_GBNF_ROOT};

    #[test]
    fn prefix_test_agrees_with_the_core_grammar() {
        let g = Grammar::parse(action_gbnf()).unwrap();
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

    /// A vocabulary shaped like the models': digits, `▁`, the prefixes of `▁LAND`
    /// and `LAND`, byte-fallback tokens for digits and the space, and EOG.
    fn spm_like() -> Vec<(i32, Vec<u8>, bool)> {
        let mut v: Vec<(i32, Vec<u8>, bool)> =
            vec![(1, b"<|endoftext|>".to_vec(), true), (3, b"<|im_end|>".to_vec(), true)];
        v.push((4 + 0x20, b" ".to_vec(), false)); // <0x20>
        for d in 0..10 {
            v.push((4 + 0x30 + d, vec![b'0' + d as u8], false)); // <0x30>..
            v.push((276 + d, vec![b'0' + d as u8], false));
        }
        v.push((260, b" ".to_vec(), false));
        for (i, p) in [" L", " LA", " LAN", " LAND", "LA", "LAN", "LAND", "L", "A", "N", "D"].iter().enumerate() {
            v.push((521 + i as i32, p.as_bytes().to_vec(), false));
        }
        v.push((700, b"hello".to_vec(), false));
        v
    }

    /// What llama.cpp's SPM tokenizer does with an action text on that vocabulary.
    fn spm_tokenize(text: &str) -> Vec<i32> {
        let (bins, land) = text.split_at(text.len().min(aerodpo_core::action::BINS_TEXT_LEN));
        let mut out: Vec<i32> = bins.bytes().map(|c| if c == b' ' { 260 } else { 276 + (c - b'0') as i32 }).collect();
        if !land.is_empty() {
            out.push(524);
        }
        out
    }

    #[test]
    fn canonical_table_forces_separators_and_the_end_after_land() {
        let v = ActionVocab::canonical(spm_like(), spm_tokenize).unwrap();
        // Ten digits, `▁`, `▁LAND` and two EOG tokens: no byte fallbacks, no bare `LAND`.
        assert_eq!(v.len(), 14);
        let mut t = ActionText::default();
        assert_eq!(v.next(&t), Next::Choose);
        assert!(!v.allowed_ids(&t).contains(&(4 + 0x30)), "byte-fallback digits are not canonical");
        t.push(b"4");
        assert_eq!(v.next(&t), Next::Choose);
        t.push(b"2");
        assert_eq!(v.next(&t), Next::Forced(260));
        for p in [b" ", b"1", b"1"] {
            t.push(p);
        }
        assert_eq!(v.next(&t), Next::Forced(260));
        for p in [b" ", b"9", b"8"] {
            t.push(p);
        }
        // After the bins: end of generation or `▁LAND`, never a lone `▁` (a dead end here).
        assert_eq!(v.next(&t), Next::Choose);
        assert_eq!(v.allowed_ids(&t), vec![1, 3, 524]);
        assert_eq!(v.candidates(&t).collect::<Vec<_>>(), vec![1, 3, 524]);
        let logits: Vec<f32> = (0..800).map(|i| if i == 260 { 100.0 } else { 0.0 }).collect();
        assert_eq!(v.choose(&t, &logits, |_| 0.0), Some(1), "the lone space is no candidate");
        t.push(b" LAND");
        assert_eq!(v.next(&t), Next::Done);
        // Every covering text has exactly the tokenizer's spelling.
        for text in covering_texts() {
            assert_eq!(v.spell(text.as_bytes()), Some(spm_tokenize(&text)), "{text}");
        }
        assert_eq!(covering_texts().len(), 6 * 99);
        // The permissive table spells the same text in many ways.
        assert!(ActionVocab::new(spm_like()).count_spellings(b"42 11 98 LAND") > 1000);
    }

    #[test]
    fn canonical_table_rejects_tokenizers_it_cannot_follow() {
        let e = ActionVocab::canonical(spm_like(), |t| {
            let mut v = spm_tokenize(t);
            v[0] = 700;
            v
        })
        .unwrap_err();
        assert!(matches!(e, CanonicalError::ForeignToken { id: 700, .. }), "{e}");
        let e = ActionVocab::canonical(spm_like(), |t| spm_tokenize(t)[1..].to_vec()).unwrap_err();
        assert!(matches!(e, CanonicalError::Mismatch { .. }), "{e}");
        assert!(e.to_string().contains("spell"), "{e}");
        // ` LAND` sometimes as `▁LAND`, sometimes as `▁` + `LAND`: two spellings at offset 8.
        let mut k = 0;
        let e = ActionVocab::canonical(spm_like(), |t| {
            k += 1;
            let mut v = spm_tokenize(t);
            if v.len() == 9 && k % 4 == 0 {
                v.pop();
                v.extend([260, 527]);
            }
            v
        })
        .unwrap_err();
        assert!(matches!(e, CanonicalError::Ambiguous { n: 2, .. }), "{e}");
        let no_eog: Vec<_> = spm_like().into_iter().filter(|t| !t.2).collect();
        assert_eq!(ActionVocab::canonical(no_eog, spm_tokenize).unwrap_err(), CanonicalError::NoEog);
    }
    #[test]
    fn draft_book_offers_the_newest_matching_continuation() {
        let mut b = DraftBook::new(3);
        assert!(b.continuation(0, &[]).is_empty());
        b.record(0, &[1, 2, 3, 4]);
        b.record(0, &[1, 2, 5, 6]);
        assert_eq!(b.continuation(0, &[]), &[1, 2, 5, 6]);
        assert_eq!(b.continuation(0, &[1, 2]), &[5, 6]);
        assert_eq!(b.continuation(0, &[1, 2, 3]), &[4]);
        // A complete match has nothing left to offer; no match offers nothing.
        assert!(b.continuation(0, &[1, 2, 3, 4]).is_empty());
        assert!(b.continuation(0, &[7]).is_empty());
        // Recording an action again moves it to the front without a copy.
        b.record(0, &[1, 2, 3, 4]);
        assert_eq!(b.len(), 2);
        assert_eq!(b.continuation(0, &[1]), &[2, 3, 4]);
        // Full: the oldest falls out.
        b.record(0, &[8, 9]);
        b.record(0, &[7, 7]);
        assert_eq!(b.len(), 3);
        assert!(b.continuation(0, &[1, 2, 5]).is_empty(), "the oldest entry was dropped");
        assert_eq!(b.continuation(0, &[1, 2]), &[3, 4]);
        b.clear();
        assert!(b.is_empty());
        // A book of capacity 0 never offers a draft.
        let mut z = DraftBook::new(0);
        z.record(0, &[1, 2]);
        assert!(z.is_empty() && z.continuation(0, &[1]).is_empty());
    }

    #[test]
    fn draft_book_prefers_the_same_instruction() {
        let mut b = DraftBook::new(8);
        b.record(1, &[1, 2, 3]);
        b.record(2, &[1, 2, 4]);
        b.record(2, &[5, 6, 7]);
        // The newest under the key, even when another key's action is newer.
        assert_eq!(b.continuation(1, &[]), &[1, 2, 3]);
        assert_eq!(b.continuation(2, &[]), &[5, 6, 7]);
        assert_eq!(b.continuation(2, &[1]), &[2, 4]);
        // Nothing under the key that fits: the newest under any key.
        assert_eq!(b.continuation(1, &[5]), &[6, 7]);
        assert_eq!(b.continuation(3, &[]), &[5, 6, 7]);
        // The same tokens under two keys are two entries.
        b.record(1, &[5, 6, 7]);
        assert_eq!(b.len(), 4);
        assert_eq!(b.continuation(1, &[]), &[5, 6, 7]);
    }
}
