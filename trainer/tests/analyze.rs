//! `aerodpo-train analyze`: the diagnostics on baselines of the world (no
//! model needed), deterministic, and their CLI.

use aerodpo_core::{Decision, SUCCESS_RADIUS_M};
use aerodpo_sim::{Episode, GreedyDirection, Pilot, ReactiveExpert, Split};
use aerodpo_trainer::analyze;
use std::process::Command;

/// Asks to land at once, wherever it is.
struct LandNow;

impl Pilot for LandNow {
    fn name(&self) -> &str {
        "land-now"
    }
    fn decide(&mut self, _: &Episode) -> anyhow::Result<Decision> {
        Ok(Decision::parse("00 49 49 LAND")?)
    }
}

#[test]
fn collisions_are_found_probed_from_the_state_before_and_deterministic() {
    let run = || analyze::collisions(&mut GreedyDirection, &mut ReactiveExpert::new(), Split::Seen, 0..12).unwrap();
    let r = run();
    // greedy-direction collides on most Seen routes.
    assert!(r.crashes.len() >= 4, "{}", r.text());
    assert!(r.teacher_free() <= r.crashes.len());
    for c in &r.crashes {
        assert!(c.route < 12 && c.steps >= 1);
        Decision::parse(&c.pilot).unwrap();
        Decision::parse(&c.teacher).unwrap();
        assert!(c.hit != "?", "{c:?}");
    }
    assert_eq!(r.crash_moves.values().sum::<u32>() as usize, r.crashes.len());
    assert!(r.every_step.values().sum::<u32>() > 0);
    assert_eq!(serde_json::to_string(&run()).unwrap(), serde_json::to_string(&r).unwrap());
    assert!(r.text().contains(&format!("{} crashes in 12 routes", r.crashes.len())));
}

#[test]
fn far_stops_are_every_stop_beyond_the_success_radius() {
    let r = analyze::far_stops(&mut LandNow, &mut ReactiveExpert::new(), Split::Seen, 0..5).unwrap();
    assert_eq!(r.far_stops.len(), 5, "{}", r.text());
    assert!(r.far_stops.iter().all(|f| f.distance_m > SUCCESS_RADIUS_M && f.step == 0));
    assert_eq!(r.teacher_there.values().sum::<u32>(), 5);
    // A pilot that stops only near the target has none.
    let g = analyze::far_stops(&mut GreedyDirection, &mut ReactiveExpert::new(), Split::Seen, 0..5).unwrap();
    assert!(g.far_stops.is_empty(), "{}", g.text());
}

#[test]
fn the_cli_prints_json_and_names_bad_inputs() {
    let train = |args: &[&str]| Command::new(env!("CARGO_BIN_EXE_aerodpo-train")).args(args).output().unwrap();
    let out = train(&["analyze", "collisions", "--baseline", "greedy-direction", "--episodes", "3", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["routes"], 3);
    let out = train(&["analyze", "hints", "--data", "/nonexistent/demos"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("/nonexistent/demos"));
    let out = train(&["analyze", "stops", "--baseline", "nope"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("unknown --baseline \"nope\""));
}
