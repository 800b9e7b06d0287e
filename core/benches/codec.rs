//! Codec micro-benchmarks: parsing model output and writing action text.
use aerodpo_core::{Decision, DirectionHint, UserTurn};
use criterion::{black_box, criterion_group, criterion_main, Criterion};

fn codec(c: &mut Criterion) {
    c.bench_function("core/parse_action", |b| b.iter(|| Decision::parse(black_box("42 17 88 LAND")).unwrap()));
    let d = Decision::parse("42 17 88").unwrap();
    c.bench_function("core/write_action", |b| {
        b.iter(|| {
            let mut buf = [0u8; 13];
            black_box(black_box(&d).write_text(&mut buf))
        })
    });
    c.bench_function("core/hint_and_prompt", |b| {
        let mut s = String::with_capacity(256);
        b.iter(|| {
            s.clear();
            let h = DirectionHint::from_bearing_deg(black_box(37.0)).unwrap();
            UserTurn::new(h, "a red cylindrical water tank on a rooftop").unwrap().write_text(&mut s);
            black_box(s.len())
        })
    });
}

criterion_group!(benches, codec);
criterion_main!(benches);
