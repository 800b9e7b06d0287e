//! GGUF headers, read without llama.cpp (the parser lives in `aerodpo-core`, where
//! it is fuzzed; re-exported here, where the model directory's checks use it).

pub use aerodpo_core::gguf::*;
