//! How fragile a teacher's flight is to a student's typical error: flies the
//! reactive expert (look-ahead LOOKAHEAD m, 0 = off; cruise altitude CRUISE m,
//! 0 = off; overhead landing OVERHEAD m, 0 = off) on Seen routes with a seeded
//! share P of its moves changed the way a cloned student errs, and prints SR
//! and collisions (by map family). MODE `cruise` (the default) replaces the
//! move by `98 49 49`, 5 m forward, level: what a student answers with when
//! unsure (`aerodpo_sim::Lapses`); `level` keeps a forward move but drops its
//! vertical part, as a student that never climbs or descends while it flies on.
//! `cargo run -p aerodpo-trainer --example lapse -- LOOKAHEAD P [ROUTES] [CRUISE] [OVERHEAD] [MODE]`
use aerodpo_core::Decision;
use aerodpo_sim::{metrics, Catalog, EndReason, Episode, Lapses, Pilot, ReactiveExpert, Split};
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;

/// `inner` with a share `p` of its forward moves flown level.
struct Level<'a> {
    inner: &'a mut dyn Pilot,
    p: f64,
    rng: rand_chacha::ChaCha8Rng,
    flattened: u64,
}

impl Pilot for Level<'_> {
    fn name(&self) -> &str {
        "level-lapses"
    }

    fn reset(&mut self, ep: &Episode) {
        self.inner.reset(ep)
    }

    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        let mut d = self.inner.decide(ep)?;
        let a = d.action();
        if !d.is_stop() && a.forward_m >= 0.5 && a.down_m.abs() > 0.5 && self.rng.gen_bool(self.p) {
            d.bins.down = Lapses::CRUISE.bins.down;
            self.flattened += 1;
        }
        Ok(d)
    }
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let lookahead: f32 = a.get(1).expect("LOOKAHEAD").parse()?;
    let p: f64 = a.get(2).expect("P").parse()?;
    let n: u32 = a.get(3).map(|s| s.parse()).transpose()?.unwrap_or(100);
    let cruise: f32 = a.get(4).map(|s| s.parse()).transpose()?.unwrap_or(0.0);
    let overhead: f32 = a.get(5).map(|s| s.parse()).transpose()?.unwrap_or(0.0);
    let mode = a.get(6).map(String::as_str).unwrap_or("cruise");
    let cat = Catalog::new();
    let mut expert = ReactiveExpert::with_lookahead(lookahead)
        .and_then(|e| e.with_overhead_landing(overhead))
        .and_then(|e| e.with_cruise_altitude(cruise))
        .map_err(anyhow::Error::msg)?;
    let (mut lapses, mut level);
    let pilot: &mut dyn Pilot = match mode {
        "cruise" => {
            lapses = Lapses::new(&mut expert, p, Lapses::CRUISE, 7).map_err(anyhow::Error::msg)?;
            &mut lapses
        }
        "level" => {
            anyhow::ensure!((0.0..=1.0).contains(&p), "P must be within 0..=1, got {p}");
            level = Level { inner: &mut expert, p, rng: rand_chacha::ChaCha8Rng::seed_from_u64(7), flattened: 0 };
            &mut level
        }
        other => anyhow::bail!("MODE must be cruise or level, got {other:?}"),
    };
    let (mut ok, mut crash) = (0, 0);
    let mut by_family = BTreeMap::<String, u32>::new();
    for i in 0..n {
        let route = cat.route(Split::Seen, i)?;
        let mut ep = Episode::new(cat.world(route.map), route);
        let r = metrics::fly_episode(&mut ep, pilot)?;
        ok += r.success as u32;
        if r.end == Some(EndReason::Collision) {
            crash += 1;
            *by_family.entry(ep.route().map.family.to_string()).or_default() += 1;
        }
    }
    println!(
        "lookahead {lookahead} m, cruise {cruise} m, overhead {overhead} m, {mode} lapses {p}: SR {ok}/{n}, collisions {crash}/{n} {by_family:?}"
    );
    Ok(())
}
