//! Rollback at a crash on a hand-built scene: a cruise into a wall across the route.

use aerodpo_core::apf::DepthCamera;
use aerodpo_core::{ActionBins, Decision, Ned};
use aerodpo_sim::geometry::{Kind, Shape};
use aerodpo_sim::rollback::{rollbacks, Masked, RollbackOptions};
use aerodpo_sim::{EndReason, Episode, Split, Status};
use scene::prim;

mod scene;

/// Facing north at 10 m, a wall across the route `wall_m` ahead, the target 80 m north.
fn episode(wall_m: f32) -> Episode {
    let wall = prim(Shape::boxed(wall_m, -40.0, 0.0, wall_m + 3.0, 40.0, 40.0), Kind::Building);
    scene::episode(vec![wall], Ned::new(0.0, 0.0, -10.0), Ned::new(80.0, 0.0, -10.0), Split::Train)
}

const CRUISE: Decision = Decision { bins: ActionBins { forward: 98, down: 49, yaw: 49 }, land: false };

fn crash(ep: &mut Episode) {
    while !ep.is_done() {
        ep.step(&CRUISE);
    }
    assert_eq!(ep.status(), Status::Ended(EndReason::Collision));
}

#[test]
fn the_states_before_a_crash_are_restored_with_the_pilots_action_and_its_correction() {
    let mut ep = episode(32.0);
    crash(&mut ep);
    let t = ep.steps();
    assert!(t > 5, "crashed at step {t}");
    let opts = RollbackOptions { view_size: 32, ..RollbackOptions::default() };
    let got = rollbacks(&ep, &opts).unwrap();
    assert_eq!(got.len(), 2);
    for (r, k) in got.iter().zip([1u32, 2]) {
        let r = r.as_ref().expect("kept");
        assert_eq!((r.k, r.t), (k, t));
        assert_eq!(r.rejected, CRUISE, "a⁻ is the pilot's own decision there");
        // The wall fills the front view at the crash pose: a front warning, and the
        // filter corrects one of down and yaw, keeping a⁻'s other axes.
        assert_eq!(r.verdict.source, Some(DepthCamera::Front));
        assert!(r.corrected.down != r.corrected.yaw, "{:?}", r.corrected);
        if !r.corrected.forward {
            assert_eq!(r.chosen.bins.forward, CRUISE.bins.forward);
        }
        if !r.corrected.down {
            assert_eq!(r.chosen.bins.down, CRUISE.bins.down);
        }
        if !r.corrected.yaw {
            assert_eq!(r.chosen.bins.yaw, CRUISE.bins.yaw);
        }
        assert_ne!(r.chosen, r.rejected);
        assert!(!r.chosen.is_stop() && !r.apf.is_stop());
        // The restored state is the one before step t − k + 1, bit for bit: flying a⁻
        // from it again ends exactly where the pilot did.
        let mut again = episode(32.0);
        again.restore(&r.state).unwrap();
        assert_eq!(again.steps(), t - k);
        while !again.is_done() {
            again.step(&CRUISE);
        }
        assert_eq!((again.pose(), again.steps()), (ep.pose(), t));
    }
    // Without decoupling a⁺ is the field's action itself.
    let all = RollbackOptions { decoupling: false, ..opts.clone() };
    let r = rollbacks(&ep, &all).unwrap().remove(0).unwrap();
    assert_eq!((r.chosen, r.corrected.label().as_str()), (r.apf, "all"));
}

#[test]
fn the_phase_mask_drops_early_crashes_and_states_near_the_target() {
    let opts = RollbackOptions { view_size: 16, ..RollbackOptions::default() };
    let mut ep = episode(12.0);
    crash(&mut ep);
    let got = rollbacks(&ep, &opts).unwrap();
    assert!(got.iter().all(|r| matches!(r, Err(Masked::EarlyCrash { .. }) | Err(Masked::NotKept { .. }))), "{got:?}");
    let mut ep = episode(32.0);
    crash(&mut ep);
    let near = RollbackOptions { min_target_m: 79.0, ..opts.clone() };
    assert!(rollbacks(&ep, &near).unwrap().iter().all(|r| matches!(r, Err(Masked::NearTarget { .. }))));
    let deep = RollbackOptions { ks: vec![1, 50], ..opts.clone() };
    assert!(matches!(rollbacks(&ep, &deep).unwrap()[1], Err(Masked::NotKept { k: 50 })));
    assert!(rollbacks(&ep, &RollbackOptions { ks: vec![0], ..opts.clone() }).is_err());
    // Not a crash: refused by name.
    let fresh = episode(32.0);
    assert!(rollbacks(&fresh, &opts).unwrap_err().to_string().contains("did not end in a collision"));
}
