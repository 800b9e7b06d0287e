//! What one run of the endpoint records: events, measurements, the final state.

use aerodpo_core::{Ned, Pose};
use aerodpo_sim::EpisodeResult;
use serde::Serialize;

/// One thing that happened, for the record.
#[derive(Debug, Clone, Serialize)]
pub struct Event {
    /// Simulated time, s.
    pub t_s: f64,
    /// Step of the episode.
    pub step: u32,
    /// What.
    pub what: String,
}

/// Quantiles of a sample.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Quantiles {
    /// Samples.
    pub n: usize,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

impl Quantiles {
    /// Quantiles of `v` (any order).
    pub fn of(v: &[f64]) -> Quantiles {
        if v.is_empty() {
            return Quantiles::default();
        }
        let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        if s.is_empty() {
            return Quantiles::default();
        }
        s.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| s[((s.len() - 1) as f64 * p).round() as usize];
        Quantiles {
            n: s.len(),
            mean: s.iter().sum::<f64>() / s.len() as f64,
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            max: s[s.len() - 1],
        }
    }
}

/// Measurements of one run of the endpoint.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SitlStats {
    /// Frames published.
    pub frames_sent: u64,
    /// Frames dropped by fault injection.
    pub frames_dropped: u64,
    /// Setpoints received (accepted frames and masks).
    pub setpoints: u64,
    /// Setpoints ignored (unsupported frame or mask).
    pub setpoints_ignored: u64,
    /// MAVLink messages dropped by fault injection (both ways).
    pub mavlink_dropped: u64,
    /// Announced primitives whose start differed from the vehicle's pose (should be 0).
    pub start_mismatches: u64,
    /// Announced primitives that no decision reproduces exactly (should be 0).
    pub unmatched_primitives: u64,
    /// Wall time per step from announcement to completion (the world's share), ms.
    pub step_world_wall_ms: Quantiles,
    /// Wall time from one step's end to the next (decision + action: runtime + world), ms.
    pub step_wall_ms: Quantiles,
    /// Simulated time per step, s.
    pub step_sim_s: Quantiles,
    /// Setpoint inter-arrival in simulated time minus the nominal period, ms (jitter).
    pub setpoint_jitter_sim_ms: Quantiles,
    /// Setpoint inter-arrival on the wall clock, ms.
    pub setpoint_interval_wall_ms: Quantiles,
    /// Times the lockstep was released (time ran at 1×: the runtime silent, or a frame
    /// unanswered, for `lockstep_timeout` of wall time).
    pub lockstep_releases: u64,
    /// Touchdowns faster than 1 m/s (LOITER with the stick low): `SIM Hit ground`.
    pub hard_touchdowns: u64,
    /// Simulated seconds at the end.
    pub sim_time_s: f64,
    /// Wall seconds of the whole run.
    pub wall_time_s: f64,
}

/// What the endpoint writes at the end.
#[derive(Debug, Clone, Serialize)]
pub struct SitlRecord {
    /// The TravelUAV result of the episode.
    pub result: EpisodeResult,
    /// Poses at the start and after every step.
    pub trajectory: Vec<Pose>,
    /// Mode, arming, failsafe and fault events.
    pub events: Vec<Event>,
    /// Measurements.
    pub stats: SitlStats,
    /// Whether the vehicle ended disarmed, holding or landing, and where.
    pub final_state: FinalState,
    /// Where and when a LAND reached the surface (absent: no landing, or not finished).
    pub touchdown: Option<Touchdown>,
    /// The raw samples behind the quantiles in `stats` (so runs can be pooled).
    pub samples: Samples,
}

/// Raw per-step and per-setpoint samples.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Samples {
    /// See [`SitlStats::step_world_wall_ms`].
    pub step_world_wall_ms: Vec<f64>,
    /// See [`SitlStats::step_wall_ms`].
    pub step_wall_ms: Vec<f64>,
    /// See [`SitlStats::step_sim_s`].
    pub step_sim_s: Vec<f64>,
    /// See [`SitlStats::setpoint_jitter_sim_ms`].
    pub setpoint_jitter_sim_ms: Vec<f64>,
    /// See [`SitlStats::setpoint_interval_wall_ms`].
    pub setpoint_interval_wall_ms: Vec<f64>,
}

/// A LAND that reached the surface.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Touchdown {
    /// Simulated time of the touchdown, s.
    pub t_s: f64,
    /// Simulated seconds from the start of the descent.
    pub descent_s: f64,
    /// Height the descent started from, above the surface, m.
    pub from_agl_m: f32,
    /// Where (NED; `down` = −surface height).
    pub position: Ned,
    /// Height of the surface landed on (0 = open ground, else a roof), m.
    pub surface_m: f32,
}

/// The vehicle at the end.
#[derive(Debug, Clone, Serialize)]
pub struct FinalState {
    /// Armed.
    pub armed: bool,
    /// Mode label.
    pub mode: String,
    /// Pose.
    pub pose: Pose,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_of_a_sample() {
        let q = Quantiles::of(&[3.0, 1.0, 2.0, f64::NAN]);
        assert_eq!((q.n, q.p50, q.max), (3, 2.0, 3.0));
        assert_eq!(Quantiles::of(&[]).n, 0);
    }
}
