//! The bridge against an independent MAVLink implementation: a pymavlink flight-controller
//! emulator that answers like PX4 or ArduPilot and checks every frame we send.

mod common;

use aerodpo_bridge::dialect as mav;
use aerodpo_bridge::{
    ArmError, AutopilotChoice, BodyVelocity, Bridge, BridgeConfig, BridgeEvent, ClockChoice, CommandError,
    ConnectError, EngageError, FlightMode, GeoPoint, MotionTarget, OriginError, StreamConfig, StreamEvent,
    StreamStatus, TakeoffError,
};
use aerodpo_core::{Action, MotionPrimitive};
use common::{event_index, eventually, Emu};
use std::path::PathBuf;
use std::time::Duration;

fn cfg(addr: &str) -> BridgeConfig {
    let mut c = BridgeConfig::new(addr.parse().unwrap());
    c.connect_timeout_s = 10.0;
    c
}

fn key_file(name: &str, hex: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("aerodpo-bridge-{}-{name}.key", std::process::id()));
    std::fs::write(&p, hex).unwrap();
    p
}

const KEY_A: &str = "0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef";
const KEY_B: &str = "fedcba9876543210fedcba9876543210fedcba9876543210fedcba9876543210";

fn no_violations(r: &serde_json::Value) {
    let v = r["violations"].as_array().unwrap();
    assert!(v.is_empty(), "emulator found violations: {v:#?}\nevents: {}", r["events"]);
}

#[test]
fn px4_launch_fly_a_primitive_and_land() {
    let mut emu = Emu::spawn(&["--flavour", "px4"]);
    let mut c = cfg(&emu.udp());
    c.autopilot = AutopilotChoice::Px4;
    let bridge = Bridge::connect(c).expect("connect");
    assert_eq!(bridge.autopilot(), aerodpo_bridge::Autopilot::Px4);
    let stream = bridge.launch(Some(3.0)).expect("launch");
    let s = bridge.state();
    assert!(s.armed);
    assert_eq!(s.mode, Some(FlightMode::External));
    assert!((s.altitude_m().unwrap() - 3.0).abs() < 0.3, "{s:?}");

    // One AeroVLA action: turn 0.2 rad right, 2 m forward, climb 1 m.
    let pose = s.pose().unwrap();
    let prim = MotionPrimitive::new(pose, &Action { forward_m: 2.0, down_m: -1.0, yaw_rad: 0.2 });
    stream.set_target(MotionTarget::Primitive(prim));
    let reached = bridge.wait_state(Duration::from_secs(15), |s| {
        s.position.is_some_and(|p| (p - prim.target_position).norm() < 0.2)
            && s.attitude.is_some_and(|a| (a.yaw_rad - prim.target_yaw_rad).abs() < 0.05)
    });
    assert!(reached.is_some(), "did not reach {prim:?}: {:?}", bridge.state());
    let st = stream.stats();
    assert!(st.sent > 40 && st.send_errors == 0, "{st:?}");

    bridge.land().expect("land");
    assert!(bridge.wait_state(Duration::from_secs(15), |s| !s.armed).is_some(), "did not land");
    assert_eq!(stream.status(), StreamStatus::Paused);

    let r = emu.report();
    no_violations(&r);
    assert_eq!(r["setpoints"]["frames"], serde_json::json!({"1": r["setpoints"]["count"]}));
    assert_eq!(r["setpoints"]["type_masks"].as_object().unwrap().keys().collect::<Vec<_>>(), vec!["0x09f8"]);
    // The stream ran before OFFBOARD, OFFBOARD before arming.
    let start = event_index(&r, "stream_start").unwrap();
    let offboard = event_index(&r, "mode 0x60000").unwrap();
    let arm = event_index(&r, "arm").unwrap();
    assert!(start < offboard && offboard < arm, "{}", r["events"]);
    // On the wire: consecutive setpoints moved at most speed × 2 periods (2 m/s and 1 m/s
    // at 20 Hz), and every altitude stayed in the band [1, 60] m.
    let sp = &r["setpoints"];
    assert!(sp["max_horizontal_step_m"].as_f64().unwrap() <= 0.2 + 1e-3, "{sp}");
    assert!(sp["max_vertical_step_m"].as_f64().unwrap() <= 0.1 + 1e-3, "{sp}");
    let z = sp["z_range_m"].as_array().unwrap();
    assert!(z[0].as_f64().unwrap() >= -60.0 - 1e-3 && z[1].as_f64().unwrap() <= -1.0 + 1e-3, "{sp}");
    // Never a gap long enough for PX4's offboard-loss failsafe.
    assert!(r["setpoints"]["max_gap_s"].as_f64().unwrap() < 1.0, "{}", r["setpoints"]);
    assert!(r["setpoints"]["rate_hz"].as_f64().unwrap() > 2.0);
    assert_eq!(r["offboard_losses"], 0);
    // Our heartbeat: an onboard controller (18) with no autopilot (8).
    assert_eq!(r["heartbeats"]["types"], serde_json::json!([[18, 8]]));
    assert!(r["heartbeats"]["count"].as_u64().unwrap() >= 3);
    // First try: no command needed a retry.
    let set_modes: Vec<_> = r["commands"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["command"] == 176)
        .map(|c| c["confirmation"].clone())
        .collect();
    assert!(set_modes.iter().all(|c| c == 0), "{set_modes:?}");
    // Telemetry was requested (ArduPilot needs it; PX4 accepts it).
    assert!(r["intervals"].get("32").is_some());
}

