//! `aerodpo-hil run --arducopter BIN`: one episode against a real ArduCopter SITL — three
//! processes: the SITL (dynamics, GPS, EKF, GUIDED), the runtime (`aerodpo-fly run`, on
//! SERIAL0 as a companion computer) and the world as the vehicle's camera
//! (`aerodpo-hil camera`, on SERIAL1, see [`crate::camera`]).
//!
//! SITL's home heading is the route's start heading, and the runtime takes off to the
//! route's start height; its mission target is the route's, in the autopilot's local frame
//! ([`crate::camera::FrameMap`]). The runtime runs on the autopilot's clock
//! (`--fc-clock`), waits for the autopilot to be ready to arm (`--wait-ready`), and
//! announces each primitive to the camera (`--announce-to 100`), so that the world steps
//! with the policy while the real autopilot flies.

use crate::camera::{FrameMap, CAMERA_COMPONENT};
use crate::plumbing::{collect, fly_toml, io_err, ArduCopterSitl, Reaped, RunConfig, RunError, Samples};
use crate::sitl::Flavour;
use crate::EpisodeRun;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// SITL's home (ArduPilot's own test site); the heading comes from the route.
const HOME: &str = "-35.363261,149.165230,584";
/// Seconds the runtime waits for GPS and EKF after SITL boots (simulated time).
const WAIT_READY_S: f64 = 300.0;

pub(crate) fn run_one(
    cfg: &RunConfig,
    ap: &ArduCopterSitl,
    model: &Path,
    route_id: u32,
    route: &aerodpo_sim::Route,
    m: &mut Samples,
) -> Result<EpisodeRun, RunError> {
    let t0 = Instant::now();
    let dir = cfg.log_dir.join(format!("{}_{:04}", cfg.split, route_id));
    let scratch = dir.join("arducopter");
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch).map_err(io_err(format!("creating {}", scratch.display())))?;
    for f in ["world.json", "runtime.json"] {
        let _ = std::fs::remove_file(dir.join(f));
    }
    let log = |name: &str| -> Result<std::fs::File, RunError> {
        let p = dir.join(name);
        std::fs::File::create(&p).map_err(io_err(format!("creating {}", p.display())))
    };
    // One SITL instance per route slot: its ports are 5760 + 10 × instance.
    let instance = route_id % 20;
    let serial0 = 5760 + 10 * instance;
    let start = route.start;
    let heading_deg = start.yaw_rad.to_degrees().rem_euclid(360.0);
    let mut sitl_cmd = Command::new(&ap.bin);
    sitl_cmd
        .current_dir(&scratch)
        .args(["--model", "+", "--speedup", &ap.speedup.to_string(), "-I", &instance.to_string()])
        .arg("--defaults")
        .arg(&ap.defaults)
        .args(["--home", &format!("{HOME},{heading_deg:.1}")])
        .stdin(Stdio::null())
        .stdout(log("arducopter.log")?)
        .stderr(log("arducopter.err")?);
    // SITL exits once the process that started it is gone: this one stays until the end.
    let mut sitl = Reaped { child: Some(sitl_cmd.spawn().map_err(io_err(format!("starting {}", ap.bin.display())))?) };
    let map = FrameMap::for_start(start);
    let target = map.to_local(route.target);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let service = format!("aerodpo/hil/{}/{nanos}/camera", std::process::id());
    let toml = fly_toml(
        model,
        cfg.threads,
        &service,
        cfg.view_size,
        &format!("tcpout:127.0.0.1:{serial0}"),
        Flavour::Ardupilot,
        [target.north, target.east, target.down],
        &route.description,
        cfg.decision_timeout_ms,
        cfg.stall_land_ms,
    );
    let fly_cfg = dir.join("fly.toml");
    std::fs::write(&fly_cfg, toml).map_err(io_err(format!("writing {}", fly_cfg.display())))?;
    // SITL listens on SERIAL0 within a few seconds of starting.
    std::thread::sleep(Duration::from_secs(2));
    let mut fly_cmd = Command::new(&cfg.fly_bin);
    fly_cmd
        .args(["run", "--fc-clock", "--announce-to", &CAMERA_COMPONENT.to_string()])
        .args(["--wait-ready", &WAIT_READY_S.to_string()])
        .args(["--takeoff-alt", &(-start.position.down).to_string()])
        .arg("--config")
        .arg(&fly_cfg)
        .arg("--report")
        .arg(dir.join("runtime.json"))
        .stdin(Stdio::null())
        .stdout(log("runtime.out")?)
        .stderr(log("runtime.log")?);
    let mut fly = Reaped { child: Some(fly_cmd.spawn().map_err(io_err("starting aerodpo-fly run"))?) };
    let mut cam_cmd = Command::new(&cfg.hil_bin);
    cam_cmd
        .arg("camera")
        .args(["--split", &cfg.split.to_string(), "--route", &route_id.to_string()])
        .args(["--autopilot", &format!("tcpout:127.0.0.1:{}", serial0 + 2)])
        .args(["--view", &cfg.view_size.to_string(), "--service", &service])
        .args(["--wall-limit-s", &crate::plumbing::world_wall_limit(cfg.episode_timeout).as_secs().to_string()])
        .arg("--result")
        .arg(dir.join("world.json"))
        .stdin(Stdio::null())
        .stdout(log("camera.out")?)
        .stderr(log("camera.log")?);
    let mut cam = Reaped { child: Some(cam_cmd.spawn().map_err(io_err("starting aerodpo-hil camera"))?) };
    let mut notes = vec![format!("ArduCopter SITL {} at {}x, instance {instance}", ap.bin.display(), ap.speedup)];
    let deadline = t0 + cfg.episode_timeout;
    let mut fly_status = None;
    loop {
        if fly_status.is_none() {
            fly_status = fly.try_wait();
        }
        if cam.try_wait().is_some() {
            break;
        }
        if sitl.try_wait().is_some() {
            notes.push("ArduCopter SITL exited (see arducopter.log)".into());
            break;
        }
        if Instant::now() >= deadline {
            notes.push(format!("episode wall-clock limit {:?} reached: processes killed", cfg.episode_timeout));
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    if fly_status.is_none() {
        fly_status = fly.wait_timeout(Duration::from_secs(20));
        if fly_status.is_none() {
            notes.push("runtime still running after the world ended: killed".into());
            fly_status = fly.kill();
        }
    }
    cam.kill();
    sitl.kill();
    Ok(collect(&dir, route_id, fly_status, notes, t0, m))
}
