//! TravelUAV metrics over a split and the evaluation loop any [`Pilot`] can use.
//!
//! Per episode (see [`EpisodeResult`]): success = stopped within 20 m of the target;
//! OSR = came within 20 m at some step; NE = final distance to the end of the
//! reference path; SPL = `S · L / max(P, L)` with `L = reference − 20 m`; CR =
//! ended by a collision; NCF = every other failure (timeout, stuck, a stop too far
//! away, leaving the map). Rates are fractions in 0..1 and `sr + cr + ncf = 1`.

use crate::episode::{EndReason, Episode, EpisodeResult};
use crate::pilot::Pilot;
use crate::routes::{Catalog, Difficulty, RouteError, Split};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Aggregate rates of a set of episodes.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Rates {
    /// Episodes aggregated.
    pub episodes: usize,
    /// Mean navigation error, m.
    pub ne: f64,
    /// Success rate.
    pub sr: f64,
    /// Oracle success rate.
    pub osr: f64,
    /// Success weighted by path length.
    pub spl: f64,
    /// Collision rate.
    pub cr: f64,
    /// Non-collision failure rate.
    pub ncf: f64,
}

impl Rates {
    /// Aggregates episode results (all zero for none).
    pub fn of<'a>(results: impl IntoIterator<Item = &'a EpisodeResult>) -> Rates {
        let mut r = Rates::default();
        for e in results {
            r.episodes += 1;
            r.ne += e.ne_m as f64;
            r.sr += e.success as u8 as f64;
            r.osr += e.oracle_success as u8 as f64;
            r.spl += e.spl as f64;
            let collided = e.end == Some(EndReason::Collision);
            r.cr += collided as u8 as f64;
            r.ncf += (!collided && !e.success) as u8 as f64;
        }
        if r.episodes > 0 {
            let n = r.episodes as f64;
            for v in [&mut r.ne, &mut r.sr, &mut r.osr, &mut r.spl, &mut r.cr, &mut r.ncf] {
                *v /= n;
            }
        }
        r
    }
}

/// Fractions of all episodes per kind of non-collision failure (they sum to `ncf`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct NcfBreakdown {
    /// 200 steps without a stop.
    pub timeout: f64,
    /// No horizontal progress for more than 15 steps.
    pub stuck: f64,
    /// Stopped farther than 20 m from the target.
    pub stopped_far: f64,
    /// Left the map or climbed above the ceiling.
    pub out_of_bounds: f64,
    /// Not ended (an interrupted evaluation).
    pub unfinished: f64,
}

impl NcfBreakdown {
    /// Breaks the non-collision failures of `results` down by end reason.
    pub fn of(results: &[EpisodeResult]) -> NcfBreakdown {
        let mut b = NcfBreakdown::default();
        for e in results {
            match e.end {
                Some(EndReason::Timeout) => b.timeout += 1.0,
                Some(EndReason::Stuck) => b.stuck += 1.0,
                Some(EndReason::StoppedFar) => b.stopped_far += 1.0,
                Some(EndReason::OutOfBounds) => b.out_of_bounds += 1.0,
                None => b.unfinished += 1.0,
                Some(EndReason::Success | EndReason::Collision) => {}
            }
        }
        if !results.is_empty() {
            let n = results.len() as f64;
            for v in [&mut b.timeout, &mut b.stuck, &mut b.stopped_far, &mut b.out_of_bounds, &mut b.unfinished] {
                *v /= n;
            }
        }
        b
    }
}

fn collision_breakdown(results: &[EpisodeResult]) -> BTreeMap<String, f64> {
    let mut counts: BTreeMap<String, u32> = BTreeMap::new();
    for r in results {
        if r.end == Some(EndReason::Collision) {
            *counts.entry(r.contact.map_or("unknown", |c| c.name()).to_string()).or_insert(0) += 1;
        }
    }
    counts.into_iter().map(|(k, n)| (k, n as f64 / results.len() as f64)).collect()
}

