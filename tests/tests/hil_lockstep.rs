//! HIL in lockstep: the real `aerodpo-fly` process flying the world behind MAVLink and
//! iceoryx2 gives exactly the metrics of the same model evaluated in process on the same
//! routes; a killed runtime leaves the vehicle holding or landed, with a report; and at 4×
//! a policy stall longer than the runtime's simulated-time deadline holds, then lands.
//!
//! The model is the project's own random-init tiny VLA (seed 7 of `configs/fixture.toml`:
//! unlike the committed seed-0 fixture, which lands at once, it flies several metres per
//! step, so episodes have many steps and the comparison means something).

use aerodpo_hil::{run_episodes, Drive, Flavour, RunConfig, RunReport, Speed};
use aerodpo_runtime::config::FlyConfig;
use aerodpo_runtime::LlamaPolicy;
use aerodpo_sim::{evaluate, Catalog, EpisodeResult, PolicyPilot, Split};
use aerodpo_tests::workspace_root;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Duration;

const VIEW: u32 = 96;

fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| workspace_root().join("target"))
}

/// Builds the two binaries (a no-op when they are fresh) and returns their paths.
///
/// The build names the whole workspace with its test targets so that its feature
/// set is the one `cargo test --workspace` resolves: a narrower `-p` build would
/// resolve other features and rebuild llama.cpp under another hash.
fn binaries() -> &'static (PathBuf, PathBuf) {
    static B: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    B.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let st = std::process::Command::new(cargo)
            .current_dir(workspace_root())
            .args(["build", "-q", "--workspace", "--bins", "--tests"])
            .status()
            .expect("cargo build");
        assert!(st.success(), "building aerodpo-hil and aerodpo-fly failed");
        let d = target_dir().join("debug");
        (d.join("aerodpo-hil"), d.join("aerodpo-fly"))
    })
}

/// The seed-7 random-init model, exported by the trainer's own code.
fn flying_model() -> &'static PathBuf {
    static M: OnceLock<PathBuf> = OnceLock::new();
    M.get_or_init(|| {
        // Deterministic (the trainer's init is checked byte for byte), so one copy serves every run.
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("hil-model-seed7");
        let cfg = aerodpo_trainer::ModelConfig::from_file(&workspace_root().join("configs/fixture.toml")).unwrap();
        let vm = aerodpo_trainer::init::init(&cfg, 7, &candle_core::Device::Cpu).unwrap();
        let w = aerodpo_trainer::gguf::weights_of(&vm.varmap);
        aerodpo_trainer::gguf::export(&cfg, &w, &dir, aerodpo_trainer::gguf::ExportDType::F32).unwrap();
        dir
    })
}

fn hil(split: Split, episodes: u32, logs: &Path, kill_at: Option<u32>) -> RunReport {
    hil_with(split, episodes, logs, kill_at, (0.0, 0, 0.0))
}

/// `faults`: (drop-frames probability, frame delay ms, MAVLink loss probability).
fn hil_with(split: Split, episodes: u32, logs: &Path, kill_at: Option<u32>, faults: (f64, u64, f64)) -> RunReport {
    let cfg = config(split, episodes, logs, kill_at, faults);
    run_episodes(&cfg, |_, _| {}).expect("HIL run")
}

fn config(split: Split, episodes: u32, logs: &Path, kill_at: Option<u32>, faults: (f64, u64, f64)) -> RunConfig {
    let (hil_bin, fly_bin) = binaries().clone();
    RunConfig {
        model: flying_model().clone(),
        split,
        first_route: 0,
        episodes,
        speed: Speed::Lockstep,
        view_size: VIEW,
        flavour: Flavour::Px4,
        drive: Drive::Tracker,
        threads: Some(1),
        log_dir: logs.to_path_buf(),
        plot: Some(logs.join("plots")),
        hil_bin,
        fly_bin,
        drop_frames: faults.0,
        frame_delay_ms: faults.1,
        stall_policy_ms: None,
        freeze_runtime_ms: None,
        stall_at_step: 0,
        decision_timeout_ms: 2000,
        stall_land_ms: 5000,
        kill_runtime_at_step: kill_at,
        mavlink_loss: faults.2,
        episode_timeout: Duration::from_secs(180),
        seed: 1,
        // A loaded CI machine must not make a slow decision look like a dead runtime; the
        // kill test wants the failsafes soon.
        lockstep_timeout_s: if kill_at.is_some() || faults.2 > 0.0 { 2.0 } else { 30.0 },
        arducopter: None,
    }
}

