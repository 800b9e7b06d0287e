//! The setpoint hot path allocates nothing: one stream tick (target → limited setpoint →
//! MAVLink message → signed UDP send) is counted by a global allocator that tallies the
//! allocations of the measuring thread only.

use aerodpo_bridge::dialect as mav;
use aerodpo_bridge::{BodyVelocity, Limits, MotionTarget, StreamConfig, StreamCore};
use aerodpo_core::{Action, MotionPrimitive, Ned, Pose};
use mavlink::{MavConnection, MavHeader};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::Duration;

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // `try_with`: thread-local storage may already be gone while a thread exits.
        let _ = COUNTING.try_with(|c| {
            if c.get() {
                let _ = COUNT.try_with(|n| n.set(n.get() + 1));
            }
        });
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn counted<R>(f: impl FnOnce() -> R) -> (R, u64) {
    COUNT.with(|n| n.set(0));
    COUNTING.with(|c| c.set(true));
    let r = f();
    COUNTING.with(|c| c.set(false));
    (r, COUNT.with(|n| n.get()))
}

#[test]
fn a_stream_tick_and_its_send_allocate_nothing() {
    let rx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut conn = mavlink::connect::<mav::MavMessage>(&format!("udpout:{}", rx.local_addr().unwrap())).unwrap();
    conn.setup_signing(Some(mavlink::SigningConfig::new([3u8; 32], 1, true, false)));
    let header = MavHeader { system_id: 1, component_id: 191, sequence: 0 };
    let cfg = StreamConfig { rate_hz: 50.0, decision_timeout_s: 0.3, realtime_priority: None };
    let start = Pose { position: Ned::new(0.0, 0.0, -5.0), yaw_rad: 0.0 };
    let mut core = StreamCore::new(&cfg, Limits::default(), Duration::from_secs(1), start, Duration::ZERO);
    let prim = MotionPrimitive::new(start, &Action { forward_m: 3.0, down_m: -1.0, yaw_rad: 0.2 });
    let targets = [
        MotionTarget::Primitive(prim),
        MotionTarget::Velocity(BodyVelocity { forward_mps: 1.0, right_mps: 0.2, down_mps: 0.0, yaw_rate_rps: 0.1 }),
        MotionTarget::Hold,
    ];
    // Warm up (first send may set up lazily-created state in the transport).
    let (sp, _) = core.tick(Duration::from_millis(20), Some(start));
    conn.send(&header, &sp.unwrap().to_message(20, 1, 1)).unwrap();

    let mut now = Duration::from_millis(20);
    let mut sent = 0;
    let ((), allocs) = counted(|| {
        for t in targets.iter().cycle().take(30) {
            core.set_target(*t, now, Some(start));
            for _ in 0..20 {
                now += cfg.period();
                let (sp, _) = core.tick(now, Some(start));
                let msg = sp.expect("setpoint").to_message(now.as_millis() as u32, 1, 1);
                if conn.send(&header, &msg).is_ok() {
                    sent += 1;
                }
            }
        }
    });
    assert_eq!(sent, 600);
    assert_eq!(allocs, 0, "the setpoint hot path allocated {allocs} times");
}
