//! How the endpoint runs: the route, the link, the autopilot flavour, time and faults.

use crate::faults::Faults;
use aerodpo_sim::Split;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Duration;

/// How fast simulated time runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Speed {
    /// N × the wall clock (1 = real time).
    Factor(f64),
    /// As fast as the runtime answers: the world waits for each decision.
    Lockstep,
}

impl std::str::FromStr for Speed {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "max" || s == "lockstep" {
            return Ok(Speed::Lockstep);
        }
        let f: f64 =
            s.trim_end_matches('x').parse().map_err(|_| format!("{s:?} is not `max` or a factor like 1 or 4"))?;
        if !(f.is_finite() && f > 0.0 && f <= 1000.0) {
            return Err(format!("speed factor {f} is outside (0, 1000]"));
        }
        Ok(Speed::Factor(f))
    }
}

/// Which autopilot the endpoint imitates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Flavour {
    /// PX4 (OFFBOARD).
    Px4,
    /// ArduPilot Copter (GUIDED).
    Ardupilot,
}

/// What moves the vehicle during an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Drive {
    /// The world's own primitive tracker for the announced primitive (exactly `Episode::step`).
    Tracker,
    /// The MAVLink setpoints received, as an autopilot flies them.
    Setpoints,
}

/// Everything the endpoint needs.
#[derive(Debug, Clone)]
pub struct SitlConfig {
    /// Route split.
    pub split: Split,
    /// Route index.
    pub route: u32,
    /// Where the runtime listens (`127.0.0.1:PORT`); we send there (udpout).
    pub peer: String,
    /// Autopilot flavour.
    pub flavour: Flavour,
    /// Time mode.
    pub speed: Speed,
    /// What flies the actions.
    pub drive: Drive,
    /// Camera view size, px.
    pub view_size: u32,
    /// Whether frames carry depth.
    pub depth: bool,
    /// iceoryx2 camera service.
    pub camera_service: String,
    /// Camera rate in simulated time (non-lockstep), Hz.
    pub camera_hz: f64,
    /// In lockstep, wall time without any message from the runtime after which time runs at 1×.
    pub lockstep_timeout: Duration,
    /// After an offboard-loss hold, land after this long, s.
    pub loss_land_s: f64,
    /// Wall time after which the endpoint gives up, whatever happens.
    pub wall_limit: Duration,
    /// Faults to inject.
    pub faults: Faults,
    /// Where to write the episode record (JSON, atomically).
    pub result: Option<PathBuf>,
    /// Print one JSON line per finished step on stdout (for the orchestrator).
    pub progress: bool,
    /// ArduPilot flavour: the RC throttle stick, µs (SITL's default 1000: LOITER sinks).
    pub rc_throttle_us: f32,
    /// Simulated seconds from boot until the EKF has a position estimate (arming is refused
    /// before), s.
    pub position_after_s: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speed_parses_and_refuses_nonsense() {
        assert_eq!("max".parse::<Speed>(), Ok(Speed::Lockstep));
        assert_eq!("4".parse::<Speed>(), Ok(Speed::Factor(4.0)));
        assert_eq!("1x".parse::<Speed>(), Ok(Speed::Factor(1.0)));
        assert!("0".parse::<Speed>().is_err());
        assert!("fast".parse::<Speed>().is_err());
        assert!("nan".parse::<Speed>().is_err());
    }
}
