//! How fragile a teacher's flight is to a student's typical error: flies the
//! reactive expert (look-ahead LOOKAHEAD m, 0 = off) on Seen routes with a share
//! P of its moves replaced by `98 49 49` (5 m forward, level: what a cloned
//! student answers with when unsure), seeded; prints SR and collisions.
//! `cargo run -p aerodpo-trainer --example lapse -- LOOKAHEAD P [ROUTES]`
use aerodpo_sim::{metrics, Catalog, EndReason, Episode, Lapses, ReactiveExpert, Split};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let lookahead: f32 = a.get(1).expect("LOOKAHEAD").parse()?;
    let p: f64 = a.get(2).expect("P").parse()?;
    let n: u32 = a.get(3).map(|s| s.parse()).transpose()?.unwrap_or(100);
    let cat = Catalog::new();
    let mut expert = ReactiveExpert::with_lookahead(lookahead).map_err(anyhow::Error::msg)?;
    let mut pilot = Lapses::new(&mut expert, p, Lapses::CRUISE, 7).map_err(anyhow::Error::msg)?;
    let (mut ok, mut crash) = (0, 0);
    for i in 0..n {
        let route = cat.route(Split::Seen, i)?;
        let mut ep = Episode::new(cat.world(route.map), route);
        let r = metrics::fly_episode(&mut ep, &mut pilot)?;
        ok += r.success as u32;
        crash += (r.end == Some(EndReason::Collision)) as u32;
    }
    println!(
        "lookahead {lookahead} m, lapses {p}: SR {ok}/{n}, collisions {crash}/{n} ({} moves replaced)",
        pilot.replaced
    );
    Ok(())
}
