//! Small-sample checks of the expert and the greedy baseline (the full-split
//! figures come from `aerodpo-sim fly`), and of expert decisions from perturbed
//! states.

use aerodpo_core::{Action, Axis, Decision, Ned};
use aerodpo_sim::pilot::EXPERT_LAND_RADIUS_M;
use aerodpo_sim::{
    evaluate, Catalog, EndReason, Episode, Expert, GreedyDirection, OracleStop, Pilot, ReactiveExpert, Split,
    REACTIVE_APPROACH_RANGE_M,
};

#[test]
fn expert_flies_every_test_split_without_collision() {
    let cat = Catalog::new();
    for split in Split::TEST {
        let mut expert = Expert::new();
        let (report, results) = evaluate(&cat, split, 8, &mut expert, |_, _| {}).unwrap();
        assert_eq!(report.episodes, 8);
        assert_eq!(report.cr, 0.0, "{split}: {results:?}");
        assert!(report.sr >= 0.875, "{split}: {report:?}");
        assert!(report.easy.episodes > 0 && report.hard.episodes > 0);
    }
}

#[test]
fn greedy_direction_crashes_on_unseen_map() {
    let cat = Catalog::new();
    let (report, _) = evaluate(&cat, Split::UnseenMap, 12, &mut GreedyDirection, |_, _| {}).unwrap();
    assert!(report.cr >= 0.3, "{report:?}");
}

#[test]
fn expert_recovers_from_perturbed_states() {
    let cat = Catalog::new();
    let route = cat.route(Split::Seen, 11).unwrap();
    let world = cat.world(route.map);
    let mut ep = Episode::new(world.clone(), route.clone());
    let mut expert = Expert::new();
    expert.reset(&ep);
    for _ in 0..4 {
        let d = expert.decide(&ep).unwrap();
        ep.step(&d);
    }
    // Knock the vehicle sideways and turn it around: the expert replans from there.
    ep.perturb(Ned::new(3.0, -4.0, -2.0), 2.0).unwrap();
    let replans = expert.replans();
    let first = expert.decide(&ep).unwrap();
    assert!(expert.replans() > replans, "a perturbed state triggers a replan");
    ep.step(&first);
    while !ep.is_done() {
        let d = expert.decide(&ep).unwrap();
        ep.step(&d);
    }
    assert_eq!(ep.result().end, Some(EndReason::Success), "{:?}", ep.result());
    // Perturbing into a building is refused.
    let mut ep2 = Episode::new(world.clone(), route.clone());
    let b = world.primitives().iter().find(|p| p.kind == aerodpo_sim::geometry::Kind::Building).unwrap();
    let bb = b.shape.aabb();
    let inside = Ned::new((bb.min.x + bb.max.x) / 2.0, (bb.min.y + bb.max.y) / 2.0, -bb.max.z / 2.0);
    assert!(ep2.perturb(inside - ep2.pose().position, 0.0).is_err());
    // Its decisions are valid codec values.
    let d: Decision = expert.decide(&ep).unwrap();
    for a in Axis::ALL {
        assert!(d.bins.get(a) <= 98);
    }
}

#[test]
fn parallel_evaluation_equals_sequential() {
    let cat = Catalog::new();
    let (a, ra) = evaluate(&cat, Split::Seen, 6, &mut GreedyDirection, |_, _| {}).unwrap();
    let (b, rb) = aerodpo_sim::evaluate_parallel(&cat, Split::Seen, 6, || GreedyDirection, |_, _| {}).unwrap();
    assert_eq!(ra, rb);
    assert_eq!(a, b);
}

/// Asks to stop at once, everywhere.
struct Lander;

impl Pilot for Lander {
    fn name(&self) -> &str {
        "lander"
    }
    fn decide(&mut self, _: &Episode) -> anyhow::Result<Decision> {
        Ok(aerodpo_sim::LAND)
    }
}

