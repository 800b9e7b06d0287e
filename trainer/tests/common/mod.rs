//! Shared helpers of the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The repository root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The committed init fixture directory.
pub fn fixture_dir() -> PathBuf {
    repo().join("fixtures").join("aerodpo-tiny-init")
}