/// The report of one evaluation: the shape `aerodpo-sim fly --json` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Split evaluated.
    pub split: Split,
    /// Episodes flown.
    pub episodes: usize,
    /// Mean navigation error, m.
    pub ne: f64,
    /// Success rate.
    pub sr: f64,
    /// Oracle success rate.
    pub osr: f64,
    /// Success weighted by path length.
    pub spl: f64,
    /// Collision rate.
    pub cr: f64,
    /// Non-collision failure rate.
    pub ncf: f64,
    /// The Easy episodes (reference ≤ 250 m).
    pub easy: Rates,
    /// The Hard episodes (reference > 250 m).
    pub hard: Rates,
    /// NCF by kind.
    pub ncf_breakdown: NcfBreakdown,
    /// Fractions of all episodes ended by hitting each kind of thing (sum = `cr`).
    pub collision_breakdown: BTreeMap<String, f64>,
    /// Mean steps per episode.
    pub mean_steps: f64,
}

impl EvalReport {
    /// The one-line summary the CLIs print: `SR … OSR … SPL … NE … m CR … NCF …`.
    pub fn summary_line(&self) -> String {
        format!(
            "SR {:.3} OSR {:.3} SPL {:.3} NE {:.1} m CR {:.3} NCF {:.3}",
            self.sr, self.osr, self.spl, self.ne, self.cr, self.ncf
        )
    }

    /// Aggregates the results of one split.
    pub fn from_results(split: Split, results: &[EpisodeResult]) -> EvalReport {
        let all = Rates::of(results);
        let steps = if results.is_empty() {
            0.0
        } else {
            results.iter().map(|r| r.steps as f64).sum::<f64>() / results.len() as f64
        };
        EvalReport {
            split,
            episodes: all.episodes,
            ne: all.ne,
            sr: all.sr,
            osr: all.osr,
            spl: all.spl,
            cr: all.cr,
            ncf: all.ncf,
            easy: Rates::of(results.iter().filter(|r| r.difficulty == Difficulty::Easy)),
            hard: Rates::of(results.iter().filter(|r| r.difficulty == Difficulty::Hard)),
            ncf_breakdown: NcfBreakdown::of(results),
            collision_breakdown: collision_breakdown(results),
            mean_steps: steps,
        }
    }
}

/// Why an evaluation stopped.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A route could not be built.
    #[error(transparent)]
    Route(#[from] RouteError),
    /// The pilot failed to decide.
    #[error("pilot {pilot} failed on {split} route {route} at step {step}: {source:#}")]
    Pilot {
        /// Pilot name.
        pilot: String,
        /// Split.
        split: Split,
        /// Route.
        route: u32,
        /// Step.
        step: u32,
        /// The pilot's error.
        source: anyhow::Error,
    },
}

/// Flies one episode to its end with `pilot`.
pub fn fly_episode(ep: &mut Episode, pilot: &mut dyn Pilot) -> Result<EpisodeResult, EvalError> {
    pilot.reset(ep);
    while !ep.is_done() {
        let d = pilot.decide(ep).map_err(|source| EvalError::Pilot {
            pilot: pilot.name().to_string(),
            split: ep.route().split,
            route: ep.route().id,
            step: ep.steps(),
            source,
        })?;
        ep.step(&d);
    }
    Ok(ep.result())
}

/// Evaluates `pilot` on routes `0..episodes` of `split` (sequentially: the pilot
/// may hold a model), calling `after` with each finished episode (plots, logs).
pub fn evaluate(
    catalog: &Catalog,
    split: Split,
    episodes: u32,
    pilot: &mut dyn Pilot,
    mut after: impl FnMut(&Episode, &EpisodeResult),
) -> Result<(EvalReport, Vec<EpisodeResult>), EvalError> {
    let mut results = Vec::with_capacity(episodes as usize);
    for i in 0..episodes.min(split.len()) {
        let route = catalog.route(split, i)?;
        let mut ep = Episode::new(catalog.world(route.map), route);
        let r = fly_episode(&mut ep, pilot)?;
        after(&ep, &r);
        results.push(r);
    }
    Ok((EvalReport::from_results(split, &results), results))
}

