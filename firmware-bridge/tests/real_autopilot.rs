//! The bridge against a real autopilot, opt-in: `AERODPO_ARDUCOPTER_SITL=…/arducopter` (an
//! ArduCopter SITL binary built from ArduPilot's public source, see the README) starts the
//! real binary and flies it through the CLI and the library — probe, take-off with
//! `--wait-ready`, `goto`, `hold` for 10 s, a velocity stream and its loss, land — each
//! checked by an independent pymavlink observer on the autopilot's second port.
//! Without the variable the test says it was skipped, and why.

mod common;

use aerodpo_bridge::{BodyVelocity, Bridge, BridgeConfig, FlightMode, MotionTarget, StreamConfig};
use common::JsonPeer;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// ArduCopter's `GUID_TIMEOUT` default: a velocity target is flown this long after the
/// last one, s.
const GUID_TIMEOUT_S: f64 = 3.0;

/// A running ArduCopter SITL in a scratch directory (fresh parameters every time).
struct Sitl {
    child: Child,
    dir: PathBuf,
}

impl Sitl {
    fn start(bin: &Path, instance: u32) -> Sitl {
        let defaults = std::env::var_os("AERODPO_ARDUCOPTER_DEFAULTS").map(PathBuf::from).unwrap_or_else(|| {
            // <ardupilot>/build/sitl/bin/arducopter -> <ardupilot>/Tools/autotest/default_params/copter.parm
            bin.ancestors().nth(4).unwrap_or(Path::new("/")).join("Tools/autotest/default_params/copter.parm")
        });
        assert!(
            defaults.is_file(),
            "ArduCopter's default parameters {} are missing: set AERODPO_ARDUCOPTER_DEFAULTS",
            defaults.display()
        );
        let dir = std::env::temp_dir().join(format!("aerodpo-arducopter-{}-{instance}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch directory");
        let log = std::fs::File::create(dir.join("sitl.log")).expect("log file");
        let child = Command::new(bin)
            .current_dir(&dir)
            .args(["--model", "+", "--speedup", "1", "-I", &instance.to_string()])
            .arg("--defaults")
            .arg(&defaults)
            .args(["--home", "-35.363261,149.165230,584,353"])
            .stdin(Stdio::null())
            .stdout(log.try_clone().expect("log"))
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("start {}: {e}", bin.display()));
        Sitl { child, dir }
    }

    fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("sitl.log")).unwrap_or_default()
    }
}

impl Drop for Sitl {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn bridge_cli(args: &[&str]) -> (bool, String, String) {
    let t = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_aerodpo-bridge")).args(args).output().expect("run the CLI");
    let (so, se) = (String::from_utf8_lossy(&out.stdout).to_string(), String::from_utf8_lossy(&out.stderr).to_string());
    eprintln!("[{:>5.1} s] aerodpo-bridge {}: {}", t.elapsed().as_secs_f64(), args.join(" "), out.status);
    (out.status.success(), so, se)
}

/// Observer samples: [t, mode, armed, h, n, e, d, vn, ve, vd].
fn samples(r: &serde_json::Value) -> Vec<Vec<f64>> {
    r["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            s.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().or_else(|| x.as_bool().map(f64::from)).unwrap_or(f64::NAN))
                .collect()
        })
        .collect()
}

fn mark(r: &serde_json::Value, name: &str) -> f64 {
    r["marks"].as_array().unwrap().iter().find(|m| m[1] == name).and_then(|m| m[0].as_f64()).expect(name)
}

#[allow(clippy::ptr_arg)] // used as `.map(speed)` over `&Vec<f64>`
fn speed(s: &Vec<f64>) -> f64 {
    s[7].hypot(s[8])
}