fn logs_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("aerodpo-hil-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn lockstep_hil_equals_in_process_evaluation() {
    let logs = logs_dir("parity");
    let catalog = Catalog::new();
    for (split, n) in [(Split::Seen, 2u32), (Split::UnseenMap, 1)] {
        let rep = hil(split, n, &logs.join(split.to_string()), None);
        let hil_results: Vec<EpisodeResult> = rep.episodes.iter().map(|e| e.result.expect("world result")).collect();
        assert_eq!(hil_results.len(), n as usize);
        // Every announced primitive was a policy action from the vehicle's exact pose.
        for e in &rep.episodes {
            let w: serde_json::Value =
                serde_json::from_slice(&std::fs::read(e.log_dir.join("world.json")).unwrap()).unwrap();
            assert_eq!(w["stats"]["start_mismatches"], 0, "{}", e.log_dir.display());
            assert_eq!(w["stats"]["unmatched_primitives"], 0, "{}", e.log_dir.display());
            assert!(e.log_dir.join("runtime.json").is_file());
        }
        let fly = FlyConfig::load(&rep.episodes[0].log_dir.join("fly.toml")).unwrap();
        let policy = LlamaPolicy::load(&fly.model.dir, &fly.llama_config()).unwrap();
        // The in-process pilot: the same `LlamaPolicy` (configured from the very fly.toml the
        // runtime flew with) on the episode's own render and hint.
        let mut pilot = PolicyPilot::new(policy, VIEW, "llama").unwrap();
        let (report, results) = evaluate(&catalog, split, n, &mut pilot, |_, _| {}).unwrap();
        assert_eq!(hil_results, results, "per-episode results differ on {split}");
        assert_eq!(serde_json::to_value(&rep.report).unwrap(), serde_json::to_value(&report).unwrap());
        // The runs are long enough to mean something.
        assert!(results.iter().map(|r| r.steps).sum::<u32>() >= 5, "{results:?}");
        assert!(logs.join(split.to_string()).join("plots").read_dir().unwrap().count() == n as usize);
    }
    let _ = std::fs::remove_dir_all(&logs);
}

#[test]
fn killed_runtime_leaves_the_vehicle_holding_or_landed_and_a_report() {
    let logs = logs_dir("kill");
    let rep = hil(Split::Seen, 1, &logs, Some(2));
    let e = &rep.episodes[0];
    assert!(e.notes.iter().any(|n| n.contains("runtime killed")), "{:?}", e.notes);
    let r = e.result.expect("the world still reports");
    assert_eq!(r.end, None, "the episode did not end by the policy: {r:?}");
    assert!(r.steps >= 2);
    let fs = e.final_state.as_ref().unwrap();
    let mode = fs["mode"].as_str().unwrap();
    assert!(
        fs["armed"] == false || mode == "AUTO.LOITER" || mode == "AUTO.LAND",
        "vehicle ended {fs} with events {:?}",
        e.events
    );
    assert!(e.events.iter().any(|s| s.contains("offboard lost")), "{:?}", e.events);
    // Inside the world (the geofence of the run): the vehicle did not fly off after the kill.
    let p = &fs["pose"]["position"];
    assert!(p["north"].as_f64().unwrap().abs() < 5000.0 && p["east"].as_f64().unwrap().abs() < 5000.0);
    let _ = std::fs::remove_dir_all(&logs);
}

