//! Why an SFT run failed.

use crate::checkpoint;
use crate::demos::DataError;
use std::path::{Path, PathBuf};

/// Why SFT failed.
#[derive(Debug, thiserror::Error)]
pub enum SftError {
    /// The options are unusable.
    #[error("invalid SFT options: {0}")]
    Options(String),
    /// The demonstrations could not be read.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A demonstration does not fit the model (e.g. mosaic size).
    #[error("demonstration {index} (route {route}, step {step}) does not fit the model: {message}")]
    Sample {
        /// Sample index.
        index: usize,
        /// Route.
        route: u32,
        /// Step.
        step: u32,
        /// What is wrong.
        message: String,
    },
    /// The checkpoint to resume from is unusable or does not match.
    #[error("cannot resume from {path}: {message}")]
    Resume {
        /// The checkpoint directory.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Loading a checkpoint failed.
    #[error(transparent)]
    Load(#[from] checkpoint::LoadError),
    /// Saving a checkpoint failed.
    #[error(transparent)]
    Save(#[from] checkpoint::SaveError),
    /// The vocabulary could not be loaded.
    #[error(transparent)]
    Llama(#[from] crate::llama::LlamaError),
    /// A batch could not be built.
    #[error(transparent)]
    Infer(#[from] crate::infer::InferError),
    /// A tensor operation failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// A file could not be written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// The loss became NaN or infinite.
    #[error("the loss diverged (non-finite) at step {0}; lower --lr")]
    Diverged(u64),
}

pub(crate) fn io(path: &Path, e: impl std::fmt::Display) -> SftError {
    SftError::Io { path: path.to_path_buf(), message: e.to_string() }
}
