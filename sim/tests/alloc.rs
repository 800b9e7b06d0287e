//! The hot paths allocate nothing once warmed up: stepping (motion, collision,
//! the ring of recent snapshots), rendering into a caller's buffer, and restoring.

use aerodpo_core::{Decision, FrameLayout};
use aerodpo_sim::{Catalog, Episode, Expert, Pilot, Split};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

struct Counting;
static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn counted(f: impl FnOnce()) -> usize {
    ALLOCS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    f();
    COUNTING.store(false, Ordering::SeqCst);
    ALLOCS.load(Ordering::SeqCst)
}

#[test]
fn step_render_and_restore_do_not_allocate() {
    let cat = Catalog::new();
    let r = cat.route(Split::Seen, 5).unwrap();
    let world = cat.world(r.map);
    world.prepare_collision();
    let mut ep = Episode::new(world, r);
    let mut ex = Expert::new();
    ex.reset(&ep);
    let start = ep.snapshot();
    let mut ds: Vec<Decision> = Vec::new();
    while !ep.is_done() && ds.len() < 12 {
        let d = ex.decide(&ep).unwrap();
        ep.step(&d);
        ds.push(d);
    }
    assert!(ds.len() >= 10, "the route is long enough to warm up the ring");
    // Replay: the first steps fill the ring, the rest must not allocate.
    ep.restore(&start).unwrap();
    for d in &ds[..5] {
        ep.step(d);
    }
    let n = counted(|| {
        for d in &ds[5..] {
            ep.step(d);
        }
    });
    assert_eq!(n, 0, "stepping allocated {n} times");

    let l = FrameLayout::mosaic(32, true).unwrap();
    let mut rgb = vec![0u8; l.rgb_len()];
    let mut depth = vec![0f32; l.pixels()];
    // One thread: the test harness's own threads stay out of rayon's pool.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    pool.install(|| ep.render(32, &mut rgb, Some(&mut depth)).unwrap());
    let n = counted(|| pool.install(|| ep.render(32, &mut rgb, Some(&mut depth)).unwrap()));
    assert_eq!(n, 0, "rendering allocated {n} times");

    let mid = ep.snapshot();
    let n = counted(|| ep.restore(&mid).unwrap());
    assert_eq!(n, 0, "restoring allocated {n} times");
}
