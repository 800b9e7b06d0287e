// The runtime's `fly.toml`: any text parses into a checked config or a named
// error, never a panic; an accepted config gives its llama settings.
//
// The property, shared by the fuzz target and the corpus replay test of its crate.

use aerodpo_runtime::config::FlyConfig;
use std::path::Path;

/// Panics when the property does not hold for `data`.
pub fn check(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(cfg) = FlyConfig::parse(text, Path::new("fuzz.toml")) {
            let _ = cfg.llama_config();
        }
    }
}
