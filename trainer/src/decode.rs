//! Grammar-constrained greedy decoding of the action text in candle, token for
//! token the way llama.cpp's grammar sampler + greedy sampler choose: a token is
//! allowed when its plain-text piece keeps the text a prefix of
//! `FF DD YY[ LAND]` (bins `00..=98`), and the end-of-turn token only once the
//! text is complete.

pub use aerodpo_core::action_text::{is_action_complete, is_action_prefix};

/// The allowed token with the highest logit after `text` (first one on ties, as
/// llama.cpp's greedy sampler), given every token's piece and whether it ends a turn.
pub fn constrained_argmax(
    logits: &[f32],
    text: &[u8],
    piece: impl Fn(u32) -> Vec<u8>,
    is_eog: impl Fn(u32) -> bool,
) -> Option<u32> {
    let complete = is_action_complete(text);
    let mut best: Option<(u32, f32)> = None;
    let mut buf = text.to_vec();
    for (i, &l) in logits.iter().enumerate() {
        let id = i as u32;
        let allowed = if is_eog(id) {
            complete
        } else {
            let p = piece(id);
            if p.is_empty() {
                false
            } else {
                buf.truncate(text.len());
                buf.extend_from_slice(&p);
                is_action_prefix(&buf)
            }
        };
        if allowed && best.is_none_or(|(_, b)| l > b) {
            best = Some((id, l));
        }
    }
    best.map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerodpo_core::grammar::{action_gbnf, Grammar, ACTION_GBNF_ROOT};

    #[test]
    fn prefixes_agree_with_the_core_grammar() {
        let g = Grammar::parse(action_gbnf()).unwrap();
        for s in ["00 49 49", "98 98 98 LAND", "12 34 56", "99 00 00", "1 2 3", "00 49 49 LANDX", "9a 00 00"] {
            assert_eq!(is_action_complete(s.as_bytes()), g.accepts(ACTION_GBNF_ROOT, s).unwrap(), "{s}");
        }
        // Every prefix of a valid text is a prefix; a bad char breaks it.
        let t = b"45 07 98 LAND";
        for n in 0..=t.len() {
            assert!(is_action_prefix(&t[..n]));
        }
        assert!(!is_action_prefix(b"45 07 99"));
        assert!(!is_action_prefix(b"45  "));
        assert!(!is_action_complete(b"45 07 9"));
    }

    #[test]
    fn argmax_respects_the_grammar() {
        // ids: 0 eog, 1 "7", 2 "x", 3 " ", 4 "" (control)
        let pieces = |i: u32| match i {
            1 => b"7".to_vec(),
            2 => b"x".to_vec(),
            3 => b" ".to_vec(),
            _ => vec![],
        };
        let eog = |i: u32| i == 0;
        let l = [5.0, 1.0, 9.0, 2.0, 10.0];
        assert_eq!(constrained_argmax(&l, b"", pieces, eog), Some(1));
        assert_eq!(constrained_argmax(&l, b"77", pieces, eog), Some(3));
        assert_eq!(constrained_argmax(&l, b"77 77 77", pieces, eog), Some(0));
    }
}