#[test]
fn ardupilot_over_tcp_sets_origin_then_guided_then_takes_off_and_flies_velocity() {
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--transport", "tcp"]);
    let mut c = cfg(&emu.tcp());
    c.ekf_origin = Some(GeoPoint { lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0 });
    c.stream = StreamConfig { rate_hz: 25.0, decision_timeout_s: 1.0, ..StreamConfig::default() };
    let bridge = Bridge::connect(c).expect("connect");
    assert_eq!(bridge.autopilot(), aerodpo_bridge::Autopilot::ArduPilot);
    let stream = bridge.launch(Some(4.0)).expect("launch");
    assert!(bridge.state().ekf_origin.is_some());
    assert!((bridge.state().altitude_m().unwrap() - 4.0).abs() < 0.3);
    bridge.drain_events();

    // A body-frame velocity, then silence from the "runtime": the decision timeout holds.
    stream.set_target(MotionTarget::Velocity(BodyVelocity { forward_mps: 1.0, ..Default::default() }));
    let mut timed_out = false;
    let ok = eventually(Duration::from_secs(6), || {
        timed_out |=
            bridge.drain_events().iter().any(|e| matches!(e, BridgeEvent::Stream(StreamEvent::DecisionTimeout { .. })));
        timed_out
    });
    assert!(ok, "no decision-timeout hold");
    let moved = bridge.state().position.unwrap();
    assert!(moved.horizontal_norm() > 0.3, "the velocity did move the vehicle: {moved:?}");
    // Holding: the vehicle stops near where the timeout hit.
    std::thread::sleep(Duration::from_millis(800));
    let later = bridge.state().position.unwrap();
    assert!((later - moved).horizontal_norm() < 0.6, "{moved:?} -> {later:?}");

    bridge.land().expect("land");
    let r = emu.report();
    no_violations(&r);
    let origin = event_index(&r, "origin").unwrap();
    let guided = event_index(&r, "mode 0x4").unwrap();
    let arm = event_index(&r, "arm").unwrap();
    let takeoff = event_index(&r, "takeoff").unwrap();
    assert!(origin < guided && guided < arm && arm < takeoff, "{}", r["events"]);
    let masks = r["setpoints"]["type_masks"].as_object().unwrap();
    assert!(masks.contains_key("0x05c7") && masks.contains_key("0x09f8"), "{masks:?}");
    let frames = r["setpoints"]["frames"].as_object().unwrap();
    assert!(frames.keys().all(|k| k == "1" || k == "8"), "{frames:?}");
    // The velocity stayed within the 2 m/s horizontal limit on the wire.
    assert!(r["setpoints"]["max_horizontal_speed_mps"].as_f64().unwrap() <= 2.0 + 1e-3);
}

