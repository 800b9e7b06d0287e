// The bridge's TOML config: any text parses into a validated config or a
// named error, never a panic.
//
// The property, shared by the fuzz target and the corpus replay test of its crate.

use aerodpo_bridge::config::BridgeConfig;
use std::path::Path;

/// Panics when the property does not hold for `data`.
pub fn check(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(cfg) = BridgeConfig::from_toml_str(text, Path::new("fuzz.toml")) {
            cfg.validate().expect("a config once validated stays valid");
        }
    }
}
