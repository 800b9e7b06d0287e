//! Why a [`LlamaPolicy`](super::LlamaPolicy) could not load or decide.

use crate::infer::InferError;
use crate::model_dir::ModelDirError;
use aerodpo_core::{ParseError, PromptError};
use std::path::PathBuf;

/// Why a [`LlamaPolicy`] could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The model directory is incomplete or its files do not fit together.
    #[error(transparent)]
    ModelDir(#[from] ModelDirError),
    /// llama.cpp refused the model, an adapter, the context or the projector.
    #[error(transparent)]
    Infer(#[from] InferError),
    /// A setting is out of range.
    #[error("invalid setting: {0}")]
    Config(String),
    /// The projector has no vision encoder.
    #[error("{mmproj} has no vision encoder")]
    NoVision {
        /// The projector.
        mmproj: PathBuf,
    },
    /// The grammar could not be built against this vocabulary.
    #[error("the action grammar could not be built for {path}: {reason}")]
    Grammar {
        /// The model.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The vocabulary cannot spell an action.
    #[error("the vocabulary of {path} cannot spell action texts: {reason}")]
    Vocab {
        /// The model.
        path: PathBuf,
        /// What is missing.
        reason: String,
    },
}

/// Why one decision failed (the policy stays usable).
#[derive(Debug, thiserror::Error)]
pub enum DecideError {
    /// The user turn could not be put into the prompt.
    #[error("prompt: {0}")]
    Prompt(#[from] PromptError),
    /// The observation's pixels do not match its size.
    #[error("observation: {0}")]
    Observation(#[from] crate::policy::ObservationError),
    /// The observation image does not match what the model was configured for.
    #[error("observation image is {got_w}×{got_h} px but this policy expects {want_w}×{want_h}")]
    FrameSize {
        /// Width given.
        got_w: u32,
        /// Height given.
        got_h: u32,
        /// Width expected.
        want_w: u32,
        /// Height expected.
        want_h: u32,
    },
    /// The observation cannot be fitted into the projector's square input
    /// (`aerodpo.image_fit` of mmproj.gguf).
    #[error("observation image: {0}")]
    Fit(#[from] aerodpo_core::FitError),
    /// llama.cpp's chat template failed.
    #[error("chat template: {0}")]
    Template(String),
    /// The prompt does not fit in the context.
    #[error("the prompt needs {need} positions plus the action but the context holds {n_ctx}")]
    ContextFull {
        /// Positions needed.
        need: u32,
        /// Context size.
        n_ctx: u32,
    },
    /// llama.cpp could not tokenize, encode, evaluate or decode.
    #[error(transparent)]
    Infer(#[from] InferError),
    /// The grammar admitted nothing (a vocabulary defect).
    #[error("the action grammar admits no token after {text:?}")]
    Stuck {
        /// The text so far.
        text: String,
    },
    /// The generated text is not an action (cannot happen under the grammar; kept as a guard).
    #[error("generated {text:?}, which is not an action: {source}")]
    Parse {
        /// The text.
        text: String,
        /// The parser's reason.
        source: ParseError,
    },
}
