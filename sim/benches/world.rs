//! Criterion benches of the world: tiny (2 × 96²) and full (2 × 384²) mosaics,
//! one step of the motion primitive, and snapshot + restore.

use aerodpo_core::{Decision, FrameLayout};
use aerodpo_sim::{Catalog, Episode, Expert, Pilot, Split};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use std::hint::black_box;

fn setup() -> Episode {
    let cat = Catalog::new();
    let r = cat.route(Split::Seen, 0).expect("route");
    let world = cat.world(r.map);
    world.prepare_collision();
    let mut ep = Episode::new(world, r);
    let mut ex = Expert::new();
    ex.reset(&ep);
    for _ in 0..3 {
        let d = ex.decide(&ep).expect("decision");
        ep.step(&d);
    }
    ep
}

fn render(c: &mut Criterion) {
    let ep = setup();
    let mut g = c.benchmark_group("render");
    for size in [96u32, 384] {
        let l = FrameLayout::mosaic(size, true).unwrap();
        let mut rgb = vec![0u8; l.rgb_len()];
        let mut depth = vec![0f32; l.pixels()];
        g.throughput(Throughput::Elements(l.pixels() as u64));
        g.bench_function(format!("mosaic_{size}"), |b| {
            b.iter(|| ep.render(size, black_box(&mut rgb), Some(black_box(&mut depth))).unwrap())
        });
        if size == 96 {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
            g.bench_function("mosaic_96_one_thread", |b| {
                b.iter(|| pool.install(|| ep.render(96, black_box(&mut rgb), Some(black_box(&mut depth))).unwrap()))
            });
        }
    }
    g.finish();
}

fn step(c: &mut Criterion) {
    let mut ep = setup();
    let start = ep.snapshot();
    let ds: Vec<Decision> =
        ["98 49 51", "60 47 49", "98 50 46", "00 49 75"].iter().map(|s| s.parse().unwrap()).collect();
    let mut k = 0usize;
    c.bench_function("step", |b| {
        b.iter(|| {
            if ep.is_done() || ep.steps() > 150 {
                ep.restore(&start).unwrap();
            }
            black_box(ep.step(&ds[k % ds.len()]));
            k += 1;
        })
    });
    ep.restore(&start).unwrap();
    c.bench_function("snapshot_restore", |b| {
        b.iter(|| {
            let s = black_box(ep.snapshot());
            ep.restore(&s).unwrap();
        })
    });
}

criterion_group!(benches, render, step);
criterion_main!(benches);
