//! The bridge's TOML config: any text parses into a validated config or a
//! named error, never a panic.
#![no_main]

include!("../checks/bridge_config.rs");

libfuzzer_sys::fuzz_target!(|data: &[u8]| check(data));