#[test]
fn the_oracle_stop_lands_close_and_nowhere_else() {
    let cat = Catalog::new();
    // Greedy-direction's own stop is the oracle's: wrapped, it flies exactly as alone.
    let (alone, ra) = evaluate(&cat, Split::Seen, 6, &mut GreedyDirection, |_, _| {}).unwrap();
    let mut greedy = GreedyDirection;
    let mut wrapped = OracleStop::new(&mut greedy, OracleStop::RADIUS_M).unwrap();
    assert_eq!(wrapped.name(), "greedy-direction+oracle-stop");
    let (with, rw) = evaluate(&cat, Split::Seen, 6, &mut wrapped, |_, _| {}).unwrap();
    assert_eq!((ra, alone.sr), (rw, with.sr));
    assert_eq!(wrapped.suppressed, 0);
    assert_eq!(wrapped.taken as f64, alone.sr * 6.0, "one stop taken per success");
    // A pilot that only ever stops: alone it stops where it starts; with the
    // oracle every stop far from the target is a hover, and none succeeds.
    let (lone, _) = evaluate(&cat, Split::Seen, 4, &mut Lander, |_, _| {}).unwrap();
    assert_eq!(lone.sr, 0.0);
    assert_eq!(lone.ncf_breakdown.stopped_far, 1.0, "{lone:?}");
    let mut lander = Lander;
    let mut o = OracleStop::new(&mut lander, OracleStop::RADIUS_M).unwrap();
    let (r, _) = evaluate(&cat, Split::Seen, 4, &mut o, |_, _| {}).unwrap();
    assert_eq!((r.sr, r.ncf_breakdown.stopped_far), (0.0, 0.0), "{r:?}");
    assert!(o.suppressed >= 4 && o.taken == 0);
    // The expert lands at 8 m; the oracle takes the stop at 19.5 m, so never later.
    let (e, _) = evaluate(&cat, Split::Seen, 4, &mut Expert::new(), |_, _| {}).unwrap();
    let mut expert = Expert::new();
    let mut o = OracleStop::new(&mut expert, OracleStop::RADIUS_M).unwrap();
    let (eo, _) = evaluate(&cat, Split::Seen, 4, &mut o, |_, _| {}).unwrap();
    assert!(eo.sr >= e.sr && o.suppressed == 0, "{eo:?} against {e:?}");
    for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
        assert!(OracleStop::new(&mut GreedyDirection, bad).is_err(), "{bad}");
    }
}

#[test]
fn the_reactive_expert_flies_without_collision_and_turns_by_the_hint_alone() {
    let cat = Catalog::new();
    let mut turns = 0;
    for split in Split::TEST {
        let mut flown = Vec::new();
        for i in 0..8 {
            let route = cat.route(split, i).unwrap();
            let mut ep = Episode::new(cat.world(route.map), route.clone());
            let mut pilot = ReactiveExpert::new();
            while !ep.is_done() {
                let d = pilot.decide(&ep).unwrap();
                assert_eq!(pilot.decide(&ep).unwrap(), d, "a function of the state");
                let p = ep.pose().position;
                let goal = route.reference_end();
                let dh = ((goal.north - p.north).powi(2) + (goal.east - p.east).powi(2)).sqrt();
                let turn = ReactiveExpert::hint_turn(ep.hint());
                if turn != 0.0 && dh > 3.0 && ep.distance_to_target() > EXPERT_LAND_RADIUS_M {
                    let want = Action { forward_m: 0.0, down_m: 0.0, yaw_rad: turn };
                    assert_eq!(d, Decision::from_action(&want, false).unwrap(), "{split} {i}: {:?}", ep.hint());
                    turns += 1;
                } else if !d.is_stop() {
                    assert!(d.action().yaw_rad.abs() < 0.25 || d.action().forward_m == 0.0, "{d:?}");
                }
                ep.step(&d);
            }
            flown.push(ep.result());
        }
        let r = aerodpo_sim::metrics::EvalReport::from_results(split, &flown);
        assert_eq!(r.cr, 0.0, "{split}: {flown:?}");
        assert!(r.sr >= 0.875, "{split}: {r:?}");
    }
    assert!(turns > 20, "the hint turns were exercised ({turns})");
    // From a knocked-about state it still gets there: it has no plan to lose.
    let route = cat.route(Split::Seen, 11).unwrap();
    let mut ep = Episode::new(cat.world(route.map), route);
    for _ in 0..4 {
        let d = ReactiveExpert::new().decide(&ep).unwrap();
        ep.step(&d);
    }
    ep.perturb(Ned::new(3.0, -4.0, -2.0), 2.0).unwrap();
    let r = aerodpo_sim::metrics::fly_episode(&mut ep, &mut ReactiveExpert::new()).unwrap();
    assert_eq!(r.end, Some(EndReason::Success), "{r:?}");
}

