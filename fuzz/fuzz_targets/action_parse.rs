//! The action parser and the prefix automaton: never panic, agree with each
//! other, and a parsed action prints back as the same text.
#![no_main]

include!("../checks/action_parse.rs");

libfuzzer_sys::fuzz_target!(|data: &[u8]| check(data));
