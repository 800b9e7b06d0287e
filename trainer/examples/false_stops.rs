//! Where a model stops far from the target: flies it on test routes and prints,
//! for every stop asked for farther than the success radius (20 m) from the target, the model's text,
//! the reactive teacher's decision there, the hint and the distance.
//! `cargo run -p aerodpo-trainer --example false_stops -- MODEL_DIR [ROUTES]`
use aerodpo_sim::{Catalog, Episode, Pilot, ReactiveExpert, Split};
use std::collections::BTreeMap;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).expect("MODEL_DIR"));
    let n: u32 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(30);
    let mut pilot = aerodpo_trainer::eval::load_pilot(&dir, 96, 1)?;
    let cat = Catalog::new();
    let mut by_teacher = BTreeMap::<String, u32>::new();
    for i in 0..n {
        let route = cat.route(Split::Seen, i)?;
        let mut ep = Episode::new(cat.world(route.map), route);
        pilot.reset(&ep);
        while !ep.is_done() {
            let d = pilot.decide(&ep)?;
            if d.is_stop() && ep.distance_to_target() > aerodpo_core::SUCCESS_RADIUS_M {
                let t = ReactiveExpert::new().decide(&ep)?;
                println!(
                    "route {i} step {} model {:?} teacher {} hint {:?} distance {:.1} m altitude {:.1} m",
                    ep.steps(),
                    d.to_string(),
                    t,
                    ep.hint(),
                    ep.distance_to_target(),
                    -ep.pose().position.down
                );
                *by_teacher.entry(t.to_string()).or_default() += 1;
            }
            ep.step(&d);
        }
    }
    println!("teacher's decision at the far stops: {by_teacher:?}");
    Ok(())
}
