//! Rollback: snapshot/restore makes the future bit-identical after arbitrary action
//! sequences (proptest), the ring keeps the last steps, and an externally driven
//! vehicle (setpoints per sub-step, as the HIL does) equals in-process stepping.

use aerodpo_core::{ActionBins, Decision, FrameLayout};
use aerodpo_sim::{Catalog, Episode, PrimitiveTracker, Split, StepOutcome};
use proptest::prelude::*;
use std::sync::{Arc, OnceLock};

fn catalog() -> &'static Catalog {
    static C: OnceLock<Catalog> = OnceLock::new();
    C.get_or_init(Catalog::new)
}

fn episode(split: Split, route: u32) -> Episode {
    let r = catalog().route(split, route).unwrap();
    Episode::new(catalog().world(r.map), r)
}

fn obs_hash(ep: &Episode) -> u64 {
    let l = FrameLayout::mosaic(24, true).unwrap();
    let mut rgb = vec![0u8; l.rgb_len()];
    let mut depth = vec![0f32; l.pixels()];
    ep.render(24, &mut rgb, Some(&mut depth)).unwrap();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in rgb.iter().copied().chain(depth.iter().flat_map(|d| d.to_le_bytes())) {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    h
}

fn decision() -> impl Strategy<Value = Decision> {
    (0u8..=98, 30u8..=68, 0u8..=98, prop::bool::weighted(0.03))
        .prop_map(|(f, d, y, land)| Decision { bins: ActionBins::new(f, d, y).unwrap(), land })
}

fn run(ep: &mut Episode, ds: &[Decision]) -> Vec<(StepOutcome, u64)> {
    ds.iter().map(|d| (ep.step(d), obs_hash(ep))).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn restore_makes_the_future_identical(
        route in 0u32..6,
        prefix in prop::collection::vec(decision(), 0..8),
        suffix in prop::collection::vec(decision(), 1..8),
        detour in prop::collection::vec(decision(), 1..6),
    ) {
        let mut ep = episode(Split::Seen, route);
        for d in &prefix { ep.step(d); }
        let snap = ep.snapshot();
        let first = run(&mut ep, &suffix);
        let result_first = ep.result();
        // Wander off elsewhere, then come back.
        ep.restore(&snap).unwrap();
        run(&mut ep, &detour);
        ep.restore(&snap).unwrap();
        prop_assert_eq!(ep.snapshot(), snap.clone());
        let second = run(&mut ep, &suffix);
        prop_assert_eq!(first, second);
        prop_assert_eq!(result_first, ep.result());
    }
}

#[test]
fn ring_keeps_recent_steps_for_k_1_and_2() {
    let mut ep = episode(Split::UnseenMap, 3);
    let mut expert = aerodpo_sim::Expert::new();
    aerodpo_sim::Pilot::reset(&mut expert, &ep);
    let mut ds = Vec::new();
    let mut snaps = vec![ep.snapshot()];
    for _ in 0..5 {
        let d = aerodpo_sim::Pilot::decide(&mut expert, &ep).unwrap();
        ep.step(&d);
        ds.push(d);
        snaps.push(ep.snapshot());
    }
    assert!(!ep.is_done());
    let n = ds.len();
    for k in 0..3 {
        let r = ep.recent(k).expect("at least 3 kept");
        assert_eq!(r.snapshot, snaps[n - 1 - k]);
        assert_eq!(r.decision, ds[n - 1 - k]);
    }
    // Rewind K = 2 and re-fly: identical; restoring drops the newer ring entries.
    let back = ep.recent(2).unwrap().clone();
    ep.restore(&back.snapshot).unwrap();
    assert!(ep.recent(0).is_none_or(|r| r.snapshot.step() < back.snapshot.step()));
    ep.step(&back.decision);
    assert_eq!(ep.snapshot().step(), snaps[n - 2].step());
    let a = ep.snapshot();
    assert_eq!(a, snaps[n - 2], "re-flying the same decision reproduces the state");
}

#[test]
fn external_setpoint_driving_equals_in_process_steps() {
    let ds: Vec<Decision> =
        ["98 49 52", "00 49 80", "98 40 49", "70 55 45", "98 49 49 LAND"].iter().map(|s| s.parse().unwrap()).collect();
    let mut a = episode(Split::Seen, 4);
    let mut b = episode(Split::Seen, 4);
    for d in &ds {
        let oa = a.step(d);
        // The HIL path: begin, stream the tracker's setpoints one sub-step at a time, end.
        if let Some(prim) = b.begin_action(d).unwrap() {
            let mut tr = PrimitiveTracker::new(prim);
            let mut n = 0u32;
            while !tr.done() && (n as f32) * b.params().dt_s < b.params().max_action_time_s && !b.is_done() {
                let sp = tr.setpoint(b.vehicle());
                b.substep(&sp).unwrap();
                n += 1;
            }
        }
        let ob = b.end_action().unwrap();
        assert_eq!(oa, ob);
        assert_eq!(a.snapshot(), b.snapshot());
    }
    assert_eq!(a.result(), b.result());
    assert!(a.is_done());
    // Misuse is an error, not a panic.
    assert!(b.begin_action(&ds[0]).is_err());
    let mut c = episode(Split::Seen, 4);
    assert!(c.end_action().is_err());
    assert!(c.substep(&aerodpo_sim::Setpoint::HOLD).is_err());
    // A snapshot of another route is refused.
    let other = episode(Split::Seen, 5).snapshot();
    assert!(c.restore(&other).is_err());
}

#[test]
fn rendering_does_not_depend_on_thread_count() {
    let ep = episode(Split::UnseenObject, 7);
    let l = FrameLayout::mosaic(64, true).unwrap();
    let render = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let mut rgb = vec![0u8; l.rgb_len()];
        let mut depth = vec![0f32; l.pixels()];
        pool.install(|| ep.render(64, &mut rgb, Some(&mut depth)).unwrap());
        (rgb, depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>())
    };
    let one = render(1);
    assert_eq!(one, render(2));
    assert_eq!(one, render(3));
    // And depth-less rendering writes the same colours.
    let mut rgb = vec![0u8; l.rgb_len()];
    ep.render(64, &mut rgb, None).unwrap();
    assert_eq!(rgb, one.0);
    let _ = Arc::clone(ep.world());
}