#[test]
fn ardupilot_without_gps_or_origin_is_refused_before_guided() {
    let mut emu = Emu::spawn(&["--flavour", "ardupilot"]);
    let bridge = Bridge::connect(cfg(&emu.udp())).expect("connect");
    let e = bridge.launch(Some(3.0)).unwrap_err();
    assert!(matches!(e, TakeoffError::Engage(EngageError::Origin(OriginError::Missing { .. }))), "{e}");
    assert!(e.to_string().contains("ekf_origin"), "{e}");
    let r = emu.report();
    no_violations(&r);
    assert!(event_index(&r, "mode").is_none(), "asked for a mode anyway: {}", r["events"]);
}

#[test]
fn signing_on_both_sides() {
    let mut emu = Emu::spawn(&["--flavour", "px4", "--sign-key", KEY_A]);
    let mut c = cfg(&emu.udp());
    c.signing_key_file = Some(key_file("a", KEY_A));
    c.signing_link_id = 2;
    let bridge = Bridge::connect(c).expect("connect signed");
    let stream = bridge.start_streaming(StreamConfig::default()).expect("stream");
    assert!(eventually(Duration::from_secs(5), || stream.stats().sent >= 20));
    bridge.engage().expect("offboard, signed");
    let r = emu.report();
    no_violations(&r);
    assert!(r["setpoints"]["signed"].as_u64().unwrap() >= 20);
    assert_eq!(r["setpoints"]["unsigned"], 0);
    assert_eq!(r["heartbeats"]["unsigned"], 0);
    assert_eq!(r["bad_signature"], 0);
}

#[test]
fn unsigned_peer_is_rejected_when_signing_is_on() {
    let emu = Emu::spawn(&["--flavour", "px4", "--sign-key", KEY_A, "--send-unsigned"]);
    let mut c = cfg(&emu.udp());
    c.connect_timeout_s = 2.5;
    c.signing_key_file = Some(key_file("a2", KEY_A));
    let e = Bridge::connect(c).unwrap_err();
    assert!(matches!(e, ConnectError::NoHeartbeat { .. }), "{e}");
    assert!(e.to_string().contains("signing"), "{e}");
}

#[test]
fn wrong_key_is_rejected_both_ways() {
    let mut emu = Emu::spawn(&["--flavour", "px4", "--sign-key", KEY_A]);
    let mut c = cfg(&emu.udp());
    c.connect_timeout_s = 2.0;
    c.signing_key_file = Some(key_file("b", KEY_B));
    let e = Bridge::connect(c).unwrap_err();
    assert!(matches!(e, ConnectError::NoHeartbeat { .. }), "{e}");
    let r = emu.report();
    assert!(r["bad_signature"].as_u64().unwrap() >= 1, "emulator accepted a wrong signature: {r}");
    assert_eq!(r["heartbeats"]["count"], 0);
}

#[test]
fn heartbeat_loss_stops_the_stream_and_resume_restarts_it() {
    let mut emu = Emu::spawn(&["--flavour", "px4"]);
    let bridge = Bridge::connect(cfg(&emu.udp())).expect("connect");
    let stream = bridge.start_streaming(StreamConfig::default()).expect("stream");
    assert!(eventually(Duration::from_secs(5), || stream.stats().sent >= 10));
    bridge.drain_events();
    emu.send("stop_heartbeat");
    let stopped = eventually(Duration::from_secs(5), || stream.status() == StreamStatus::StoppedFcLost);
    assert!(stopped, "stream still {:?}", stream.status());
    let ev = bridge.drain_events();
    assert!(ev.iter().any(|e| matches!(e, BridgeEvent::FcHeartbeatLost { .. })), "{ev:?}");
    assert!(ev.iter().any(|e| matches!(e, BridgeEvent::Stream(StreamEvent::StoppedFcLost))), "{ev:?}");
    let before = emu.report()["setpoints"]["count"].as_u64().unwrap();
    std::thread::sleep(Duration::from_millis(600));
    let after = emu.report()["setpoints"]["count"].as_u64().unwrap();
    assert!(after <= before + 1, "still streaming: {before} -> {after}");

    emu.send("start_heartbeat");
    assert!(eventually(Duration::from_secs(5), || !bridge.fc_lost()));
    stream.resume();
    assert!(eventually(Duration::from_secs(5), || stream.status() == StreamStatus::Sending));
    let sent = stream.stats().sent;
    assert!(eventually(Duration::from_secs(5), || stream.stats().sent > sent + 5));
}

