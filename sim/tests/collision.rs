//! Collision on hand-built scenes (a thin pole, an overhang, the ground, grazing a
//! corner) and the other episode-ending rules, each flown through real steps.

use aerodpo_core::{Action, Decision, Ned};
use aerodpo_sim::geometry::{Kind, Primitive, Shape};
use aerodpo_sim::{ContactKind, EndReason, Episode, Split, Status};
use scene::prim;

mod scene;

/// An episode starting at `start` facing north in a scene of `prims`, with no gusts.
fn episode(prims: Vec<Primitive>, start: Ned) -> Episode {
    scene::episode(prims, start, Ned::new(80.0, 0.0, -2.0), Split::Seen)
}

fn fly(ep: &mut Episode, forward: f32, down: f32, steps: usize) {
    let d = Decision::from_action(&Action { forward_m: forward, down_m: down, yaw_rad: 0.0 }, false).unwrap();
    for _ in 0..steps {
        if ep.is_done() {
            break;
        }
        ep.step(&d);
    }
}

#[test]
fn thin_pole_is_hit_head_on_and_missed_beside() {
    // A 5 cm pole 10 m north of the start, 20 m tall.
    let pole = |east: f32| prim(Shape::Cylinder { center: [10.0, east], radius: 0.05, z0: 0.0, z1: 20.0 }, Kind::Pole);
    let mut ep = episode(vec![pole(0.0)], Ned::new(0.0, 0.0, -5.0));
    fly(&mut ep, 5.0, 0.0, 4);
    assert_eq!(ep.status(), Status::Ended(EndReason::Collision));
    assert_eq!(ep.contact().unwrap().kind, ContactKind::Object(Kind::Pole));
    // The body (0.4 m) stops touching the pole's surface: centre 0.45 m short of its axis.
    let n = ep.pose().position.north;
    assert!((n - (10.0 - 0.45)).abs() < 0.02, "stopped at {n}");

    // 0.3 m to the side the 0.4 m body still clips it; 0.5 m to the side it passes.
    let mut ep = episode(vec![pole(0.3)], Ned::new(0.0, 0.0, -5.0));
    fly(&mut ep, 5.0, 0.0, 4);
    assert_eq!(ep.status(), Status::Ended(EndReason::Collision));
    let mut ep = episode(vec![pole(0.5)], Ned::new(0.0, 0.0, -5.0));
    fly(&mut ep, 5.0, 0.0, 4);
    assert_eq!(ep.status(), Status::Running);
    assert!(ep.pose().position.north > 19.9);
}

#[test]
fn overhang_blocks_at_its_height_and_lets_pass_below() {
    // A 1 m thick slab from 9.5 m to 10.5 m above ground, 10..14 m north.
    let slab = prim(Shape::boxed(10.0, -20.0, 9.5, 14.0, 20.0, 10.5), Kind::Overhang);
    let mut ep = episode(vec![slab], Ned::new(0.0, 0.0, -10.0));
    fly(&mut ep, 5.0, 0.0, 4);
    assert_eq!(ep.contact().map(|c| c.kind), Some(ContactKind::Object(Kind::Overhang)));
    // 1.0 m below the slab's underside (body 0.4 m): passes.
    let mut ep = episode(vec![slab], Ned::new(0.0, 0.0, -8.5));
    fly(&mut ep, 5.0, 0.0, 4);
    assert_eq!(ep.status(), Status::Running);
    // Climbing into it from below while moving forward: hit.
    let mut ep = episode(vec![slab], Ned::new(9.0, 0.0, -7.0));
    fly(&mut ep, 3.0, -3.0, 2);
    assert_eq!(ep.status(), Status::Ended(EndReason::Collision));
}