#[test]
fn the_reactive_experts_look_ahead_leaves_a_late_student_room() {
    let cat = Catalog::new();
    let crashes = |lookahead: f32, lapse: f64| {
        let mut expert = ReactiveExpert::with_lookahead(lookahead).unwrap();
        let mut pilot = aerodpo_sim::Lapses::new(&mut expert, lapse, aerodpo_sim::Lapses::CRUISE, 7).unwrap();
        let (report, _) = evaluate(&cat, Split::Seen, 60, &mut pilot, |_, _| {}).unwrap();
        (report, pilot.replaced)
    };
    // Without lapses the look-ahead flies as cleanly as the plain expert.
    let (clean, replaced) = crashes(15.0, 0.0);
    assert_eq!(replaced, 0);
    assert_eq!(clean.cr, 0.0, "{clean:?}");
    assert!(clean.sr >= 0.95, "{clean:?}");
    // One move in five replaced by a blind 5 m cruise: the plain expert, which
    // avoids only once the next 5 m are blocked, crashes through far more often.
    let (plain, r0) = crashes(0.0, 0.2);
    let (ahead, r1) = crashes(15.0, 0.2);
    assert!(r0 > 100 && r1 > 100, "lapses drawn: {r0}, {r1}");
    assert!(plain.cr >= 0.2, "lapses hurt the plain expert: {plain:?}");
    assert!(ahead.cr <= 0.7 * plain.cr, "look-ahead {ahead:?} vs plain {plain:?}");
}

#[test]
fn bad_look_aheads_and_lapse_probabilities_are_refused() {
    for bad in [-1.0, f32::NAN, f32::INFINITY] {
        let e = ReactiveExpert::with_lookahead(bad).unwrap_err();
        assert!(e.contains("look-ahead"), "{e}");
    }
    assert_eq!(ReactiveExpert::with_lookahead(12.0).unwrap().lookahead_m(), 12.0);
    assert_eq!(ReactiveExpert::default().lookahead_m(), 0.0);
    let mut expert = ReactiveExpert::new();
    let e = aerodpo_sim::Lapses::new(&mut expert, 1.5, aerodpo_sim::Lapses::CRUISE, 0).err().unwrap();
    assert!(e.contains("0..=1"), "{e}");
    assert!(aerodpo_sim::Lapses::new(&mut expert, 0.1, aerodpo_sim::LAND, 0).is_err());
}

/// Counts a pilot's forward moves that climb at least 1 m.
struct ClimbCounter<P> {
    inner: P,
    climbs: u32,
}

impl<P: Pilot> Pilot for ClimbCounter<P> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        let d = self.inner.decide(ep)?;
        let a = d.action();
        self.climbs += (!d.is_stop() && a.forward_m >= 0.5 && a.down_m <= -1.0) as u32;
        Ok(d)
    }
}

#[test]
fn a_wide_look_ahead_avoids_what_stands_beside_the_path_and_still_flies_cleanly() {
    let cat = Catalog::new();
    let fly = |width: f32| {
        let expert = ReactiveExpert::with_lookahead(15.0).unwrap().with_lookahead_width(width).unwrap();
        assert_eq!(expert.lookahead_width_m(), width);
        let mut pilot = ClimbCounter { inner: expert, climbs: 0 };
        let (report, _) = evaluate(&cat, Split::Seen, 40, &mut pilot, |_, _| {}).unwrap();
        (report, pilot.climbs)
    };
    let (line, line_climbs) = fly(0.0);
    let (wide, wide_climbs) = fly(5.0);
    assert_eq!(wide.cr, 0.0, "{wide:?}");
    assert!(wide.sr >= 0.95, "{wide:?}");
    // Facades beside the path now count: it climbs while flying on more often.
    assert!(wide_climbs > line_climbs, "climbing moves: wide {wide_climbs}, line {line_climbs}; {line:?}");
    // The corridor needs a look-ahead to act on, and bad widths are refused by name.
    assert!(!ReactiveExpert::new().with_lookahead_width(2.0).unwrap().is_plain());
    for bad in [-0.5, f32::NAN, f32::INFINITY, aerodpo_sim::MAX_LOOKAHEAD_WIDTH_M + 1.0] {
        let e = ReactiveExpert::new().with_lookahead_width(bad).unwrap_err();
        assert!(e.contains("look-ahead half-width"), "{e}");
    }
}

