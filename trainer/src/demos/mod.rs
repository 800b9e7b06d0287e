//! Expert demonstrations: (mosaic, prompt, action text) samples recorded from the
//! privileged [`Expert`] flying the world's routes, written as Parquet shards in
//! the Hugging Face `datasets` image convention (column `image` is a struct
//! `{bytes: PNG, path: null}`).
//!
//! **Recovery states.** Behaviour cloning only ever sees the expert's own states,
//! so a learned policy that drifts off them has never seen how to come back. At
//! each expert step, with probability [`DemoOptions::perturb_prob`], the recorder
//! also snapshots the episode, displaces the vehicle by a seeded random offset and
//! yaw ([`Episode::perturb`]), renders that state and labels it with the action a
//! copy of the expert (which replans from anywhere) would take there, then
//! restores the snapshot and carries on with the expert's own action. The labelled
//! perturbed states are marked `perturbed = true`. This is expert relabelling of
//! off-distribution states (a single round of DAgger with a synthetic learner),
//! chosen because it needs no learned policy and costs one render + one plan.
//!
//! **Near-target states** ([`DemoOptions::near_target`]). A route has one stop
//! among ~60 moves, so the stop decision is nearly unsupervised. Per route the
//! recorder can also place the vehicle at seeded random poses around the target
//! (horizontal distance `0..near_target_max_m`, 3–12 m above it, any heading),
//! labelled ` LAND` within [`DemoOptions::land_radius_m`] (3-D) and with the
//! expert's move otherwise: thousands of stops with negatives just outside.
//!
//! **Start headings** ([`DemoOptions::start_headings`]). A route that starts
//! with the target behind looks, to a memoryless policy, like one that has just
//! passed over it: the hint turns to the rear in both, and the expert lands
//! after an overshoot. Per route the recorder can also turn the vehicle at its
//! start position to seeded random headings and label each with the expert's
//! move there (a turn towards the hint): moves, with every hint, in the states
//! where a policy that lands by the rear hint alone would stop at its first step.
//!
//! **Learner flights (DAgger)** ([`Flight::Learner`]). A learned policy flies the
//! route; every state it visits is recorded with the expert's label (same stop
//! rule). When the learner's action would end the episode by a collision, a stop
//! or leaving the map while the expert would do otherwise, that step is undone and
//! the expert's action is flown instead, so the flight goes on and covers the whole
//! route (learner states after its mistakes, not only up to the first one).
//!
//! **Resumable and deterministic.** Routes are cut into fixed shards of
//! [`DemoOptions::shard_routes`] routes; shard `k` holds routes
//! `start + k·R .. start + (k+1)·R` and is a pure function of the seed and those
//! routes (each route draws from its own ChaCha stream). A shard is written to a
//! temporary file and renamed, so after a kill every shard on disk is whole; a
//! rerun skips the shards already present (after checking they read back) and
//! writes the rest — nothing lost, nothing duplicated, and the bytes are the same
//! as an uninterrupted run.
//!
//! The pieces: [`options`] (what a recording is asked to do; the flags of `demos`),
//! [`sample`] (one sample and its privileged scene labels), [`shard`] (the Parquet
//! layout, written and read back), [`error`]; the recording itself is here.

pub mod error;
pub mod options;
pub mod sample;
pub mod shard;

pub use error::DataError;
pub use options::{DemoOptions, Flight, Teacher};
pub use sample::{hint_index, Sample, SceneCells, SCENE_CELL_PX, SCENE_MIN_DEPTH_M};
pub use shard::{read_dir, read_shard, schema, shard_files, shard_name, write_shard, MANIFEST_FILE};

use aerodpo_core::{Decision, Ned};
use aerodpo_sim::{Catalog, EndReason, Episode, Expert, Pilot, ReactiveExpert, Status, LAND};
use error::io;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sample::png_of;
use std::path::Path;

/// The reactive teacher of `opts` (its look-ahead and its width, overhead landing radius,
/// approach range and cruise altitude).
fn reactive_teacher(opts: &DemoOptions) -> Result<ReactiveExpert, String> {
    let e = ReactiveExpert::with_lookahead(opts.lookahead_m).map_err(|e| format!("--lookahead: {e}"))?;
    let e = e.with_lookahead_width(opts.lookahead_width_m).map_err(|e| format!("--lookahead-width: {e}"))?;
    let e = e.with_land_radius(opts.teacher_land_radius_m).map_err(|e| format!("--teacher-land-radius: {e}"))?;
    let e = e.with_overhead_landing(opts.overhead_landing_m).map_err(|e| format!("--overhead-landing: {e}"))?;
    let e = e.with_approach_range(opts.approach_range_m).map_err(|e| format!("--approach-range: {e}"))?;
    e.with_cruise_altitude(opts.cruise_altitude_m).map_err(|e| format!("--cruise-altitude: {e}"))
}

