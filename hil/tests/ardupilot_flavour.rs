//! The HIL world's ArduPilot flavour against the bridge, in process: the behaviours a real
//! ArduCopter showed that the world used to lack — LOITER's stick-driven descent, arming
//! refused until a position estimate, an EKF origin that cannot be replaced — and the
//! bridge's `hold`, which must not depend on the sticks.

use aerodpo_bridge::{Bridge, BridgeConfig, FlightMode, GeoPoint, HoldHow, OriginOutcome};
use aerodpo_hil::{run_sitl, Drive, Faults, Flavour, SitlConfig, SitlRecord, Speed};
use aerodpo_sim::Split;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").and_then(|s| s.local_addr()).map(|a| a.port()).expect("a free port")
}

struct World {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<SitlRecord>>,
}

impl World {
    /// The world's ArduPilot endpoint on Seen route 0 at 5× real time, sending to `port`.
    fn start(port: u16, tag: &str, position_after_s: f64) -> World {
        let cfg = SitlConfig {
            split: Split::Seen,
            route: 0,
            peer: format!("127.0.0.1:{port}"),
            flavour: Flavour::Ardupilot,
            speed: Speed::Factor(5.0),
            drive: Drive::Tracker,
            view_size: 32,
            depth: false,
            camera_service: format!("aerodpo/test/ardupilot-{tag}-{}", std::process::id()),
            camera_hz: 2.0,
            lockstep_timeout: Duration::from_secs(5),
            loss_land_s: 3.0,
            wall_limit: Duration::from_secs(60),
            faults: Faults::new(0.0, None, 0.0, 1),
            result: None,
            progress: false,
            rc_throttle_us: 1000.0,
            position_after_s,
        };
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::spawn(move || run_sitl(&cfg, &s).expect("the world's endpoint"));
        World { stop, thread: Some(thread) }
    }

    fn finish(mut self) -> SitlRecord {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().expect("running").join().expect("the endpoint thread")
    }
}

impl Drop for World {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn connect(port: u16) -> Bridge {
    let mut c = BridgeConfig::new(format!("udpin:127.0.0.1:{port}").parse().unwrap());
    c.connect_timeout_s = 10.0;
    Bridge::connect(c).expect("connect to the world")
}

#[test]
fn loiter_with_the_stick_low_sinks_into_the_ground_and_hold_does_not() {
    let port = free_udp_port();
    let world = World::start(port, "loiter", 0.0);
    let bridge = connect(port);
    bridge.engage().expect("GUIDED");
    bridge.arm().expect("arm");
    let h0 = bridge.wait_state(Duration::from_secs(5), |s| s.height_m().is_some()).unwrap().height_m().unwrap();
    assert!(h0 > 2.0, "the route starts airborne: {h0} m");
    // What the old `hold` did: LOITER, with SITL's throttle at 1000 us.
    bridge.set_mode(FlightMode::Loiter).expect("LOITER");
    let hit = bridge.wait_state(Duration::from_secs(10), |s| {
        s.status_texts.iter().any(|t| t.text.starts_with("SIM Hit ground"))
            || s.height_m().is_some_and(|h| h < 0.5) && !s.armed
    });
    assert!(hit.is_some(), "LOITER did not sink: {:?}", bridge.state());
    drop(bridge);
    let rec = world.finish();
    assert_eq!(rec.stats.hard_touchdowns, 1, "{:?}", rec.events);
    assert!(rec.events.iter().any(|e| e.what.contains("SIM Hit ground at 2.50 m/s")), "{:?}", rec.events);

    // The bridge's hold: GUIDED and a position target; the height stays.
    let port = free_udp_port();
    let world = World::start(port, "hold", 0.0);
    let bridge = connect(port);
    bridge.engage().expect("GUIDED");
    bridge.arm().expect("arm");
    let h0 = bridge.wait_state(Duration::from_secs(5), |s| s.height_m().is_some()).unwrap().height_m().unwrap();
    assert_eq!(bridge.hold().expect("hold"), HoldHow::PositionTarget);
    std::thread::sleep(Duration::from_secs(2));
    let s = bridge.state();
    assert_eq!(s.mode_label.as_deref(), Some("GUIDED"));
    assert!((s.height_m().unwrap() - h0).abs() < 0.05, "{h0} -> {:?}", s.height_m());
    drop(bridge);
    let rec = world.finish();
    assert_eq!(rec.stats.hard_touchdowns, 0, "{:?}", rec.events);
}

#[test]
fn arming_waits_for_a_position_estimate_and_the_origin_is_the_worlds() {
    let port = free_udp_port();
    // No position estimate for 10 simulated seconds (2 s of wall time at 5x).
    let world = World::start(port, "ready", 10.0);
    let bridge = connect(port);
    let e = bridge.arm().unwrap_err().to_string();
    assert!(e.contains("Arm: Need Position Estimate"), "{e}");
    let r = bridge.wait_ready(Duration::from_secs(30), |_| {}).expect("ready after the estimate");
    assert_eq!(r.prearm_ok, Some(true));
    assert_eq!(r.position_ok, Some(true));
    assert!(bridge.state().fc_time_boot_ms.is_some_and(|ms| ms >= 10_000 + 10_000), "ready too early");
    // The world's origin cannot be replaced: ours is reported unused.
    let ours = GeoPoint { lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0 };
    match bridge.set_ekf_origin(ours).expect("no error") {
        OriginOutcome::KeptAutopilot { current, .. } => assert!((current.lat_deg + 35.3632621).abs() < 1e-6),
        o => panic!("{o:?}"),
    }
    bridge.engage().expect("GUIDED");
    bridge.arm().expect("arm after the estimate");
    drop(bridge);
    world.finish();
}
