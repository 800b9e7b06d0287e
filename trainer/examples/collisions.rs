//! What a model does when it crashes: flies it on test routes and prints, for
//! every episode that ends in a collision, the last decision (the model's and the
//! reactive teacher's at that state), whether the teacher's move there would
//! have been free, the hint, altitude, distance and what was hit; then counts
//! the crashing moves by kind (forward, climb, descend, turn in place), and the
//! model's move kind against the teacher's at every step. LOOKAHEAD and
//! OVERHEAD (m, 0 = off, the default) make the teacher the one a model's data
//! was labelled by (`demos --lookahead --overhead-landing`).
//! `cargo run -p aerodpo-trainer --example collisions -- MODEL_DIR [ROUTES] [SPLIT] [LOOKAHEAD] [OVERHEAD]`
use aerodpo_sim::{Catalog, EndReason, Episode, Pilot, ReactiveExpert, Split, Status};
use std::collections::BTreeMap;

fn kind(a: &aerodpo_core::Action) -> &'static str {
    if a.forward_m >= 0.5 {
        if a.down_m < -0.5 {
            "forward+climb"
        } else if a.down_m > 0.5 {
            "forward+descend"
        } else {
            "forward"
        }
    } else if a.down_m < -0.5 {
        "climb"
    } else if a.down_m > 0.5 {
        "descend"
    } else {
        "turn/hover"
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).expect("MODEL_DIR"));
    let n: u32 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(30);
    let split: Split = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(Split::Seen);
    let lookahead: f32 = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(0.0);
    let overhead: f32 = args.get(5).map(|s| s.parse()).transpose()?.unwrap_or(0.0);
    let mut teacher = ReactiveExpert::with_lookahead(lookahead)
        .and_then(|e| e.with_overhead_landing(overhead))
        .map_err(anyhow::Error::msg)?;
    let mut pilot = aerodpo_trainer::eval::load_pilot(&dir, 96, 1)?;
    let cat = Catalog::new();
    let mut by_kind = BTreeMap::<(&str, &str), u32>::new();
    // Every step's (model, teacher) move kinds: does the model climb where the teacher does?
    let mut every = BTreeMap::<(&str, &str), u32>::new();
    let (mut crashes, mut teacher_free) = (0u32, 0u32);
    for i in 0..n {
        let route = cat.route(split, i)?;
        let mut ep = Episode::new(cat.world(route.map), route);
        pilot.reset(&ep);
        while !ep.is_done() {
            let d = pilot.decide(&ep)?;
            let t = teacher.decide(&ep)?;
            if !d.is_stop() && !t.is_stop() {
                *every.entry((kind(&d.action()), kind(&t.action()))).or_default() += 1;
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
                crashes += 1;
                teacher_free += free as u32;
                *by_kind.entry((kind(&d.action()), kind(&t.action()))).or_default() += 1;
                println!(
                    "route {i} step {steps} model {} teacher {} (free: {free}) hint {:?} altitude {alt:.1} m distance {dist:.1} m hit {hit:?} ({})",
                    d,
                    t,
                    hint.name(),
                    probe.route().map.family,
                );
                break;
            }
        }
    }
    println!("{crashes} crashes in {n} routes; the teacher's move was free at {teacher_free} of them");
    println!("(model's crashing move, teacher's move there): {by_kind:?}");
    println!("(model's move, teacher's move) at every step where neither stops:");
    for ((m, t), c) in &every {
        println!("  {m:>16} {t:>16} {c}");
    }
    Ok(())
}
