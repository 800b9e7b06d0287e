//! The one inference layer over llama.cpp: what the runtime's policy, the
//! trainer (parity, evaluation, the DPO reference), the quantizer and the
//! benches all run on.
//!
//! * [`Model`] — a text GGUF loaded once: vocabulary, chat template, GGUF
//!   metadata, LoRA [`Adapter`]s. Cloning shares it.
//! * [`Session`] — a decoder context and the projector on a model: tokenize a
//!   prompt with its image, prefill, logits, decode tokens or embedding rows,
//!   trim the cache, teacher-forced log-probabilities ([`Session::score`]).
//! * [`Sampler`] — llama.cpp's grammar (+ logit bias, greedy) sampler chain.
//! * [`quantize_file`] — llama.cpp's quantizer.
//!
//! Every `unsafe` block lives in the private `ffi` module, each with the
//! invariant it relies on; what this module exports is safe. A model outlives
//! everything made on it (each holds a reference count), so objects may be
//! dropped in any order.

mod error;
mod ffi;
mod model;
mod params;
mod sampler;
mod session;

pub use error::{backend, InferError};
pub use model::{Adapter, Model, ModelParams};
pub use params::{CacheType, FlashAttention};
pub use sampler::Sampler;
pub use session::{image_marker, Chunk, Chunks, Image, Prefill, Session, SessionParams};

use std::path::Path;

/// ggml's name of a tensor type id (`q8_0`, …; `type#N` for an unknown id).
pub fn ggml_type_name(id: u32) -> String {
    ffi::type_name(id)
}

/// llama.cpp's quantizer: `input` into `output` as file type `ftype` (a
/// `llama_ftype`) on `threads` threads. Returns llama.cpp's return code (0 on
/// success) and its log text of the call (where it reports fallbacks).
pub fn quantize_file(input: &Path, output: &Path, ftype: u32, threads: u32) -> Result<(u32, String), InferError> {
    backend()?;
    ffi::quantize_file(input, output, ftype, threads).map_err(InferError::Eval)
}