#[test]
fn the_overhead_landing_stops_over_the_target() {
    let cat = Catalog::new();
    let mut landed = 0;
    for i in 0..12 {
        let route = cat.route(Split::Seen, i).unwrap();
        let mut ep = Episode::new(cat.world(route.map), route.clone());
        let mut pilot = ReactiveExpert::with_lookahead(15.0).unwrap().with_overhead_landing(3.0).unwrap();
        while !ep.is_done() {
            let d = pilot.decide(&ep).unwrap();
            let horizontal = (route.target - ep.pose().position).horizontal_norm();
            if d.is_stop() {
                assert!(horizontal <= 3.0 && ep.distance_to_target() <= EXPERT_LAND_RADIUS_M, "route {i}");
                landed += 1;
            }
            // The plain expert would land wherever it first comes within 8 m.
            if ep.distance_to_target() <= EXPERT_LAND_RADIUS_M && horizontal > 3.0 {
                assert!(!d.is_stop());
                assert!(ReactiveExpert::new().decide(&ep).unwrap().is_stop());
            }
            ep.step(&d);
        }
        assert_ne!(ep.result().end, Some(EndReason::Collision), "route {i}");
    }
    assert!(landed >= 11, "{landed} of 12 routes landed");
    let e = ReactiveExpert::new().with_overhead_landing(f32::NAN).unwrap_err();
    assert!(e.contains("overhead"), "{e}");
    assert_eq!(ReactiveExpert::new().with_overhead_landing(3.0).unwrap().overhead_landing_m(), 3.0);
}

#[test]
fn a_wider_landing_radius_stops_farther_out_and_still_inside_the_success_radius() {
    let cat = Catalog::new();
    let expert = ReactiveExpert::with_lookahead(15.0).unwrap().with_land_radius(14.0).unwrap();
    assert_eq!(expert.land_radius_m(), 14.0);
    assert_eq!(ReactiveExpert::new().land_radius_m(), EXPERT_LAND_RADIUS_M);
    assert!(!ReactiveExpert::new().with_land_radius(14.0).unwrap().is_plain());
    assert!(ReactiveExpert::new().with_land_radius(EXPERT_LAND_RADIUS_M).unwrap().is_plain());
    let (mut landed, mut beyond_default) = (0, 0);
    for i in 0..12 {
        let route = cat.route(Split::Seen, i).unwrap();
        let mut ep = Episode::new(cat.world(route.map), route);
        let mut pilot = expert;
        while !ep.is_done() {
            let d = pilot.decide(&ep).unwrap();
            let dist = ep.distance_to_target();
            if d.is_stop() {
                assert!(dist <= 14.0, "route {i}: stopped {dist} m away");
                landed += 1;
                beyond_default += usize::from(dist > EXPERT_LAND_RADIUS_M);
            } else {
                assert!(dist > 14.0, "route {i}: flew on {dist} m away");
            }
            ep.step(&d);
        }
        assert_ne!(ep.result().end, Some(EndReason::Collision), "route {i}");
    }
    assert!(landed >= 11, "{landed} of 12 routes landed");
    // It lands where the radius is first crossed: farther out than the default's 8 m.
    assert!(beyond_default >= landed - 1, "{beyond_default} of {landed} stops beyond 8 m");
    for bad in [0.0, -1.0, f32::NAN, aerodpo_core::SUCCESS_RADIUS_M, 50.0] {
        let e = ReactiveExpert::new().with_land_radius(bad).unwrap_err();
        assert!(e.contains("landing radius"), "{e}");
    }
}