#[test]
fn lost_frames_late_frames_and_a_lossy_link_are_survived() {
    let logs = logs_dir("faults");
    let rep = hil_with(Split::Seen, 1, &logs, None, (0.3, 20, 0.02));
    let e = &rep.episodes[0];
    let r = e.result.expect("the world reports");
    assert!(r.steps >= 1, "{r:?}");
    let w: serde_json::Value = serde_json::from_slice(&std::fs::read(e.log_dir.join("world.json")).unwrap()).unwrap();
    assert!(w["stats"]["frames_dropped"].as_u64().unwrap() > 0, "{}", w["stats"]);
    assert!(w["stats"]["mavlink_dropped"].as_u64().unwrap() > 0, "{}", w["stats"]);
    let fs = e.final_state.as_ref().unwrap();
    let mode = fs["mode"].as_str().unwrap();
    assert!(fs["armed"] == false || mode == "AUTO.LOITER" || mode == "AUTO.LAND", "vehicle ended {fs}: {:?}", e.events);
    assert!(matches!(e.runtime_exit, Some(0) | Some(3)), "runtime exit {:?}", e.runtime_exit);
    let _ = std::fs::remove_dir_all(&logs);
}

#[test]
fn accelerated_ardupilot_flight_flies_the_setpoints_and_lands() {
    let logs = logs_dir("ardupilot-x8");
    let mut cfg = config(Split::Seen, 1, &logs, None, (0.0, 0, 0.0));
    cfg.speed = Speed::Factor(8.0);
    cfg.flavour = Flavour::Ardupilot;
    cfg.drive = Drive::Setpoints;
    let rep = run_episodes(&cfg, |_, _| {}).expect("HIL run");
    let e = &rep.episodes[0];
    let r = e.result.expect("the world reports");
    assert!(r.end.is_some() && r.steps >= 5, "{r:?} {:?}", e.events);
    let w: serde_json::Value = serde_json::from_slice(&std::fs::read(e.log_dir.join("world.json")).unwrap()).unwrap();
    assert!(w["stats"]["setpoints"].as_u64().unwrap() > 100, "{}", w["stats"]);
    assert!(e.events.iter().any(|s| s.contains("mode GUIDED")), "{:?}", e.events);
    let fs = e.final_state.as_ref().unwrap();
    assert!(fs["armed"] == false || fs["mode"] == "LAND" || fs["mode"] == "LOITER", "{fs}");
    let _ = std::fs::remove_dir_all(&logs);
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

#[test]
fn a_policy_stall_past_the_simulated_deadline_at_4x_holds_then_lands() {
    let logs = logs_dir("stall-x4");
    let mut cfg = config(Split::Seen, 1, &logs, None, (0.0, 0, 0.0));
    cfg.speed = Speed::Factor(4.0);
    cfg.drive = Drive::Setpoints;
    // Simulated time: hold 1 s into the decision (250 ms of wall time at 4×), land 2 s later
    // (3 s simulated = 750 ms wall) — both inside a 2 s wall-clock stall, which on the wall
    // clock would have reached neither the landing nor, at 1 s, much past the hold.
    cfg.decision_timeout_ms = 1000;
    cfg.stall_land_ms = 2000;
    cfg.stall_policy_ms = Some(2000);
    cfg.stall_at_step = 1;
    let rep = run_episodes(&cfg, |_, _| {}).expect("HIL run");
    let e = &rep.episodes[0];
    assert_eq!(e.runtime_end.as_deref(), Some("policy_stalled"), "{e:?}");
    assert_eq!(e.runtime_exit, Some(0), "{e:?}");
    let rt = json(&e.log_dir.join("runtime.json"));
    assert_eq!(rt["clock"], "flight_controller");
    let steps = rt["log"]["steps"].as_array().unwrap();
    let s = steps.last().unwrap();
    assert_eq!(s["outcome"]["kind"], "stalled_landed", "{s}");
    assert_eq!(s["step"], 1, "{s}");
    let t0 = s["decision_started_s"].as_f64().unwrap();
    let (held, landed) = (s["held_at_s"].as_f64().unwrap(), s["landed_at_s"].as_f64().unwrap());
    // The hold at the deadline, the landing a stall-landing later, on the simulated clock
    // (each noticed at the first telemetry past it)...
    // (Times are whole milliseconds of the flight controller's clock written as seconds: compare
    // with a tolerance far below that resolution, so 3.64 + 3.0 vs 6.64 is not a float artefact.)
    let eps = 1e-6;
    assert!(
        held >= t0 + 1.0 - eps && landed >= t0 + 3.0 - eps && landed > held,
        "from {t0} s: held {held} s, landed {landed} s"
    );
    assert!(s["decision_clock_ms"].as_f64().unwrap() >= 3000.0, "{s}");
    // ...which ran ahead of the wall clock: the whole decision took less wall time than the
    // deadline plus the stall landing.
    assert!(s["decision_ms"].as_f64().unwrap() < 3000.0, "{s}");
    // The world: a LAND commanded during the stall, flown down to a touchdown, disarmed.
    let w = json(&e.log_dir.join("world.json"));
    assert!(e.events.iter().any(|x| x.contains("mode AUTO.LAND (commanded)")), "{:?}", e.events);
    assert!(e.events.iter().any(|x| x.contains("touchdown")), "{:?}", e.events);
    assert!(!e.events.iter().any(|x| x.contains("offboard lost")), "the stream kept running: {:?}", e.events);
    let td = &w["touchdown"];
    assert!(td["descent_s"].as_f64().unwrap() > 0.0, "{td}");
    let fs = e.final_state.as_ref().unwrap();
    assert_eq!(fs["armed"], false, "{fs}");
    let p = &fs["pose"]["position"];
    assert!((p["down"].as_f64().unwrap() + td["surface_m"].as_f64().unwrap()).abs() < 1e-3, "on the surface: {fs}");
    assert!(p["north"].as_f64().unwrap().abs() < 5000.0 && p["east"].as_f64().unwrap().abs() < 5000.0);
    let _ = std::fs::remove_dir_all(&logs);
}

#[test]
fn real_arducopter_sitl_flies_a_seen_route_with_the_world_as_its_camera() {
    // Opt-in: a real ArduCopter SITL flies the dynamics; the world renders and judges at
    // the pose it reports (`aerodpo-hil run --arducopter`).
    let Some(bin) = std::env::var_os("AERODPO_ARDUCOPTER_SITL").map(PathBuf::from) else {
        // Straight to the process's stderr, past the test harness's capture: a skip must show.
        let _ = std::io::Write::write_all(
            &mut std::io::stderr(),
            b"skipped: AERODPO_ARDUCOPTER_SITL is not set (the path of an ArduCopter SITL binary built from \
              ArduPilot's source; see firmware-bridge/README.md, \"Real autopilots\")\n",
        );
        return;
    };
    let defaults = std::env::var_os("AERODPO_ARDUCOPTER_DEFAULTS").map(PathBuf::from).unwrap_or_else(|| {
        bin.ancestors().nth(4).unwrap_or(Path::new("/")).join("Tools/autotest/default_params/copter.parm")
    });
    let logs = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("hil-real-arducopter");
    let _ = std::fs::remove_dir_all(&logs);
    let mut cfg = config(Split::Seen, 1, &logs, None, (0.0, 0, 0.0));
    cfg.model = workspace_root().join("models/aerodpo-tiny-sft");
    cfg.episode_timeout = Duration::from_secs(600);
    cfg.arducopter = Some(aerodpo_hil::ArduCopterSitl { bin, defaults, speedup: 4.0 });
    let rep = run_episodes(&cfg, |_, _| {}).expect("HIL run against the real SITL");
    let e = &rep.episodes[0];
    let r = e.result.expect("the camera's record");
    eprintln!("real ArduCopter SITL, seen 0: {:?} after {} steps, NE {:.1} m; {:?}", r.end, r.steps, r.ne_m, e.notes);
    assert!(r.end.is_some() && r.steps > 0, "{e:?}");
    assert!(rep.measurements.frame_to_decision_ms.n as u32 >= r.steps, "{:?}", rep.measurements);
    assert!(r.path_length_m > 1.0, "the world followed the real vehicle: {r:?}");
}