/// A [`Teacher`] as a pilot (cloned for the relabelled states).
#[derive(Debug, Clone)]
enum Labeller {
    Planner(Expert),
    Reactive(ReactiveExpert),
}

impl Labeller {
    /// The teacher of `opts`; a bad look-ahead or overhead landing radius is refused.
    fn new(opts: &DemoOptions) -> Result<Self, DataError> {
        Ok(match opts.teacher {
            Teacher::Planner => Labeller::Planner(Expert::new()),
            Teacher::Reactive => Labeller::Reactive(reactive_teacher(opts).map_err(DataError::Options)?),
        })
    }

    fn pilot(&mut self) -> &mut dyn Pilot {
        match self {
            Labeller::Planner(e) => e,
            Labeller::Reactive(r) => r,
        }
    }
}

/// The target as seen from the episode's vehicle: body-frame forward, right
/// and down offsets, m.
pub fn target_frd(ep: &Episode) -> [f32; 3] {
    let p = ep.pose();
    let d = ep.route().target - p.position;
    let (forward, right) = p.ned_to_body(d.north, d.east);
    [forward, right, d.down]
}

/// The expert's label of a relabelled state: ` LAND` within `land_radius_m`, else
/// what `expert` does there.
fn label(expert: &mut Labeller, ep: &Episode, opts: &DemoOptions) -> anyhow::Result<Decision> {
    if ep.distance_to_target() <= opts.land_radius_m {
        return Ok(LAND);
    }
    expert.pilot().decide(ep)
}

/// Records the samples of one route flown by the expert (see [`record_route_with`]).
pub fn record_route(catalog: &Catalog, opts: &DemoOptions, index: u32) -> Result<Vec<Sample>, DataError> {
    record_route_with(catalog, opts, index, None)
}

