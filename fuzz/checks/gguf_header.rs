// The GGUF header checks the runtime runs before llama.cpp sees a file:
// any bytes give a header or a named error, never a panic, and an accepted
// header's tensors fit in the bytes.
//
// The property, shared by the fuzz target and the corpus replay test of its crate.

use aerodpo_core::gguf::GgufHeader;
use std::path::Path;

/// Panics when the property does not hold for `data`.
pub fn check(data: &[u8]) {
    if let Ok(h) = GgufHeader::parse(data, Path::new("fuzz.gguf")) {
        assert!(h.needed_len <= data.len() as u64);
        assert!(h.data_start >= h.kv_end);
        let _ = h.architecture();
    }
}