#[test]
fn ground_is_solid() {
    let mut ep = episode(vec![], Ned::new(0.0, 0.0, -3.0));
    fly(&mut ep, 0.0, 5.0, 1);
    assert_eq!(ep.status(), Status::Ended(EndReason::Collision));
    assert_eq!(ep.contact().unwrap().kind, ContactKind::Ground);
    // The body rests on the ground: centre one radius above it.
    assert!((ep.pose().position.altitude() - 0.4).abs() < 0.02, "{}", ep.pose().position.altitude());
    // Descending to 1 m above ground is fine.
    let mut ep = episode(vec![], Ned::new(0.0, 0.0, -3.0));
    fly(&mut ep, 0.0, 2.0, 1);
    assert_eq!(ep.status(), Status::Running);
}

#[test]
fn grazing_a_corner() {
    // A box whose south-west corner edge (vertical) sits at north 10, east `e`.
    let block = |e: f32| prim(Shape::boxed(10.0, e, 0.0, 30.0, e + 20.0, 30.0), Kind::Building);
    // Flying north along east = 0: the box's west face is at east = e.
    // e = 0.35 < 0.4: the body scrapes the corner.
    let mut ep = episode(vec![block(0.35)], Ned::new(0.0, 0.0, -5.0));
    fly(&mut ep, 5.0, 0.0, 4);
    assert_eq!(ep.status(), Status::Ended(EndReason::Collision));
    assert!((ep.pose().position.north - 10.0).abs() < 0.4, "hit at the corner, not later");
    // e = 0.45: 5 cm of air between the body and the wall all along.
    let mut ep = episode(vec![block(0.45)], Ned::new(0.0, 0.0, -5.0));
    fly(&mut ep, 5.0, 0.0, 6);
    assert_eq!(ep.status(), Status::Running);
    assert!(ep.pose().position.north > 29.0);
}

#[test]
fn stuck_timeout_stops_and_bounds_end_episodes() {
    // Turning in place never moves horizontally: the 16th such step is "stuck".
    let mut ep = episode(vec![], Ned::new(0.0, 0.0, -10.0));
    for i in 1..=16 {
        assert_eq!(ep.status(), Status::Running, "step {i}");
        ep.step(&aerodpo_sim::HOVER);
    }
    assert_eq!(ep.status(), Status::Ended(EndReason::Stuck));
    assert_eq!(ep.steps(), 16);
    // 200 small forward steps without a stop: timeout (and nothing after it moves).
    let mut ep = episode(vec![], Ned::new(-60.0, 0.0, -10.0));
    fly(&mut ep, 0.3, 0.0, 250);
    assert_eq!(ep.status(), Status::Ended(EndReason::Timeout));
    assert_eq!(ep.steps(), aerodpo_core::MAX_EPISODE_STEPS);
    // The flown length is 200 quantized moves (0.3 m → bin 5 → 0.255 m each).
    let f =
        Decision::from_action(&Action { forward_m: 0.3, down_m: 0.0, yaw_rad: 0.0 }, false).unwrap().action().forward_m;
    // (Flown, not commanded: braking leaves millimetre wiggles, so allow 1 %.)
    let flown = ep.result().path_length_m;
    assert!(flown >= 200.0 * f - 0.01 && flown <= 200.0 * f * 1.01, "{flown}");
    // A stop within 20 m of the target succeeds; farther away it is a wrong stop.
    let land: Decision = "00 49 49 LAND".parse().unwrap();
    let mut ep = episode(vec![], Ned::new(65.0, 0.0, -10.0));
    ep.step(&land);
    let r = ep.result();
    assert_eq!((r.end, r.success, r.oracle_success), (Some(EndReason::Success), true, true));
    let mut ep = episode(vec![], Ned::new(30.0, 0.0, -10.0));
    ep.step(&land);
    assert_eq!(ep.result().end, Some(EndReason::StoppedFar));
    // Climbing above the ceiling leaves the flight envelope.
    let mut ep = episode(vec![], Ned::new(0.0, 0.0, -110.0));
    fly(&mut ep, 0.0, -5.0, 5);
    assert_eq!(ep.status(), Status::Ended(EndReason::OutOfBounds));
}
