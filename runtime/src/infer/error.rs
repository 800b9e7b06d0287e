//! Why an inference call failed, and the process-wide llama.cpp backend.

use super::params::FlashAttention;
use llama_cpp_2::llama_backend::LlamaBackend;
use std::path::PathBuf;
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