/// Like [`evaluate`] but over rayon threads, one pilot per episode from `make`.
/// Results are in route order and identical to the sequential run.
pub fn evaluate_parallel<P: Pilot, F: Fn() -> P + Sync>(
    catalog: &Catalog,
    split: Split,
    episodes: u32,
    make: F,
    after: impl Fn(&Episode, &EpisodeResult) + Sync,
) -> Result<(EvalReport, Vec<EpisodeResult>), EvalError> {
    use rayon::prelude::*;
    let results: Result<Vec<EpisodeResult>, EvalError> = (0..episodes.min(split.len()))
        .into_par_iter()
        .map(|i| {
            let route = catalog.route(split, i)?;
            let mut ep = Episode::new(catalog.world(route.map), route);
            let mut pilot = make();
            let r = fly_episode(&mut ep, &mut pilot)?;
            after(&ep, &r);
            Ok(r)
        })
        .collect();
    let results = results?;
    Ok((EvalReport::from_results(split, &results), results))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::spl;

    fn res(end: EndReason, diff: Difficulty, ne: f32, refl: f32, path: f32, osr: bool) -> EpisodeResult {
        let success = end == EndReason::Success;
        EpisodeResult {
            split: Split::Seen,
            route: 0,
            difficulty: diff,
            end: Some(end),
            steps: 10,
            success,
            oracle_success: osr,
            ne_m: ne,
            final_target_distance_m: ne,
            path_length_m: path,
            reference_length_m: refl,
            spl: spl(success, refl, path),
            contact: (end == EndReason::Collision).then_some(crate::world::ContactKind::Ground),
        }
    }

    #[test]
    fn spl_matches_hand_computation() {
        // L = 120 − 20 = 100; path 125 → 100/125 = 0.8.
        assert!((spl(true, 120.0, 125.0) - 0.8).abs() < 1e-6);
        // A path shorter than L counts as 1.
        assert_eq!(spl(true, 120.0, 90.0), 1.0);
        assert_eq!(spl(false, 120.0, 90.0), 0.0);
        assert_eq!(spl(true, 15.0, 3.0), 1.0);
    }

    #[test]
    fn rates_and_breakdown_match_hand_computation() {
        let rs = vec![
            res(EndReason::Success, Difficulty::Easy, 4.0, 120.0, 125.0, true),
            res(EndReason::Collision, Difficulty::Easy, 50.0, 200.0, 30.0, false),
            res(EndReason::Timeout, Difficulty::Hard, 100.0, 300.0, 400.0, true),
            res(EndReason::StoppedFar, Difficulty::Hard, 30.0, 280.0, 100.0, false),
        ];
        let r = EvalReport::from_results(Split::Seen, &rs);
        assert_eq!(r.episodes, 4);
        assert!((r.ne - 46.0).abs() < 1e-9);
        assert!((r.sr - 0.25).abs() < 1e-9);
        assert!((r.osr - 0.5).abs() < 1e-9);
        assert!((r.spl - 0.2).abs() < 1e-7);
        assert!((r.cr - 0.25).abs() < 1e-9);
        assert!((r.ncf - 0.5).abs() < 1e-9);
        assert!((r.sr + r.cr + r.ncf - 1.0).abs() < 1e-12);
        assert_eq!(r.easy.episodes, 2);
        assert!((r.easy.sr - 0.5).abs() < 1e-9 && (r.easy.cr - 0.5).abs() < 1e-9);
        assert!((r.hard.ncf - 1.0).abs() < 1e-9 && (r.hard.osr - 0.5).abs() < 1e-9);
        assert_eq!(r.collision_breakdown.get("ground"), Some(&0.25));
        assert!((r.ncf_breakdown.timeout - 0.25).abs() < 1e-9 && (r.ncf_breakdown.stopped_far - 0.25).abs() < 1e-9);
        let j = serde_json::to_value(&r).unwrap();
        for k in ["split", "episodes", "ne", "sr", "osr", "spl", "cr", "ncf", "easy", "hard"] {
            assert!(j.get(k).is_some(), "{k}");
        }
        assert_eq!(j["split"], "seen");
        assert_eq!(j["easy"]["episodes"], 2);
    }
}