#[test]
fn lost_acks_are_retried_and_refusals_name_the_command_and_result() {
    // The first two ARM commands vanish: the third attempt succeeds.
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--drop-acks", "400:2"]);
    let mut c = cfg(&emu.udp());
    c.command_timeout_s = 0.3;
    let bridge = Bridge::connect(c).expect("connect");
    let rep = bridge
        .command(mav::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        .expect("third attempt");
    assert_eq!(rep.attempts, 3);
    let r = emu.report();
    let conf: Vec<_> = r["commands"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["command"] == 400)
        .map(|c| c["confirmation"].as_u64().unwrap())
        .collect();
    assert_eq!(conf, vec![0, 1, 2], "confirmation counts attempts");
    drop(bridge);

    // Never answered: bounded attempts, then NoAck.
    let emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--drop-acks", "400:100"]);
    let mut c = cfg(&emu.udp());
    c.command_timeout_s = 0.2;
    c.command_retries = 2;
    let bridge = Bridge::connect(c).expect("connect");
    let e = bridge.arm().unwrap_err();
    let ArmError::Command { source: CommandError::NoAck { attempts, .. }, .. } = &e else { panic!("{e:?}") };
    assert_eq!(*attempts, 3);
    assert!(e.to_string().contains("MAV_CMD_COMPONENT_ARM_DISARM"), "{e}");
    drop(bridge);

    // A final refusal is not retried and carries the autopilot's reason.
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--deny-arm"]);
    let bridge = Bridge::connect(cfg(&emu.udp())).expect("connect");
    let e = bridge.arm().unwrap_err();
    let msg = e.to_string();
    let ArmError::Command { source: CommandError::Rejected { result, attempts, .. }, .. } = &e else { panic!("{e:?}") };
    assert_eq!(*result, mav::MavResult::MAV_RESULT_DENIED);
    assert_eq!(*attempts, 1);
    assert!(msg.contains("MAV_CMD_COMPONENT_ARM_DISARM") && msg.contains("DENIED"), "{msg}");
    assert!(msg.contains("Hardware safety switch"), "{msg}");
    let r = emu.report();
    assert_eq!(r["commands"].as_array().unwrap().iter().filter(|c| c["command"] == 400).count(), 1);
}

#[test]
fn flight_controller_clock_drives_rates_in_accelerated_time() {
    // The emulator runs 5x faster than real time; on the FC clock the bridge's 20 Hz stream
    // and 1 Hz heartbeat are 20 Hz and 1 Hz of *simulated* time.
    let mut emu = Emu::spawn(&["--flavour", "px4", "--time-scale", "5", "--telemetry-hz", "100"]);
    let mut c = cfg(&emu.udp());
    c.clock = ClockChoice::FlightController;
    let bridge = Bridge::connect(c).expect("connect");
    assert_eq!(bridge.clock().name(), "fc");
    let stream = bridge.start_streaming(StreamConfig::default()).expect("stream");
    let t0 = bridge.clock().now();
    assert!(eventually(Duration::from_secs(10), || bridge.clock().now() >= t0 + Duration::from_secs(8)));
    let r = emu.report();
    let sp_rate = r["setpoints"]["rate_hz"].as_f64().unwrap();
    let hb_rate = r["heartbeats"]["rate_hz"].as_f64().unwrap();
    // On the wall clock these would be 4 Hz and 0.2 Hz of simulated time.
    assert!((12.0..=28.0).contains(&sp_rate), "setpoint rate in sim time {sp_rate}");
    assert!((0.6..=1.6).contains(&hb_rate), "heartbeat rate in sim time {hb_rate}");
    // The PX4 warm-up rule is checked in simulated time too.
    bridge.engage().expect("offboard in accelerated time");
    no_violations(&emu.report());
    drop(stream);
}

#[test]
fn cli_probe_reports_json() {
    let emu = Emu::spawn(&["--flavour", "ardupilot", "--gps"]);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_aerodpo-bridge"))
        .args(["probe", &emu.udp(), "--json", "--duration", "1.5"])
        .output()
        .expect("run the CLI");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    assert_eq!(v["autopilot"], "ardupilot");
    assert_eq!(v["armed"], false);
    assert!(v["position"]["down"].is_number(), "{v}");
    let lp = v["message_rates_hz"]["LOCAL_POSITION_NED"].as_f64().unwrap();
    assert!(lp > 5.0, "{v}");
    assert_eq!(v["bad_frames"], 0);
    assert_eq!(v["fc_lost"], false);
}

#[test]
fn cli_takeoff_goto_land_on_px4() {
    let mut emu = Emu::spawn(&["--flavour", "px4"]);
    let bin = env!("CARGO_BIN_EXE_aerodpo-bridge");
    let run = |args: &[&str]| {
        let out = std::process::Command::new(bin).args(args).output().expect("run the CLI");
        assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    let addr = emu.udp();
    let s: serde_json::Value =
        serde_json::from_str(&run(&["takeoff", &addr, "--alt", "2.5", "--hold-for", "0.3", "--json"])).unwrap();
    assert_eq!(s["armed"], true);
    assert!((s["position"]["down"].as_f64().unwrap() + 2.5).abs() < 0.3, "{s}");
    // Handed over to the autopilot's hold so that exiting does not trip the loss failsafe.
    assert_eq!(s["mode_label"], "AUTO.LOITER");
    let s: serde_json::Value = serde_json::from_str(&run(&[
        "goto",
        &addr,
        "--north",
        "3",
        "--east",
        "-1",
        "--alt",
        "3",
        "--hold-for",
        "0.2",
        "--json",
    ]))
    .unwrap();
    assert!((s["position"]["north"].as_f64().unwrap() - 3.0).abs() < 0.5, "{s}");
    assert!((s["position"]["east"].as_f64().unwrap() + 1.0).abs() < 0.5, "{s}");
    run(&["hold", &addr]);
    run(&["land", &addr, "--wait", "--timeout", "20"]);
    let r = emu.report();
    no_violations(&r);
    assert_eq!(r["vehicle"]["armed"], false);
    assert_eq!(r["offboard_losses"], 0, "{}", r["events"]);
}

#[test]
fn a_silent_simulator_cannot_freeze_the_flight_controller_clock_watchdog() {
    // On the FC clock, a simulator that stops sending also stops the clock; the wall-clock
    // silence bound still stops the stream and ends waits with an error instead of hanging.
    let mut emu = Emu::spawn(&["--flavour", "px4", "--time-scale", "3"]);
    let mut c = cfg(&emu.udp());
    c.clock = ClockChoice::FlightController;
    c.link_silence_timeout_s = Some(1.0);
    c.command_timeout_s = 0.5;
    c.command_retries = 1;
    let bridge = Bridge::connect(c).expect("connect");
    let stream = bridge.start_streaming(StreamConfig::default()).expect("stream");
    assert!(eventually(Duration::from_secs(5), || stream.stats().sent >= 10));
    emu.send("silence");
    assert!(eventually(Duration::from_secs(5), || stream.status() == StreamStatus::StoppedFcLost));
    assert!(bridge.fc_lost());
    let e = bridge.arm().unwrap_err();
    assert!(matches!(e, ArmError::Command { source: CommandError::NoAck { attempts: 2, .. }, .. }), "{e:?}");
}

#[test]
fn serial_transport_over_a_pseudo_terminal() {
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--transport", "serial"]);
    let dev = emu.device.clone().expect("pty path");
    let bridge = Bridge::connect(cfg(&format!("serial:{dev}:921600"))).expect("connect over serial");
    assert_eq!(bridge.autopilot(), aerodpo_bridge::Autopilot::ArduPilot);
    assert!(bridge.wait_state(Duration::from_secs(5), |s| s.pose().is_some()).is_some());
    bridge.set_mode(FlightMode::External).expect("GUIDED over serial");
    let stream = bridge.start_streaming(StreamConfig::default()).expect("stream");
    assert!(eventually(Duration::from_secs(5), || stream.stats().sent >= 20));
    let r = emu.report();
    no_violations(&r);
    assert!(r["setpoints"]["count"].as_u64().unwrap() >= 15, "{}", r["setpoints"]);
}

// --- Findings against a real ArduCopter SITL: each test fails on the bridge before the fix.

fn cli(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_aerodpo-bridge")).args(args).output().expect("run the CLI")
}

fn cli_ok(args: &[&str]) -> String {
    let out = cli(args);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).to_string()
}

fn height(r: &serde_json::Value) -> f64 {
    r["vehicle"]["height_above_home"].as_f64().unwrap()
}

#[test]
fn emulated_loiter_sinks_with_the_throttle_stick_at_its_minimum() {
    // The emulator must show what the real autopilot did: LOITER with SITL's RC throttle at
    // 1000 us descends at PILOT_SPEED_DN (2.5 m/s) into the ground.
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--time-scale", "2"]);
    let bridge = Bridge::connect(cfg(&emu.udp())).expect("connect");
    bridge.launch(Some(5.0)).expect("launch");
    bridge.set_mode(FlightMode::Loiter).expect("LOITER");
    assert!(eventually(Duration::from_secs(6), || !emu.report()["hit_ground_mps"].as_array().unwrap().is_empty()));
    let r = emu.report();
    let v = r["hit_ground_mps"][0].as_f64().unwrap();
    assert!((v - 2.5).abs() < 0.1, "hit the ground at {v} m/s");
    // A centred stick holds the altitude.
    drop(bridge);
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--rc-throttle", "1500"]);
    let bridge = Bridge::connect(cfg(&emu.udp())).expect("connect");
    bridge.launch(Some(5.0)).expect("launch");
    bridge.set_mode(FlightMode::Loiter).expect("LOITER");
    std::thread::sleep(Duration::from_secs(2));
    let r = emu.report();
    assert!((height(&r) - 5.0).abs() < 0.3, "{}", r["vehicle"]);
}

#[test]
fn hold_on_ardupilot_keeps_altitude_without_sticks() {
    // `aerodpo-bridge hold` switched to LOITER and the vehicle fell. Now: GUIDED with a
    // position target at the current position, or BRAKE; the stick never matters.
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--time-scale", "2"]);
    let addr = emu.udp();
    cli_ok(&["takeoff", &addr, "--alt", "5", "--hold-for", "0.2", "--json"]);
    let out: serde_json::Value = serde_json::from_str(&cli_ok(&["hold", &addr, "--json"])).unwrap();
    assert_eq!(out["hold"], "position_target", "{out}");
    assert_eq!(out["mode"], "GUIDED", "{out}");
    // 10 s of simulated time (5 s of wall time at 2x) with nobody streaming.
    std::thread::sleep(Duration::from_secs(5));
    let r = emu.report();
    assert!(r["hit_ground_mps"].as_array().unwrap().is_empty(), "{}", r["events"]);
    assert!((height(&r) - 5.0).abs() < 0.5, "{}", r["vehicle"]);
    assert_eq!(r["vehicle"]["mode"], 4, "{}", r["events"]);
    assert!(event_index(&r, "mode 0x5").is_none(), "asked for LOITER: {}", r["events"]);
    no_violations(&r);

    // `hold = "autopilot"`: BRAKE, which holds on its own.
    let mut c = cfg(&addr);
    c.hold = aerodpo_bridge::HoldChoice::Autopilot;
    let bridge = Bridge::connect(c).expect("connect");
    assert_eq!(bridge.hold().expect("hold"), aerodpo_bridge::HoldHow::AutopilotMode);
    assert_eq!(bridge.state().mode_label.as_deref(), Some("BRAKE"));
    std::thread::sleep(Duration::from_secs(2));
    let r = emu.report();
    assert!(r["hit_ground_mps"].as_array().unwrap().is_empty(), "{}", r["events"]);
    assert!((height(&r) - 5.0).abs() < 0.5, "{}", r["vehicle"]);
    assert_eq!(r["vehicle"]["mode"], 17);
}

#[test]
fn takeoff_ends_at_the_requested_height_above_home() {
    // Home (where it armed) is 0.6 m above the EKF origin, as a drifting baro leaves it;
    // ArduCopter's take-off altitude is above home. The bridge used to stop at the first
    // sample within 0.3 m of the height above the *origin*, and hold there.
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--ground-z", "-0.6"]);
    let bridge = Bridge::connect(cfg(&emu.udp())).expect("connect");
    let stream = bridge.launch(Some(6.0)).expect("launch");
    assert!(bridge.state().home.is_some(), "HOME_POSITION was asked for");
    std::thread::sleep(Duration::from_secs(2));
    let r = emu.report();
    assert!((height(&r) - 6.0).abs() < 0.1, "settled at {} m above home: {}", height(&r), r["vehicle"]);
    let s = bridge.state();
    assert!((s.height_m().unwrap() - 6.0).abs() < 0.1, "{s:?}");
    assert_eq!(stream.status(), StreamStatus::Sending);
    no_violations(&r);
    drop(stream);
    drop(bridge);

    // The CLI the same way: it hands over holding the requested height, not where the
    // vehicle was when it came within tolerance.
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--ground-z", "-0.6"]);
    let s: serde_json::Value =
        serde_json::from_str(&cli_ok(&["takeoff", &emu.udp(), "--alt", "6", "--hold-for", "1.5", "--json"])).unwrap();
    assert!((s["height_m"].as_f64().unwrap() - 6.0).abs() < 0.1, "{s}");
    std::thread::sleep(Duration::from_secs(1));
    let r = emu.report();
    assert!((height(&r) - 6.0).abs() < 0.1, "settled at {} m above home: {}", height(&r), r["vehicle"]);
    // Again while flying (ArduCopter refuses MAV_CMD_NAV_TAKEOFF unless landed): the bridge
    // goes to the new height with a position target.
    let s: serde_json::Value =
        serde_json::from_str(&cli_ok(&["takeoff", &emu.udp(), "--alt", "8", "--hold-for", "1.5", "--json"])).unwrap();
    assert!((s["height_m"].as_f64().unwrap() - 8.0).abs() < 0.1, "{s}");
    let r = emu.report();
    assert!(event_index(&r, "takeoff refused").is_none(), "{}", r["events"]);
    no_violations(&r);
}

#[test]
fn probe_gives_rates_only_to_streams() {
    let emu = Emu::spawn(&["--flavour", "ardupilot", "--gps"]);
    let v: serde_json::Value =
        serde_json::from_str(&cli_ok(&["probe", &emu.udp(), "--json", "--duration", "2"])).unwrap();
    let rates = v["message_rates_hz"].as_object().unwrap();
    let seen = v["messages_seen"].as_object().unwrap();
    // COMMAND_ACKs answer our interval requests in a burst: not a 230 kHz stream.
    assert!(!rates.contains_key("COMMAND_ACK"), "{v}");
    assert!(seen["COMMAND_ACK"]["count"].as_u64().unwrap() >= 5, "{v}");
    // GPS_GLOBAL_ORIGIN came once (or a few times on request): seen, with when, not "0 Hz".
    assert!(!rates.contains_key("GPS_GLOBAL_ORIGIN"), "{v}");
    assert!(seen["GPS_GLOBAL_ORIGIN"]["count"].as_u64().unwrap() >= 1, "{v}");
    assert!(seen["GPS_GLOBAL_ORIGIN"]["first_s"].is_number(), "{v}");
    let lp = rates["LOCAL_POSITION_NED"].as_f64().unwrap();
    assert!((15.0..45.0).contains(&lp), "{v}");
    assert!(rates.values().all(|r| r.as_f64().unwrap() > 0.0 && r.as_f64().unwrap() < 1000.0), "{v}");
}

#[test]
fn every_refused_arm_names_the_autopilots_reason_once() {
    // ArduPilot sends the FAILED ack at once and the "Arm: …" text after it: the reason was
    // in 2 of 4 attempts, and the CLI printed the error chain three times over.
    let emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--position-after", "1000"]);
    let bridge = Bridge::connect(cfg(&emu.udp())).expect("connect");
    for attempt in 0..4 {
        let e = bridge.arm().unwrap_err().to_string();
        assert!(e.contains("Need Position Estimate"), "attempt {attempt}: {e}");
        assert!(!e.contains("PreArm"), "an older periodic text is not this attempt's reason: {e}");
    }
    drop(bridge);
    let out = cli(&["takeoff", &emu.udp(), "--alt", "3"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.matches("Need Position Estimate").count(), 1, "{err}");
    assert_eq!(err.matches("MAV_CMD_COMPONENT_ARM_DISARM").count(), 1, "{err}");
}

#[test]
fn takeoff_wait_ready_waits_for_a_position_estimate_or_names_what_is_missing() {
    // Not ready for 3 s of simulated time: --wait-ready waits, then takes off.
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--position-after", "3"]);
    let addr = emu.udp();
    let s: serde_json::Value = serde_json::from_str(&cli_ok(&[
        "takeoff",
        &addr,
        "--wait-ready",
        "20",
        "--alt",
        "3",
        "--hold-for",
        "0.2",
        "--json",
    ]))
    .unwrap();
    assert_eq!(s["armed"], true, "{s}");
    let r = emu.report();
    // Armed once, after the estimate: no refused attempt on the way.
    let arms: Vec<_> = r["commands"].as_array().unwrap().iter().filter(|c| c["command"] == 400).collect();
    assert_eq!(arms.len(), 1, "{arms:?}");
    assert!(arms[0]["t"].as_f64().unwrap() >= 3.0, "{arms:?}");
    no_violations(&r);

    // Never ready: the error says what it still waits for, in the autopilot's words too.
    let emu = Emu::spawn(&["--flavour", "ardupilot", "--gps", "--position-after", "1000"]);
    let out = cli(&["takeoff", &emu.udp(), "--wait-ready", "2.5", "--alt", "3"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not ready to arm"), "{err}");
    assert!(err.contains("no position estimate"), "{err}");
    assert!(err.contains("PreArm: Need Position Estimate"), "{err}");
}

#[test]
fn an_origin_from_gps_is_kept_and_reported_not_a_failed_confirmation() {
    // ArduPilot with GPS ignores SET_GPS_GLOBAL_ORIGIN without a word.
    let mut emu = Emu::spawn(&["--flavour", "ardupilot", "--gps"]);
    let addr = emu.udp();
    let out = cli(&["takeoff", &addr, "--origin", "47.397742,8.545594,488", "--alt", "3", "--hold-for", "0.2"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("already has an EKF origin") && err.contains("is not used"), "{err}");
    // Set directly, the answer is the autopilot's own origin: kept, not an error.
    let bridge = Bridge::connect(cfg(&addr)).expect("connect");
    let o = bridge.set_ekf_origin(GeoPoint { lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0 }).expect("no error");
    let aerodpo_bridge::OriginOutcome::KeptAutopilot { current, .. } = o else { panic!("{o:?}") };
    assert!((current.lat_deg + 35.3632621).abs() < 1e-6, "{current:?}");
    let r = emu.report();
    assert!(event_index(&r, "origin ignored").is_some(), "{}", r["events"]);
}