#[test]
fn arducopter_sitl_probe_takeoff_goto_hold_velocity_loss_land() {
    let Some(bin) = std::env::var_os("AERODPO_ARDUCOPTER_SITL").map(PathBuf::from) else {
        // Straight to the process's stderr, past the test harness's capture: a skip must show.
        let _ = std::io::Write::write_all(
            &mut std::io::stderr(),
            b"skipped: AERODPO_ARDUCOPTER_SITL is not set (the path of an ArduCopter SITL binary built from \
              ArduPilot's source; see firmware-bridge/README.md, \"Real autopilots\")\n",
        );
        return;
    };
    let started = Instant::now();
    let mut sitl = Sitl::start(&bin, 0);
    let addr = "tcpout:127.0.0.1:5760";

    // 1. Probe, as the first connection while SITL boots (SERIAL0 waits for it).
    let (ok, out, err) = bridge_cli(&["probe", addr, "--json", "--duration", "3", "--connect-timeout", "60"]);
    assert!(ok, "probe: {err}\n{}", sitl.log());
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["autopilot"], "ardupilot", "{v}");
    assert!(!v["message_rates_hz"].as_object().unwrap().contains_key("COMMAND_ACK"), "{v}");
    std::thread::sleep(Duration::from_secs(1));
    assert!(sitl.running(), "SITL exited after the first connection:\n{}", sitl.log());

    let (mut obs, first) = JsonPeer::spawn(
        "observer",
        "sitl_observer.py",
        &["--address", "tcp:127.0.0.1:5762", "--timeout", "30"],
        Duration::from_secs(40),
    );
    assert_eq!(first["ready"], true, "{first}");

    // 2. Take-off once the autopilot can arm (GPS lock and EKF take a while after boot).
    let (ok, out, err) =
        bridge_cli(&["takeoff", addr, "--wait-ready", "180", "--alt", "10", "--hold-for", "2", "--json"]);
    assert!(ok, "takeoff: {err}");
    let s: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(s["armed"], true, "{s}");
    obs.send("mark takeoff_done");

    // 3. Goto.
    let (ok, _, err) = bridge_cli(&["goto", addr, "--north", "10", "--east", "5", "--alt", "10", "--hold-for", "1"]);
    assert!(ok, "goto: {err}");
    obs.send("mark goto_done");

    // 4. Hold for 10 s: altitude kept within 0.5 m, no LOITER.
    let (ok, out, err) = bridge_cli(&["hold", addr, "--json"]);
    assert!(ok, "hold: {err}");
    let h: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(h["mode"], "GUIDED", "{h}");
    obs.send("mark hold");
    std::thread::sleep(Duration::from_secs(10));
    obs.send("mark hold_end");

    // 5. A 20 Hz body-frame velocity stream through the library, then its loss.
    let mut c = BridgeConfig::new(addr.parse().unwrap());
    c.connect_timeout_s = 10.0;
    c.stream = StreamConfig { rate_hz: 20.0, decision_timeout_s: 30.0, realtime_priority: None };
    let bridge = Bridge::connect(c).expect("connect");
    let stream = bridge.start_streaming(bridge.config().stream).expect("stream");
    bridge.engage().expect("GUIDED");
    stream.set_target(MotionTarget::Velocity(BodyVelocity { forward_mps: 2.0, ..Default::default() }));
    obs.send("mark velocity");
    std::thread::sleep(Duration::from_secs(4));
    stream.pause();
    obs.send("mark loss");
    std::thread::sleep(Duration::from_secs_f64(GUID_TIMEOUT_S + 4.0));
    assert_eq!(bridge.state().mode, Some(FlightMode::External));
    drop(stream);
    drop(bridge);

    // 6. Land and disarm.
    let (ok, _, err) = bridge_cli(&["land", addr, "--wait", "--timeout", "90"]);
    assert!(ok, "land: {err}");
    obs.send("mark landed");
    std::thread::sleep(Duration::from_millis(500));
    let r = obs.report();
    let all = samples(&r);
    let between = |a: f64, b: f64| all.iter().filter(move |s| s[0] >= a && s[0] <= b);

    // Take-off: at the requested height above home (the autopilot's own reference).
    let t_takeoff = mark(&r, "takeoff_done");
    let at_takeoff = all.iter().rev().find(|s| s[0] <= t_takeoff).expect("samples before take-off");
    assert!((at_takeoff[3] - 10.0).abs() < 0.3, "height after take-off {at_takeoff:?}");
    // Goto: at the point.
    let at_goto = all.iter().rev().find(|s| s[0] <= mark(&r, "goto_done")).unwrap();
    assert!((at_goto[4] - 10.0).abs() < 0.8 && (at_goto[5] - 5.0).abs() < 0.8, "after goto {at_goto:?}");
    // Hold: every sample of the 10 s within 0.5 m of the height at the start, in GUIDED.
    let (t0, t1) = (mark(&r, "hold"), mark(&r, "hold_end"));
    let h0 = between(t0 - 0.5, t0).next_back().expect("sample at hold")[3];
    for s in between(t0, t1) {
        assert!((s[3] - h0).abs() < 0.5, "hold lost height: {s:?} (from {h0})");
        assert_eq!(s[1], 4.0, "hold left GUIDED: {s:?}");
    }
    // Velocity: flown at ~2 m/s, kept for GUID_TIMEOUT after the loss, then stopped.
    let t_loss = mark(&r, "loss");
    let v_before = between(t_loss - 1.0, t_loss).map(speed).fold(0.0, f64::max);
    assert!(v_before > 1.5, "velocity not flown: {v_before} m/s");
    let v_kept = between(t_loss + 1.0, t_loss + GUID_TIMEOUT_S - 1.0).map(speed).fold(f64::INFINITY, f64::min);
    assert!(v_kept > 1.0, "stopped before GUID_TIMEOUT: {v_kept} m/s");
    let v_after = between(t_loss + GUID_TIMEOUT_S + 2.5, t_loss + GUID_TIMEOUT_S + 4.0).map(speed).fold(0.0, f64::max);
    assert!(v_after < 0.3, "still moving after GUID_TIMEOUT: {v_after} m/s");
    let hold_span = between(t0, t1).map(|s| (s[3] - h0).abs()).fold(0.0, f64::max);
    eprintln!(
        "observed: height after take-off {:.2} m; goto at ({:.2}, {:.2}); hold: {} samples within {:.2} m of {:.2} m; \
         velocity {:.2} m/s before the loss, {:.2} m/s kept for GUID_TIMEOUT, {:.2} m/s after",
        at_takeoff[3],
        at_goto[4],
        at_goto[5],
        between(t0, t1).count(),
        hold_span,
        h0,
        v_before,
        v_kept,
        v_after
    );
    // Land: on the ground, disarmed.
    let last = all.last().unwrap();
    assert!(last[2] == 0.0 && last[3].abs() < 0.5, "after land {last:?}");
    assert!(sitl.running(), "SITL exited:\n{}", sitl.log());
    eprintln!("ArduCopter SITL end to end: {:.1} s", started.elapsed().as_secs_f64());
}
