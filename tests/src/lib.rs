//! End-to-end tests across the AeroDPO crates live in `tests/tests/`; this
//! library holds what they share.

use std::path::PathBuf;

/// The workspace root.
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The committed random-init tiny model (text GGUF + mmproj).
pub fn tiny_fixture_dir() -> PathBuf {
    workspace_root().join("fixtures").join("aerodpo-tiny-init")
}
