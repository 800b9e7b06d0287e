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

mod ffi;
mod model;
mod params;
mod sampler;
mod session;

pub use model::{Adapter, Model, ModelParams};
pub use params::{CacheType, FlashAttention};
pub use sampler::Sampler;
pub use session::{image_marker, Chunk, Chunks, Image, Prefill, Session, SessionParams};

use llama_cpp_2::llama_backend::LlamaBackend;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Why an inference call failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InferError {
    /// llama.cpp's backend could not be initialised.
    #[error("llama.cpp backend: {0}")]
    Backend(String),
    /// llama.cpp refused the text model.
    #[error("llama.cpp could not load the text model {path} (run with RUST_LOG=llama_cpp_2=info for its log)")]
    Model {
        /// The file.
        path: PathBuf,
    },
    /// llama.cpp refused a LoRA adapter.
    #[error(
        "llama.cpp could not load the LoRA adapter {path} for {model} (run with RUST_LOG=llama_cpp_2=info for its log)"
    )]
    Adapter {
        /// The adapter.
        path: PathBuf,
        /// The base.
        model: PathBuf,
    },
    /// llama.cpp refused to set the adapters on a context.
    #[error("llama.cpp refused the LoRA adapters of {model}")]
    SetAdapters {
        /// The base.
        model: PathBuf,
    },
    /// The model has no chat template.
    #[error("{path} carries no tokenizer.chat_template")]
    NoChatTemplate {
        /// The model file.
        path: PathBuf,
    },
    /// The chat template failed.
    #[error("chat template of {path}: {message}")]
    Template {
        /// The model file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// llama.cpp could not create a context.
    #[error(
        "llama.cpp could not create a context of {n_ctx} tokens for {path} (flash attention {flash_attn:?}, KV cache {cache_k}/{cache_v}; run with RUST_LOG=llama_cpp_2=info for its log)"
    )]
    Context {
        /// The model.
        path: PathBuf,
        /// The requested context.
        n_ctx: u32,
        /// The flash-attention setting asked for.
        flash_attn: FlashAttention,
        /// The K cache type asked for.
        cache_k: &'static str,
        /// The V cache type asked for.
        cache_v: &'static str,
    },
    /// mtmd refused the projector.
    #[error("mtmd could not load the projector {mmproj} for {model} (run with RUST_LOG=llama_cpp_2=info for its log)")]
    Projector {
        /// The projector.
        mmproj: PathBuf,
        /// The model.
        model: PathBuf,
    },
    /// A grammar could not be built against the vocabulary.
    #[error("the grammar could not be built for {path}: {reason}")]
    Grammar {
        /// The model.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// mtmd could not tokenize the prompt or preprocess the image.
    #[error("mtmd tokenize: {0}")]
    Tokenize(String),
    /// The prompt does not fit in the context.
    #[error("the prompt needs {need} positions but the context holds {n_ctx}")]
    ContextFull {
        /// Positions needed.
        need: u32,
        /// Context size.
        n_ctx: u32,
    },
    /// Image encoding or prompt evaluation failed.
    #[error("prompt evaluation: {0}")]
    Eval(String),
    /// A decoder call failed.
    #[error("decode: {0}")]
    Decode(String),
}

static BACKEND: OnceLock<Result<LlamaBackend, String>> = OnceLock::new();

/// The process-wide llama.cpp backend (initialised once; llama.cpp's log goes to `tracing`).
pub fn backend() -> Result<&'static LlamaBackend, InferError> {
    BACKEND
        .get_or_init(|| {
            llama_cpp_2::send_logs_to_tracing(llama_cpp_2::LogOptions::default());
            LlamaBackend::init().map_err(|e| e.to_string())
        })
        .as_ref()
        .map_err(|e| InferError::Backend(e.clone()))
}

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
