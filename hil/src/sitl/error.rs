//! Why the endpoint could not run.

use aerodpo_sim::Split;
use std::path::PathBuf;

/// Why the endpoint could not run.
#[derive(Debug, thiserror::Error)]
pub enum SitlError {
    /// The route does not exist.
    #[error("route {route} of {split}: {what}")]
    Route {
        /// Split.
        split: Split,
        /// Route.
        route: u32,
        /// Why.
        what: String,
    },
    /// The UDP socket could not be set up.
    #[error("MAVLink endpoint towards {peer}: {source}")]
    Link {
        /// The peer.
        peer: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The camera service failed.
    #[error("camera: {0}")]
    Camera(String),
    /// The record could not be written.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}
