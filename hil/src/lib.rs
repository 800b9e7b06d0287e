//! # aerodpo-hil
//!
//! Hardware-in-the-loop: the AeroDPO world behind MAVLink and iceoryx2, flown by the real
//! runtime process (`aerodpo-fly run`), exactly as it would fly a drone.
//!
//! * [`sitl`] — one route of the world behind a PX4-like (or ArduPilot-Copter-like) MAVLink
//!   endpoint, its camera rendered straight into loaned iceoryx2 samples, real-time,
//!   accelerated or lockstep time.
//! * [`run`] — the orchestration of world + runtime as two processes per episode, with
//!   process faults (kill, stall), per-episode logs, metrics and trajectory pictures.
//! * [`camera`] — the world as the cameras of a real autopilot (ArduCopter SITL flies the
//!   dynamics; the world renders and judges at the pose the autopilot reports).
//! * [`faults`] — seeded frame and MAVLink faults inside the endpoint.
#![warn(missing_docs)]

pub mod camera;
pub mod faults;
pub mod plumbing;
pub mod real;
pub mod run;
pub mod sitl;

pub use camera::{run_camera, CameraConfig, FrameMap, CAMERA_COMPONENT};
pub use faults::Faults;
pub use plumbing::{ArduCopterSitl, EpisodeRun, Measurements, RunConfig, RunError, RunReport};
pub use run::run_episodes;
pub use sitl::{decision_for, run_sitl, Drive, Flavour, SitlConfig, SitlError, SitlRecord, Speed};

/// Writes `bytes` to `path` through a temporary file and a rename (nothing half-written).
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}
