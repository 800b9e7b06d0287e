//! The diagnostics that earned their keep, behind `aerodpo-train analyze`:
//!
//! * [`collisions`] — what a pilot does when it crashes: the last decision, the
//!   teacher's decision at that very state (the world restored bit for bit) and
//!   whether the teacher's move would have been free — the question the
//!   flywheel's mining asks of every crash; and the pilot's move kind against
//!   the teacher's at every step.
//! * [`far_stops`] — where a pilot stops farther than the success radius from
//!   the target, and what the teacher does there.
//! * [`hint_stops`] — which direction hints a demonstration set's stops come with.
//!
//! Each works on any [`Pilot`] (a model through the runtime, or a baseline) and
//! returns a report that prints as text or serialises as JSON.

use crate::demos;
use aerodpo_core::{Action, DirectionHint, SUCCESS_RADIUS_M};
use aerodpo_sim::{Catalog, EndReason, Episode, Pilot, ReactiveExpert, Split, Status};
use anyhow::{Context, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

/// The kind of a move, as the diagnostics count them.
pub fn move_kind(a: &Action) -> &'static str {
    match (a.forward_m >= 0.5, a.down_m < -0.5, a.down_m > 0.5) {
        (true, true, _) => "forward+climb",
        (true, _, true) => "forward+descend",
        (true, _, _) => "forward",
        (false, true, _) => "climb",
        (false, _, true) => "descend",
        _ => "turn/hover",
    }
}

/// One crash.
#[derive(Debug, Clone, Serialize)]
pub struct Crash {
    /// Route index in the split.
    pub route: u32,
    /// Steps flown when it ended.
    pub steps: u32,
    /// The pilot's last decision.
    pub pilot: String,
    /// The teacher's decision at the state before the crash.
    pub teacher: String,
    /// Whether the teacher's move from that state is collision-free.
    pub teacher_free: bool,
    /// The hint there.
    pub hint: String,
    /// Height above the origin, m.
    pub altitude_m: f32,
    /// Distance to the target, m.
    pub distance_m: f32,
    /// What was hit.
    pub hit: String,
    /// The map family.
    pub family: String,
}

/// What [`collisions`] found.
#[derive(Debug, Clone, Serialize)]
pub struct CollisionReport {
    /// Routes flown.
    pub routes: u32,
    /// Episodes that ended in a collision, in route order.
    pub crashes: Vec<Crash>,
    /// `(pilot's crashing move kind → teacher's move kind there)` counts.
    pub crash_moves: BTreeMap<String, u32>,
    /// `(pilot's move kind → teacher's move kind)` at every step where neither stops.
    pub every_step: BTreeMap<String, u32>,
}

impl CollisionReport {
    /// Crashes where the teacher's move would have been free.
    pub fn teacher_free(&self) -> usize {
        self.crashes.iter().filter(|c| c.teacher_free).count()
    }

    /// The report as text.
    pub fn text(&self) -> String {
        let mut s = String::new();
        for c in &self.crashes {
            s.push_str(&format!(
                "route {} step {} pilot {} teacher {} (free: {}) hint {} altitude {:.1} m distance {:.1} m hit {} ({})\n",
                c.route, c.steps, c.pilot, c.teacher, c.teacher_free, c.hint, c.altitude_m, c.distance_m, c.hit, c.family
            ));
        }
        s.push_str(&format!(
            "{} crashes in {} routes; the teacher's move was free at {} of them\n",
            self.crashes.len(),
            self.routes,
            self.teacher_free()
        ));
        s.push_str("pilot's crashing move -> teacher's move there:\n");
        for (k, n) in &self.crash_moves {
            s.push_str(&format!("  {k:>34} {n}\n"));
        }
        s.push_str("pilot's move -> teacher's move at every step where neither stops:\n");
        for (k, n) in &self.every_step {
            s.push_str(&format!("  {k:>34} {n}\n"));
        }
        s
    }
}

fn pair(a: &Action, b: &Action) -> String {
    format!("{} -> {}", move_kind(a), move_kind(b))
}

/// Flies `pilot` on `routes` of `split`, with `teacher` asked at every step.
pub fn collisions(
    pilot: &mut dyn Pilot,
    teacher: &mut ReactiveExpert,
    split: Split,
    routes: Range<u32>,
) -> Result<CollisionReport> {
    let cat = Catalog::new();
    let mut r = CollisionReport {
        routes: routes.len() as u32,
        crashes: Vec::new(),
        crash_moves: BTreeMap::new(),
        every_step: BTreeMap::new(),
    };
    for i in routes {
        let route = cat.route(split, i).with_context(|| format!("route {i} of {split}"))?;
        let mut ep = Episode::new(cat.world(route.map), route);
        pilot.reset(&ep);
        teacher.reset(&ep);
        while !ep.is_done() {
            let d = pilot.decide(&ep)?;
            let t = teacher.decide(&ep)?;
            if !d.is_stop() && !t.is_stop() {
                *r.every_step.entry(pair(&d.action(), &t.action())).or_default() += 1;
            }
            let snap = ep.snapshot();
            ep.step(&d);
            if let Status::Ended(EndReason::Collision) = ep.status() {
                let hit = ep.contact_kind();
                let steps = ep.steps();
                let mut probe = ep;
                probe.restore(&snap)?;
                let (hint, alt, dist) = (probe.hint(), -probe.pose().position.down, probe.distance_to_target());
                let t = teacher.decide(&probe)?;
                probe.step(&t);
                let free = !matches!(probe.status(), Status::Ended(EndReason::Collision));
                *r.crash_moves.entry(pair(&d.action(), &t.action())).or_default() += 1;
                r.crashes.push(Crash {
                    route: i,
                    steps,
                    pilot: d.to_string(),
                    teacher: t.to_string(),
                    teacher_free: free,
                    hint: hint.name().to_string(),
                    altitude_m: alt,
                    distance_m: dist,
                    hit: hit.map(|k| format!("{k:?}").to_lowercase()).unwrap_or_else(|| "?".into()),
                    family: probe.route().map.family.to_string(),
                });
                break;
            }
        }
    }
    Ok(r)
}