/// Records the samples of one route: near-target states, then the flight of
/// [`DemoOptions::flight`] (`learner` must be given for [`Flight::Learner`]).
pub fn record_route_with<'p>(
    catalog: &Catalog,
    opts: &DemoOptions,
    index: u32,
    learner: Option<&mut (dyn Pilot + 'p)>,
) -> Result<Vec<Sample>, DataError> {
    let err = |m: String| DataError::Route { split: opts.split, route: index, message: m };
    let route = catalog.route(opts.split, index).map_err(|e| err(e.to_string()))?;
    let mut ep = Episode::new(catalog.world(route.map), route);
    let mut expert = Labeller::new(opts)?;
    expert.pilot().reset(&ep);
    // One stream per route: shards are independent of each other and of order.
    let route_seed = opts.seed ^ (index as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut rng = ChaCha8Rng::seed_from_u64(route_seed);
    // Near-target poses draw from their own stream: adding them leaves the
    // flight's perturbations (and so its samples) unchanged.
    let mut near_rng = ChaCha8Rng::seed_from_u64(route_seed ^ 0x6E65_6172_7461_7267);
    let v = opts.view_size;
    let mut rgb = vec![0u8; (v * 2 * v * 3) as usize];
    let (mut depth, mut objects) = (vec![0f32; (v * 2 * v) as usize], vec![0u16; (v * 2 * v) as usize]);
    let mut out = Vec::new();
    let mut push = |ep: &Episode, d: &Decision, perturbed: bool, rgb: &mut [u8]| -> Result<(), DataError> {
        let scene = if opts.scene_cells {
            ep.render_labelled(v, rgb, Some(&mut depth), &mut objects).map_err(|e| err(e.to_string()))?;
            Some(SceneCells::pool(v, &depth, &objects).map_err(err)?)
        } else {
            ep.render(v, rgb, None).map_err(|e| err(e.to_string()))?;
            None
        };
        out.push(Sample {
            png: png_of(rgb, v, 2 * v).map_err(err)?,
            hint: ep.hint(),
            description: ep.description().to_string(),
            action: d.to_string(),
            split: opts.split.name().to_string(),
            route: index,
            step: ep.steps(),
            perturbed,
            target_frd_m: Some(target_frd(ep)),
            scene,
        });
        Ok(())
    };
    // Relabelled states beside the flight (near-target, start headings): the
    // vehicle moved from its start by (offset, yaw) and labelled by a fresh
    // teacher, which plans from that pose; then put back. A refused pose
    // records nothing.
    let start = ep.snapshot();
    let mut relabel_moved = |ep: &mut Episode, offset: Ned, yaw: f32, what: &str| -> Result<(), DataError> {
        if ep.perturb(offset, yaw).is_ok() {
            let mut e2 = Labeller::new(opts)?;
            let d = label(&mut e2, ep, opts).map_err(|e| err(format!("expert {what}: {e:#}")))?;
            push(ep, &d, true, &mut rgb)?;
        }
        ep.restore(&start).map_err(|e| err(e.to_string()))
    };
    let target = ep.route().target;
    for _ in 0..opts.near_target {
        let r = near_rng.gen_range(0.0..=opts.near_target_max_m);
        let bearing = near_rng.gen_range(-std::f32::consts::PI..std::f32::consts::PI);
        let above = near_rng.gen_range(3.0..=12.0);
        // Half the poses look roughly at the target (as when arriving), half anywhere.
        let look = if near_rng.gen_bool(0.5) {
            near_rng.gen_range(-0.6..=0.6)
        } else {
            near_rng.gen_range(-std::f32::consts::PI..std::f32::consts::PI)
        };
        let at = Ned {
            north: target.north - r * bearing.cos(),
            east: target.east - r * bearing.sin(),
            down: target.down - above,
        };
        let pose = ep.pose();
        let yaw = aerodpo_core::wrap_angle(bearing + look - pose.yaw_rad);
        relabel_moved(&mut ep, at - pose.position, yaw, "near the target")?;
    }
    // Their own stream too: the flight's samples stay the same.
    let mut start_rng = ChaCha8Rng::seed_from_u64(route_seed ^ 0x7374_6172_7468_6467);
    for _ in 0..opts.start_headings {
        let yaw = start_rng.gen_range(-std::f32::consts::PI..std::f32::consts::PI);
        relabel_moved(&mut ep, Ned::ZERO, yaw, "at the start")?;
    }
    let mut learner = match (opts.flight, learner) {
        (Flight::None, _) => return Ok(out),
        (Flight::Learner, None) => return Err(err("a learner flight needs a learner policy".into())),
        (Flight::Learner, Some(l)) => {
            l.reset(&ep);
            Some(l)
        }
        (Flight::Expert, _) => None,
    };
    while !ep.is_done() {
        let d = if learner.is_none() {
            expert.pilot().decide(&ep).map_err(|e| err(format!("expert: {e:#}")))?
        } else {
            label(&mut expert, &ep, opts).map_err(|e| err(format!("expert on a learner state: {e:#}")))?
        };
        push(&ep, &d, learner.is_some(), &mut rgb)?;
        if !d.land && rng.gen::<f32>() < opts.perturb_prob {
            let off = Ned {
                north: rng.gen_range(-1.0..=1.0) * opts.perturb_xy_m,
                east: rng.gen_range(-1.0..=1.0) * opts.perturb_xy_m,
                down: rng.gen_range(-1.0..=1.0) * opts.perturb_z_m,
            };
            let yaw = rng.gen_range(-1.0..=1.0) * opts.perturb_yaw_rad;
            let snap = ep.snapshot();
            if ep.perturb(off, yaw).is_ok() {
                let mut e2 = expert.clone();
                let d2 = e2.pilot().decide(&ep).map_err(|e| err(format!("expert on a perturbed state: {e:#}")))?;
                push(&ep, &d2, true, &mut rgb)?;
            }
            ep.restore(&snap).map_err(|e| err(e.to_string()))?;
        }
        match learner.as_deref_mut() {
            None => {
                ep.step(&d);
            }
            Some(l) => {
                let dl = l.decide(&ep).map_err(|e| err(format!("learner {}: {e:#}", l.name())))?;
                let snap = ep.snapshot();
                let o = ep.step(&dl);
                let fatal = matches!(
                    o.status,
                    Status::Ended(EndReason::Collision | EndReason::StoppedFar | EndReason::OutOfBounds)
                );
                if fatal && dl != d {
                    ep.restore(&snap).map_err(|e| err(e.to_string()))?;
                    ep.step(&d);
                }
            }
        }
    }
    Ok(out)
}

/// What [`record`] did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordSummary {
    /// Shards in the directory.
    pub shards: u32,
    /// Shards written by this call (the rest existed).
    pub written: u32,
    /// Samples in all shards.
    pub samples: usize,
    /// Of which relabelled states (perturbed, near-target or learner states).
    pub perturbed: usize,
    /// Samples labelled with a stop (` LAND`).
    pub stops: usize,
}

/// Records `opts` into `out`, skipping shards that already exist and read back.
/// `progress(routes_done)` is called after each route.
pub fn record(out: &Path, opts: &DemoOptions, progress: impl FnMut(u32)) -> Result<RecordSummary, DataError> {
    record_with(out, opts, None, progress)
}