#[test]
fn snapshots_survive_serialization() {
    let mut ep = episode(Split::Train, 17);
    let ds: Vec<Decision> = ["98 49 52", "40 45 49", "00 49 70"].iter().map(|s| s.parse().unwrap()).collect();
    ep.step(&ds[0]);
    let snap = ep.snapshot();
    let json = serde_json::to_string(&snap).unwrap();
    let back: aerodpo_sim::Snapshot = serde_json::from_str(&json).unwrap();
    assert_eq!(back, snap);
    let a = run(&mut ep, &ds[1..]);
    ep.restore(&back).unwrap();
    assert_eq!(run(&mut ep, &ds[1..]), a);
}

#[test]
fn following_an_outside_pose_stream_equals_integrating_it() {
    // The poses a real autopilot would report (here: the world's own integration, sub-step
    // by sub-step) drive a second episode through `follow`: the same path, steps, contact
    // and result — collisions included.
    let ds: Vec<Decision> = ["98 49 52", "98 49 49", "98 49 60", "98 49 49", "98 49 49", "98 49 49", "98 49 49"]
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
    for route in [4, 11] {
        let mut a = episode(Split::Seen, route);
        let mut b = episode(Split::Seen, route);
        for d in &ds {
            if a.is_done() {
                break;
            }
            let pa = a.begin_action(d).unwrap();
            let pb = b.begin_action(d).unwrap();
            assert_eq!(pa, pb);
            if let Some(prim) = pa {
                let mut tr = PrimitiveTracker::new(prim);
                let mut n = 0u32;
                while !tr.done() && (n as f32) * a.params().dt_s < a.params().max_action_time_s && !a.is_done() {
                    let sp = tr.setpoint(a.vehicle());
                    let ca = a.substep(&sp).unwrap();
                    // What the autopilot reports after the sub-step: where the integration
                    // would have gone (the collision point is found again by the sweep).
                    let cb = b.follow(a.vehicle().pose(), a.vehicle().velocity()).unwrap();
                    assert_eq!(ca.map(|c| c.kind), cb.map(|c| c.kind), "route {route}");
                    n += 1;
                }
            }
            assert_eq!(a.end_action().unwrap().status, b.end_action().unwrap().status);
        }
        let (ra, rb) = (a.result(), b.result());
        assert_eq!(ra.steps, rb.steps);
        assert_eq!(ra.end, rb.end);
        assert!((ra.path_length_m - rb.path_length_m).abs() < 1e-3, "{ra:?} {rb:?}");
    }
    // Misuse is an error, not a panic.
    let mut c = episode(Split::Seen, 4);
    assert!(c.follow(c.pose(), aerodpo_core::Ned::ZERO).is_err());
}
