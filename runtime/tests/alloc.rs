//! The fast path allocates no frame-sized buffer per decision on the Rust side:
//! frames are handed to llama.cpp straight from the caller's (or shared-memory)
//! bytes. Counted with a global allocator that records the largest single
//! allocation made on the deciding thread while armed.

mod common;

use aerodpo_core::UserTurn;
use aerodpo_runtime::bench::synthetic_observations;
use aerodpo_runtime::llama::{DecodeMode, LlamaConfig, LlamaPolicy};
use aerodpo_runtime::policy::{Observation, Policy};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static LARGEST: AtomicUsize = AtomicUsize::new(0);
static COUNT: AtomicUsize = AtomicUsize::new(0);
thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if ARMED.try_with(|a| a.get()).unwrap_or(false) {
            LARGEST.fetch_max(l.size(), Ordering::Relaxed);
            COUNT.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        if ARMED.try_with(|a| a.get()).unwrap_or(false) {
            LARGEST.fetch_max(new, Ordering::Relaxed);
            COUNT.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(p, l, new) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn fast_path_allocates_no_frame_sized_buffer() {
    let cfg =
        LlamaConfig { n_threads: Some(1), n_threads_batch: Some(1), mode: DecodeMode::Fast, ..LlamaConfig::default() };
    let mut p = LlamaPolicy::load(&common::fixture_dir(), &cfg).unwrap();
    let obs = synthetic_observations(1, 6, 96);
    let frame_bytes = obs[0].rgb.len();
    for (i, o) in obs.iter().enumerate() {
        let turn = UserTurn::new(o.hint, o.description).unwrap();
        let ob = Observation::new(&o.rgb, o.width, o.height, &turn).unwrap();
        // The first decision fills the KV prefix and checks the tokenizer split.
        if i >= 2 {
            LARGEST.store(0, Ordering::Relaxed);
            COUNT.store(0, Ordering::Relaxed);
            ARMED.with(|a| a.set(true));
        }
        p.decide(&ob).unwrap();
        ARMED.with(|a| a.set(false));
        if i >= 2 {
            let largest = LARGEST.load(Ordering::Relaxed);
            let count = COUNT.load(Ordering::Relaxed);
            eprintln!("decision {i}: {count} allocations, largest {largest} bytes");
            assert!(
                largest < 4096 && largest < frame_bytes / 8,
                "decision {i}: a {largest}-byte allocation (frame: {frame_bytes} bytes)"
            );
            assert!(count < 32, "decision {i}: {count} allocations");
        }
    }
}
