//! Which samples a run trains on: the validation hold-out and the stop balance by hint.

use super::options::*;
use crate::demos::Sample;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Splits samples into (train, validation) by route (see [`SftOptions::val_every_route`]).
pub fn split_samples(mut samples: Vec<Sample>, o: &SftOptions) -> (Vec<Sample>, Vec<Sample>) {
    if o.relabelled_min_target_m > 0.0 {
        let before = samples.len();
        samples.retain(|s| !s.perturbed || s.target_distance_m().is_none_or(|d| d >= o.relabelled_min_target_m));
        tracing::info!(before, after = samples.len(), "relabelled samples near the target left out");
    }
    if let Some(keep) = &o.stop_hints {
        let before = samples.len();
        samples.retain(|s| !s.is_landing() || keep.contains(&s.hint));
        tracing::info!(before, after = samples.len(), "stops with other hints left out");
    }
    let n = o.val_every_route;
    let (mut val, train): (Vec<Sample>, Vec<Sample>) = samples.into_iter().partition(|s| n > 0 && s.route % n == n - 1);
    // Validation on the expert's own states only, a fixed spread-out subset.
    val.retain(|s| !s.perturbed);
    if val.len() > o.val_max && o.val_max > 0 {
        let stride = val.len() as f64 / o.val_max as f64;
        val = (0..o.val_max).map(|i| val[(i as f64 * stride) as usize].clone()).collect();
    }
    let (mut train, val) = if train.is_empty() {
        // Too few routes to hold any out: train on everything.
        (val, Vec::new())
    } else {
        (train, val)
    };
    let relabelled = o.relabelled_land_repeat.unwrap_or(o.land_repeat).max(1);
    if o.land_repeat > 1 || relabelled > 1 {
        let extra: Vec<Sample> = train
            .iter()
            .filter(|s| s.is_landing())
            .flat_map(|s| {
                let k = if s.perturbed { relabelled } else { o.land_repeat.max(1) };
                std::iter::repeat_n(s.clone(), k - 1)
            })
            .collect();
        train.extend(extra);
    }
    if o.climb_repeat > 1 {
        let before = train.len();
        let extra: Vec<Sample> = train
            .iter()
            .filter(|s| is_climb(s))
            .flat_map(|s| std::iter::repeat_n(s.clone(), o.climb_repeat - 1))
            .collect();
        train.extend(extra);
        tracing::info!(before, after = train.len(), "climbing moves repeated");
    }
    if o.balance_hints {
        let before = train.len();
        let factor = balance_stops_by_hint(&mut train);
        tracing::info!(?factor, before, after = train.len(), "moves repeated per direction hint");
    }
    (train, val)
}

/// Repeats the moves (non-stop samples) of every direction hint whose share of
/// stops is above the whole set's, by the whole number of times that brings it
/// down to about that share.
///
/// Stops happen at the target, where the hint points anywhere; moves with a side
/// or rear hint are rare (a few turns at a route's start and after an
/// overshoot). Repeated stops ([`SftOptions::land_repeat`]) then make "to your
/// left rear" mean "land", and a policy stops at its first step. Returns the
/// repeat factor per hint (in [`aerodpo_core::DirectionHint::ALL`] order).
pub fn balance_stops_by_hint(train: &mut Vec<Sample>) -> [usize; 8] {
    let idx = |h| usize::from(crate::demos::hint_index(h));
    let (mut stops, mut moves) = ([0usize; 8], [0usize; 8]);
    for s in train.iter() {
        if s.is_landing() {
            stops[idx(s.hint)] += 1;
        } else {
            moves[idx(s.hint)] += 1;
        }
    }
    let (total_stops, total_moves): (usize, usize) = (stops.iter().sum(), moves.iter().sum());
    let mut factor = [1usize; 8];
    if total_stops == 0 || total_moves == 0 {
        return factor;
    }
    let ratio = total_stops as f64 / total_moves as f64;
    for h in 0..8 {
        if moves[h] > 0 {
            let want = stops[h] as f64 / ratio;
            factor[h] = ((want / moves[h] as f64).round() as usize).max(1);
        }
    }
    let extra: Vec<Sample> = train
        .iter()
        .filter(|s| !s.is_landing() && factor[idx(s.hint)] > 1)
        .flat_map(|s| std::iter::repeat_n(s.clone(), factor[idx(s.hint)] - 1))
        .collect();
    train.extend(extra);
    factor
}

/// Sample indices of step `step`: positions `step·B..(step+1)·B` of the seeded
/// epoch permutations of `n` samples.
pub fn batch_indices(n: usize, batch: usize, seed: u64, step: u64) -> Vec<usize> {
    let mut out = Vec::with_capacity(batch);
    let mut cached: Option<(u64, Vec<usize>)> = None;
    for p in step * batch as u64..(step + 1) * batch as u64 {
        let epoch = p / n as u64;
        if cached.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut perm: Vec<usize> = (0..n).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ epoch);
            perm.shuffle(&mut rng);
            cached = Some((epoch, perm));
        }
        out.push(cached.as_ref().map(|(_, p2)| p2[(p % n as u64) as usize]).unwrap_or(0));
    }
    out
}