/// One stop far from the target.
#[derive(Debug, Clone, Serialize)]
pub struct FarStop {
    /// Route index.
    pub route: u32,
    /// Step.
    pub step: u32,
    /// The pilot's decision.
    pub pilot: String,
    /// The teacher's decision there.
    pub teacher: String,
    /// The hint there.
    pub hint: String,
    /// Distance to the target, m.
    pub distance_m: f32,
    /// Height above the origin, m.
    pub altitude_m: f32,
}

/// What [`far_stops`] found.
#[derive(Debug, Clone, Serialize)]
pub struct StopReport {
    /// Routes flown.
    pub routes: u32,
    /// Stops asked for farther than the success radius from the target.
    pub far_stops: Vec<FarStop>,
    /// The teacher's decision at those stops, counted.
    pub teacher_there: BTreeMap<String, u32>,
}

impl StopReport {
    /// The report as text.
    pub fn text(&self) -> String {
        let mut s = String::new();
        for f in &self.far_stops {
            s.push_str(&format!(
                "route {} step {} pilot {:?} teacher {} hint {} distance {:.1} m altitude {:.1} m\n",
                f.route, f.step, f.pilot, f.teacher, f.hint, f.distance_m, f.altitude_m
            ));
        }
        s.push_str(&format!(
            "{} stops farther than {SUCCESS_RADIUS_M} m from the target in {} routes; the teacher there: {:?}\n",
            self.far_stops.len(),
            self.routes,
            self.teacher_there
        ));
        s
    }
}

/// Flies `pilot` on `routes` of `split` and records every stop it asks for
/// farther than the success radius from the target (under the world's contact
/// rules such a stop ends the episode, so there is at most one per route).
pub fn far_stops(
    pilot: &mut dyn Pilot,
    teacher: &mut ReactiveExpert,
    split: Split,
    routes: Range<u32>,
) -> Result<StopReport> {
    let cat = Catalog::new();
    let mut r = StopReport { routes: routes.len() as u32, far_stops: Vec::new(), teacher_there: BTreeMap::new() };
    for i in routes {
        let route = cat.route(split, i).with_context(|| format!("route {i} of {split}"))?;
        let mut ep = Episode::new(cat.world(route.map), route);
        pilot.reset(&ep);
        teacher.reset(&ep);
        while !ep.is_done() {
            let d = pilot.decide(&ep)?;
            if d.is_stop() && ep.distance_to_target() > SUCCESS_RADIUS_M {
                let t = teacher.decide(&ep)?;
                *r.teacher_there.entry(t.to_string()).or_default() += 1;
                r.far_stops.push(FarStop {
                    route: i,
                    step: ep.steps(),
                    pilot: d.to_string(),
                    teacher: t.to_string(),
                    hint: ep.hint().name().to_string(),
                    distance_m: ep.distance_to_target(),
                    altitude_m: -ep.pose().position.down,
                });
            }
            ep.step(&d);
        }
    }
    Ok(r)
}

/// Per hint: the expert's own stops, relabelled stops, the expert's moves and relabelled moves.
#[derive(Debug, Clone, Serialize)]
pub struct HintCounts {
    /// The hint.
    pub hint: String,
    /// The expert's own stops.
    pub expert_stops: usize,
    /// Relabelled stops (learner, near-target, perturbed and start states).
    pub relabelled_stops: usize,
    /// The expert's moves.
    pub expert_moves: usize,
    /// Relabelled moves.
    pub relabelled_moves: usize,
}

/// What [`hint_stops`] found in one demonstration directory.
#[derive(Debug, Clone, Serialize)]
pub struct HintReport {
    /// Samples read.
    pub samples: usize,
    /// One row per direction hint.
    pub hints: Vec<HintCounts>,
}

impl HintReport {
    /// The report as text.
    pub fn text(&self) -> String {
        let mut s = format!(
            "{} samples\n  {:15} {:>12} {:>16} {:>12} {:>16}\n",
            self.samples, "hint", "expert stops", "relabelled stops", "expert moves", "relabelled moves"
        );
        for h in &self.hints {
            s.push_str(&format!(
                "  {:15} {:>12} {:>16} {:>12} {:>16}\n",
                h.hint, h.expert_stops, h.relabelled_stops, h.expert_moves, h.relabelled_moves
            ));
        }
        s
    }
}

/// Which direction hints the stops of a demonstration directory come with. A
/// hint rare among the moves but common among the stops predicts a landing by
/// itself (see `sft --stop-hints` and `--balance-hints`).
pub fn hint_stops(dir: &Path) -> Result<HintReport> {
    let samples = demos::read_dir(dir).with_context(|| format!("reading the demonstrations {}", dir.display()))?;
    let mut n = [[0usize; 4]; DirectionHint::ALL.len()];
    for s in &samples {
        let i = usize::from(demos::hint_index(s.hint));
        n[i][usize::from(!s.is_landing()) * 2 + usize::from(s.perturbed)] += 1;
    }
    let hints = DirectionHint::ALL
        .iter()
        .zip(n)
        .map(|(h, c)| HintCounts {
            hint: h.name().to_string(),
            expert_stops: c[0],
            relabelled_stops: c[1],
            expert_moves: c[2],
            relabelled_moves: c[3],
        })
        .collect();
    Ok(HintReport { samples: samples.len(), hints })
}
