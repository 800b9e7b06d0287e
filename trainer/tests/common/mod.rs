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

/// llama.cpp threads in tests: one. ggml's worker threads spin at every graph
/// barrier, so on CI cores shared with other jobs two threads can be 10–100×
/// slower than one (measured here: 68 ms vs 5 ms per fixture image step under
/// load), while one thread is never more than ~1.3× slower.
pub const TEST_THREADS: i32 = 1;
