// The action parser and the prefix automaton: never panic, agree with each
// other, and a parsed action prints back as the same text.
//
// The property, shared by the fuzz target and the corpus replay test of its crate.

use aerodpo_core::action_text::{is_action_complete, is_action_prefix, ActionText};
use aerodpo_core::Decision;

/// Panics when the property does not hold for `data`.
pub fn check(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let parsed = Decision::parse(&text);
    assert_eq!(parsed.is_ok(), is_action_complete(text.as_bytes()), "{text:?}");
    if let Ok(d) = parsed {
        assert_eq!(d.to_string(), text);
    }
    let mut t = ActionText::default();
    let pushed = t.push(data);
    assert_eq!(pushed, !data.is_empty() && is_action_prefix(data));
}
