//! The runtime's `fly.toml`: any text parses into a checked config or a named
//! error, never a panic; an accepted config gives its llama settings.
#![no_main]

include!("../checks/fly_toml.rs");

libfuzzer_sys::fuzz_target!(|data: &[u8]| check(data));
