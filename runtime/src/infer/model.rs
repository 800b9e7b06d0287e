//! [`Model`]: a text GGUF loaded once — its vocabulary, chat template,
//! metadata and LoRA adapters — shared by every [`Session`](super::Session) on it.

use super::error::{backend, InferError};
use super::ffi::{apply_chat_template, RawAdapter, RawModel};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// How a model is loaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ModelParams {
    /// Layers offloaded to the GPU (0 = CPU only; needs the `cuda` feature).
    pub n_gpu_layers: u32,
    /// The vocabulary and metadata only (no weights): a tokenizer.
    pub vocab_only: bool,
}

/// A loaded text model. Cloning shares it (the weights are loaded once).
#[derive(Clone)]
pub struct Model(Arc<Inner>);

struct Inner {
    raw: Arc<RawModel>,
    path: PathBuf,
    template: Option<String>,
    n_vocab: usize,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model").field("path", &self.0.path).field("n_vocab", &self.0.n_vocab).finish_non_exhaustive()
    }
}

/// A LoRA adapter loaded on a [`Model`] (kept alive by every session it is set on).
#[derive(Clone, Debug)]
pub struct Adapter {
    pub(crate) raw: Arc<RawAdapter>,
    path: PathBuf,
}

impl Adapter {
    /// The adapter file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Who speaks in a chat turn.
const USER: &str = "user";

impl Model {
    /// Loads `path` (the llama.cpp backend is initialised on first use).
    pub fn load(path: &Path, params: &ModelParams) -> Result<Self, InferError> {
        backend()?;
        let raw = RawModel::load(path, params.n_gpu_layers, params.vocab_only)
            .ok_or_else(|| InferError::Model { path: path.to_path_buf() })?;
        let template = raw.chat_template();
        let n_vocab = raw.n_vocab().max(0) as usize;
        Ok(Model(Arc::new(Inner { raw: Arc::new(raw), path: path.to_path_buf(), template, n_vocab })))
    }

    /// The vocabulary and metadata of `path` only (a tokenizer).
    pub fn load_vocab(path: &Path) -> Result<Self, InferError> {
        Self::load(path, &ModelParams { n_gpu_layers: 0, vocab_only: true })
    }

    pub(crate) fn raw(&self) -> &Arc<RawModel> {
        &self.0.raw
    }

    /// The GGUF file.
    pub fn path(&self) -> &Path {
        &self.0.path
    }

    /// Vocabulary size.
    pub fn n_vocab(&self) -> usize {
        self.0.n_vocab
    }

    /// Width of the decoder.
    pub fn n_embd(&self) -> u32 {
        self.0.raw.n_embd().max(0) as u32
    }

    /// Attention heads.
    pub fn n_head(&self) -> u32 {
        self.0.raw.n_head().max(0) as u32
    }

    /// Decoder layers.
    pub fn n_layer(&self) -> u32 {
        self.0.raw.n_layer().max(0) as u32
    }

    /// Parameters.
    pub fn n_params(&self) -> u64 {
        self.0.raw.n_params()
    }

    /// The context length it was trained with (0 when the file does not say).
    pub fn n_ctx_train(&self) -> u32 {
        self.0.raw.n_ctx_train().max(0) as u32
    }

    /// A GGUF metadata value as text.
    pub fn meta_str(&self, key: &str) -> Option<String> {
        self.0.raw.meta_str(key)
    }

    /// The chat template (`tokenizer.chat_template`), if the file has one.
    pub fn chat_template(&self) -> Option<&str> {
        self.0.template.as_deref()
    }

    /// The prompt of one user turn: the chat template applied to `content`,
    /// with the assistant's turn opened.
    pub fn chat_prompt(&self, content: &str) -> Result<String, InferError> {
        let t = self.chat_template().ok_or_else(|| InferError::NoChatTemplate { path: self.0.path.clone() })?;
        apply_chat_template(t, USER, content, true).ok_or_else(|| InferError::Template {
            path: self.0.path.clone(),
            message: "llama.cpp does not know this template or the turn holds a NUL byte".into(),
        })
    }

    /// Tokens of `text` (`add_special`: BOS where the vocabulary adds one;
    /// `parse_special`: control tokens written as text become single tokens).
    pub fn tokenize(&self, text: &str, add_special: bool, parse_special: bool) -> Vec<i32> {
        self.0.raw.tokenize(text.as_bytes(), add_special, parse_special)
    }

    /// The bytes a token stands for (`special`: control tokens as their text,
    /// as llama.cpp's grammar sees them; otherwise empty for control tokens).
    pub fn piece(&self, token: i32, special: bool) -> Vec<u8> {
        self.0.raw.piece(token, special)
    }

    /// Whether a token ends generation.
    pub fn is_eog(&self, token: i32) -> bool {
        self.0.raw.is_eog(token)
    }

    /// Every token with its piece (`special` as in [`Model::piece`]).
    pub fn tokens(&self, special: bool) -> impl Iterator<Item = (i32, Vec<u8>)> + '_ {
        (0..self.0.n_vocab as i32).map(move |t| (t, self.piece(t, special)))
    }

    /// Loads a LoRA adapter for this model.
    pub fn adapter(&self, path: &Path) -> Result<Adapter, InferError> {
        let raw = RawAdapter::load(&self.0.raw, path)
            .ok_or_else(|| InferError::Adapter { path: path.to_path_buf(), model: self.0.path.clone() })?;
        Ok(Adapter { raw: Arc::new(raw), path: path.to_path_buf() })
    }
}
