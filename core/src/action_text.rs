//! The action language, defined once: what may stand at each character of an
//! action text (`FF DD YY`, bins `00..=98`, optionally ` LAND`).
//!
//! Everything that reads or constrains action texts comes from [`SLOTS`]:
//!
//! * the prefix automaton ([`is_action_prefix`], [`ActionText`]) with which the
//!   runtime constrains and drafts tokens and the trainer decodes in candle;
//! * the parser [`Decision::parse`](crate::Decision::parse), which walks the
//!   same slots to name what is wrong;
//! * the GBNF grammar llama.cpp's sampler runs ([`crate::grammar::action_gbnf`]),
//!   written out from the same constants.
//!
//! The grammar module's interpreter proves that the GBNF's language is the
//! parser's, text for text.

/// Bins per axis.
pub const BIN_COUNT: u8 = 99;
/// The largest bin (`98`).
pub const BIN_MAX: u8 = BIN_COUNT - 1;
/// The text that marks a stop.
pub const LAND_SUFFIX: &str = " LAND";
/// Length of `FF DD YY`.
pub const BINS_TEXT_LEN: usize = 8;
/// The longest valid action text, `FF DD YY LAND`.
pub const MAX_ACTION_TEXT_LEN: usize = BINS_TEXT_LEN + LAND_SUFFIX.len();

/// What one character position of an action text holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slot {
    /// The first digit of a bin (`0..=BIN_MAX / 10`).
    High,
    /// The second digit of a bin (any digit, but the bin stays `≤ BIN_MAX`).
    Low,
    /// The space between bins.
    Space,
    /// Byte `k` of the ` LAND` suffix.
    Land(usize),
}

/// The slots of the longest action text, in order; a text is complete after
/// [`BINS_TEXT_LEN`] or [`MAX_ACTION_TEXT_LEN`] of them.
pub const SLOTS: [Slot; MAX_ACTION_TEXT_LEN] = {
    let mut s = [Slot::High; MAX_ACTION_TEXT_LEN];
    let mut i = 0;
    while i < MAX_ACTION_TEXT_LEN {
        s[i] = if i >= BINS_TEXT_LEN {
            Slot::Land(i - BINS_TEXT_LEN)
        } else {
            match i % 3 {
                0 => Slot::High,
                1 => Slot::Low,
                _ => Slot::Space,
            }
        };
        i += 1;
    }
    s
};

/// The largest first digit of a bin.
pub const HIGH_MAX: u8 = BIN_MAX / 10;
/// The largest second digit after the largest first digit.
pub const LOW_MAX_AFTER_HIGH_MAX: u8 = BIN_MAX % 10;

impl Slot {
    /// Whether `c` may stand in this slot after `prev` (the byte before it).
    pub fn admits(self, prev: Option<u8>, c: u8) -> bool {
        match self {
            Slot::High => c.is_ascii_digit() && c - b'0' <= HIGH_MAX,
            Slot::Low => c.is_ascii_digit() && !(prev == Some(b'0' + HIGH_MAX) && c - b'0' > LOW_MAX_AFTER_HIGH_MAX),
            Slot::Space => c == b' ',
            Slot::Land(k) => LAND_SUFFIX.as_bytes().get(k) == Some(&c),
        }
    }
}

/// Where `s` stops being a prefix of an action text: `None` when all of it is
/// one (the empty text included), else the offset of the first byte no text
/// admits there (`MAX_ACTION_TEXT_LEN` for a text that is too long).
pub fn first_bad_byte(s: &[u8]) -> Option<usize> {
    for (i, &c) in s.iter().enumerate() {
        let Some(slot) = SLOTS.get(i) else { return Some(i) };
        if !slot.admits(i.checked_sub(1).map(|j| s[j]), c) {
            return Some(i);
        }
    }
    None
}

/// True when `s` is a prefix of some valid action text (the empty text included).
pub fn is_action_prefix(s: &[u8]) -> bool {
    first_bad_byte(s).is_none()
}

/// True when `s` is a complete action text.
pub fn is_action_complete(s: &[u8]) -> bool {
    (s.len() == BINS_TEXT_LEN || s.len() == MAX_ACTION_TEXT_LEN) && is_action_prefix(s)
}

/// The text of an action being generated (fixed capacity, no allocation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ActionText {
    buf: [u8; MAX_ACTION_TEXT_LEN],
    len: usize,
}

impl ActionText {
    /// The bytes so far.
    pub fn as_bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }
    /// Bytes so far.
    pub fn len(&self) -> usize {
        self.len
    }
    /// Nothing written yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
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
        let mut prev = self.len.checked_sub(1).map(|j| self.buf[j]);
        for (k, &c) in piece.iter().enumerate() {
            if !SLOTS[self.len + k].admits(prev, c) {
                return false;
            }
            prev = Some(c);
        }
        true
    }
    /// Appends a piece that [`ActionText::admits`]; false (and unchanged) otherwise.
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ActionBins, Decision};

    #[test]
    fn every_decision_text_is_complete_and_every_prefix_admitted() {
        for f in (0..=BIN_MAX).step_by(7) {
            for d in 0..=BIN_MAX {
                for land in [false, true] {
                    let text = Decision { bins: ActionBins::new(f, d, BIN_MAX - d).unwrap(), land }.to_string();
                    assert!(is_action_complete(text.as_bytes()), "{text}");
                    let mut t = ActionText::default();
                    for c in text.bytes() {
                        assert!(t.push(&[c]), "{text}");
                    }
                    assert_eq!(t.is_final(), land);
                }
            }
        }
    }

    #[test]
    fn the_automaton_and_the_parser_agree_on_every_short_text() {
        // Every text over the bytes that matter, up to 9 bytes: prefix and
        // completeness as the parser sees them.
        let alphabet = b"0189 LAX";
        let mut texts = vec![Vec::new()];
        for _ in 0..9 {
            let next: Vec<Vec<u8>> = texts
                .iter()
                .filter(|t| t.len() < 9 && is_action_prefix(t))
                .flat_map(|t| alphabet.iter().map(move |&c| [t.as_slice(), &[c]].concat()))
                .collect();
            texts.extend(next);
        }
        for t in &texts {
            let s = std::str::from_utf8(t).unwrap();
            assert_eq!(is_action_complete(t), Decision::parse(s).is_ok(), "{s:?}");
        }
        assert!(texts.len() > 1000);
    }

    #[test]
    fn bins_above_the_maximum_and_stray_bytes_are_refused() {
        assert_eq!(first_bad_byte(b"99"), Some(1));
        assert_eq!(first_bad_byte(b"98 9"), None);
        assert_eq!(first_bad_byte(b"12x"), Some(2));
        assert_eq!(first_bad_byte(b"12 34 56 LANDX"), Some(MAX_ACTION_TEXT_LEN));
        assert!(!ActionText::default().admits(b""));
        let mut t = ActionText::default();
        assert!(t.push(b"12 3"));
        assert!(!t.push(b"x"));
        assert_eq!(t.as_str(), "12 3");
    }
}
