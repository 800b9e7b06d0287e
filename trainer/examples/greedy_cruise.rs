//! A diagnostic baseline: `greedy-direction` (turn to the hint, 5 m forward,
//! descend within 40 m, privileged stop within 19.5 m) that also climbs to
//! CRUISE m while it is farther than the approach range from the target, as
//! the cruising teacher does. How much of a cruising student's SR the altitude
//! alone would give. Prints SR / CR per split over the first ROUTES routes.
//! `cargo run -p aerodpo-trainer --example greedy_cruise -- CRUISE [ROUTES]`
use aerodpo_core::{Action, Decision};
use aerodpo_sim::{metrics, Catalog, EndReason, Episode, GreedyDirection, Pilot, Split, REACTIVE_APPROACH_RANGE_M};

struct Cruise {
    greedy: GreedyDirection,
    altitude_m: f32,
}

impl Pilot for Cruise {
    fn name(&self) -> &str {
        "greedy-direction+cruise"
    }

    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        let d = self.greedy.decide(ep)?;
        let pose = ep.pose();
        let far = (ep.route().target - pose.position).horizontal_norm() >= REACTIVE_APPROACH_RANGE_M;
        let a = d.action();
        let below = self.altitude_m + pose.position.down;
        if d.is_stop() || !far || below <= 0.0 {
            return Ok(d);
        }
        Ok(Decision::from_action(&Action { down_m: -below.min(5.0), ..a }, false)?)
    }
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let altitude_m: f32 = a.get(1).expect("CRUISE").parse()?;
    let n: u32 = a.get(2).map(|s| s.parse()).transpose()?.unwrap_or(300);
    let cat = Catalog::new();
    for split in [Split::Seen, Split::UnseenObject, Split::UnseenMap] {
        let mut pilot = Cruise { greedy: GreedyDirection, altitude_m };
        let (mut ok, mut crash) = (0, 0);
        for i in 0..n.min(split.len()) {
            let route = cat.route(split, i)?;
            let mut ep = Episode::new(cat.world(route.map), route);
            let r = metrics::fly_episode(&mut ep, &mut pilot)?;
            ok += r.success as u32;
            crash += (r.end == Some(EndReason::Collision)) as u32;
        }
        println!("{split}: greedy-direction climbing to {altitude_m} m: SR {ok}/{n}, collisions {crash}/{n}");
    }
    Ok(())
}
