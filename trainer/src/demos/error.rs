//! Why recording or reading demonstrations failed.

use aerodpo_sim::Split;
use std::path::{Path, PathBuf};

/// Why recording or reading demonstrations failed.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The options are unusable.
    #[error("invalid demonstration options: {0}")]
    Options(String),
    /// A route could not be built or flown.
    #[error("route {route} of {split}: {message}")]
    Route {
        /// Split.
        split: Split,
        /// Route.
        route: u32,
        /// What failed.
        message: String,
    },
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A shard is not a valid demonstration shard (truncated, wrong columns, bad values).
    #[error("demonstration shard {path} is corrupt: {message}")]
    Corrupt {
        /// The shard.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The directory has no shards or no samples.
    #[error("no demonstrations in {0}: expected demos-*.parquet shards with at least one sample")]
    Empty(PathBuf),
    /// The existing shards were recorded with other options.
    #[error("{path} was recorded with other options ({message}); use another --out or the same options")]
    OptionsMismatch {
        /// The manifest.
        path: PathBuf,
        /// What differs.
        message: String,
    },
}

pub(crate) fn io(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::Io { path: path.to_path_buf(), message: e.to_string() }
}