#[test]
fn an_approach_range_beyond_the_map_arrives_at_the_goals_height() {
    let cat = Catalog::new();
    // The height error above the goal where the expert first comes within the
    // default approach range of it, summed over routes, and the routes landed.
    let fly = |expert: ReactiveExpert| {
        let (mut error, mut entered, mut landed) = (0.0f32, 0, 0);
        for i in 0..12 {
            let route = cat.route(Split::Seen, i).unwrap();
            let goal = route.reference_end();
            let mut ep = Episode::new(cat.world(route.map), route.clone());
            let mut pilot = expert;
            pilot.reset(&ep);
            let mut first = None;
            while !ep.is_done() {
                let pos = ep.pose().position;
                if first.is_none() && (goal - pos).horizontal_norm() < REACTIVE_APPROACH_RANGE_M {
                    first = Some((goal.down - pos.down).abs());
                }
                let d = pilot.decide(&ep).unwrap();
                ep.step(&d);
            }
            let end = ep.result().end;
            assert_ne!(end, Some(EndReason::Collision), "route {i}");
            landed += usize::from(end == Some(EndReason::Success));
            if let Some(e) = first {
                error += e;
                entered += 1;
            }
        }
        (error / entered.max(1) as f32, landed)
    };
    let (plain, plain_landed) = fly(ReactiveExpert::new());
    let (always, always_landed) = fly(ReactiveExpert::new().with_approach_range(1000.0).unwrap());
    assert!(plain_landed >= 11 && always_landed >= 11, "landed {plain_landed}, {always_landed} of 12");
    assert!(always < 0.5 * plain, "height error entering the approach: {always} m against {plain} m");
    for bad in [0.0, -5.0, f32::NAN, f32::INFINITY] {
        let e = ReactiveExpert::new().with_approach_range(bad).unwrap_err();
        assert!(e.contains("approach range"), "{e}");
    }
    assert_eq!(ReactiveExpert::default().approach_range_m(), REACTIVE_APPROACH_RANGE_M);
}

#[test]
fn the_cruise_altitude_is_reached_before_the_approach_and_left_within_it() {
    let cat = Catalog::new();
    let cruise = 40.0f32;
    // Over routes that start low and far: the highest altitude reached beyond
    // the approach range, and the routes landed, with and without a cruise.
    let fly = |expert: ReactiveExpert| {
        let (mut highest, mut landed, mut routes) = (Vec::new(), 0, 0);
        for i in 0..30 {
            let route = cat.route(Split::Seen, i).unwrap();
            let far = (route.target - route.start.position).horizontal_norm() > 150.0;
            if !far || -route.start.position.down > 25.0 {
                continue;
            }
            routes += 1;
            let mut ep = Episode::new(cat.world(route.map), route.clone());
            let mut pilot = expert;
            pilot.reset(&ep);
            let mut top = 0.0f32;
            while !ep.is_done() {
                let pos = ep.pose().position;
                if (route.reference_end() - pos).horizontal_norm() >= REACTIVE_APPROACH_RANGE_M {
                    top = top.max(-pos.down);
                }
                let d = pilot.decide(&ep).unwrap();
                ep.step(&d);
            }
            let end = ep.result().end;
            assert_ne!(end, Some(EndReason::Collision), "route {i}");
            landed += usize::from(end == Some(EndReason::Success));
            highest.push(top);
        }
        (highest, landed, routes)
    };
    let expert = ReactiveExpert::with_lookahead(15.0).unwrap().with_cruise_altitude(cruise).unwrap();
    assert_eq!(expert.cruise_altitude_m(), cruise);
    assert!(!expert.is_plain());
    let (cruised, landed, routes) = fly(expert);
    let (level, level_landed, _) = fly(ReactiveExpert::with_lookahead(15.0).unwrap());
    assert!(routes >= 5, "only {routes} long, low routes among the first 30");
    assert!(landed + 1 >= routes && level_landed + 1 >= routes, "landed {landed} and {level_landed} of {routes}");
    // It climbs to the cruise altitude (to within one 5 m step) on every route,
    // where the level expert mostly keeps its start altitude.
    assert!(cruised.iter().all(|&h| h >= cruise - 5.0), "highest altitudes with a cruise: {cruised:?}");
    let above = level.iter().filter(|&&h| h >= cruise - 5.0).count();
    assert!(2 * above < routes, "the level expert reached {cruise} m on {above} of {routes} routes: {level:?}");
    for bad in [-1.0, f32::NAN, f32::INFINITY, 500.0] {
        let e = ReactiveExpert::new().with_cruise_altitude(bad).unwrap_err();
        assert!(e.contains("cruise altitude"), "{e}");
    }
    assert_eq!(ReactiveExpert::default().cruise_altitude_m(), 0.0);
}