/// Like [`record`], with the learner policy of a [`Flight::Learner`] recording.
pub fn record_with<'p>(
    out: &Path,
    opts: &DemoOptions,
    mut learner: Option<&mut (dyn Pilot + 'p)>,
    mut progress: impl FnMut(u32),
) -> Result<RecordSummary, DataError> {
    if opts.flight == Flight::Learner && learner.is_none() {
        return Err(DataError::Options("a learner flight needs a learner policy (--learner DIR)".into()));
    }
    if opts.flight == Flight::None && opts.near_target == 0 && opts.start_headings == 0 {
        return Err(DataError::Options(
            "--flight none records only near-target and start-heading states: give --near-target N or \
             --start-headings N"
                .into(),
        ));
    }
    let finite_non_negative = |x: f32| x.is_finite() && x >= 0.0;
    if !finite_non_negative(opts.land_radius_m) || !finite_non_negative(opts.near_target_max_m) {
        return Err(DataError::Options("--land-radius and --near-target-max must be finite and ≥ 0".into()));
    }
    let reactive = reactive_teacher(opts).map_err(DataError::Options)?;
    if !reactive.is_plain() && opts.teacher != Teacher::Reactive {
        return Err(DataError::Options(
            "--teacher-land-radius, --lookahead, --lookahead-width, --overhead-landing, --approach-range and --cruise-altitude are the reactive teacher's: give them with --teacher reactive"
                .into(),
        ));
    }
    if opts.routes == 0 || opts.shard_routes == 0 {
        return Err(DataError::Options("--routes and --shard-routes must be at least 1".into()));
    }
    if opts.start.saturating_add(opts.routes) > opts.split.len() {
        return Err(DataError::Options(format!(
            "routes {}..{} exceed split {} ({} routes)",
            opts.start,
            opts.start + opts.routes,
            opts.split,
            opts.split.len()
        )));
    }
    if !(0.0..=1.0).contains(&opts.perturb_prob) || opts.view_size == 0 {
        return Err(DataError::Options("--perturb-prob must be in 0..1 and --view-size ≥ 1".into()));
    }
    if opts.scene_cells && !opts.view_size.is_multiple_of(SCENE_CELL_PX) {
        return Err(DataError::Options(format!(
            "--scene-cells needs a --view-size that is a multiple of {SCENE_CELL_PX} px, got {}",
            opts.view_size
        )));
    }
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    // The options file pins a directory to one recording: resuming with other
    // options would mix two datasets.
    let opath = out.join("options.json");
    let otext = serde_json::to_string_pretty(opts).map_err(|e| io(&opath, e))?;
    match std::fs::read_to_string(&opath) {
        Ok(prev) => {
            let prev: DemoOptions = serde_json::from_str(&prev)
                .map_err(|e| DataError::OptionsMismatch { path: opath.clone(), message: e.to_string() })?;
            if &prev != opts {
                return Err(DataError::OptionsMismatch { path: opath, message: format!("{prev:?}") });
            }
        }
        Err(_) => crate::fsutil::write_atomic(&opath, otext.as_bytes()).map_err(|e| io(&opath, e))?,
    }
    let catalog = Catalog::new();
    let n_shards = opts.routes.div_ceil(opts.shard_routes);
    let (mut written, mut samples, mut perturbed, mut stops, mut done) = (0, 0, 0, 0, 0);
    for k in 0..n_shards {
        let path = out.join(shard_name(k));
        let lo = opts.start + k * opts.shard_routes;
        let hi = (lo + opts.shard_routes).min(opts.start + opts.routes);
        let existing = if path.exists() {
            match read_shard(&path) {
                Ok(s) => Some(s),
                Err(e) => {
                    tracing::warn!("rewriting unreadable shard {}: {e}", path.display());
                    None
                }
            }
        } else {
            None
        };
        let shard = match existing {
            Some(s) => s,
            None => {
                let mut s = Vec::new();
                for i in lo..hi {
                    s.extend(record_route_with(&catalog, opts, i, learner.as_deref_mut())?);
                    progress(done + i - lo + 1);
                }
                write_shard(&path, &s)?;
                written += 1;
                s
            }
        };
        done += hi - lo;
        progress(done);
        samples += shard.len();
        perturbed += shard.iter().filter(|s| s.perturbed).count();
        stops += shard.iter().filter(|s| s.is_landing()).count();
    }
    let summary = RecordSummary { shards: n_shards, written, samples, perturbed, stops };
    let mpath = out.join(MANIFEST_FILE);
    let m = serde_json::json!({"options": opts, "shards": n_shards, "samples": samples, "perturbed": perturbed, "stops": stops});
    crate::fsutil::write_atomic(&mpath, m.to_string().as_bytes()).map_err(|e| io(&mpath, e))?;
    Ok(summary)
}
