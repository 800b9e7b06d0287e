//! `aerodpo-hil run`: per episode, start the world's endpoint (`aerodpo-hil sitl`) and the
//! real runtime (`aerodpo-fly run`) as two processes on a fresh loopback port and a fresh
//! camera service, inject the process-level faults (kill, stall), collect the world's record
//! and the runtime's flight log, and aggregate TravelUAV metrics in the shape of
//! `aerodpo-sim fly --json`.

use crate::plumbing::*;
use crate::sitl::{Drive, Flavour, Speed};
use aerodpo_sim::{Catalog, EpisodeResult, EvalReport};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Runs the episodes; `progress(i)` after each.
pub fn run_episodes(cfg: &RunConfig, mut progress: impl FnMut(u32, &EpisodeRun)) -> Result<RunReport, RunError> {
    for (what, path, package) in
        [("aerodpo-hil", &cfg.hil_bin, "aerodpo-hil"), ("aerodpo-fly", &cfg.fly_bin, "aerodpo-runtime")]
    {
        if !path.is_file() {
            return Err(RunError::MissingBinary { what, path: path.clone(), package });
        }
    }
    std::fs::create_dir_all(&cfg.log_dir).map_err(io_err(format!("creating {}", cfg.log_dir.display())))?;
    if let Some(p) = &cfg.plot {
        std::fs::create_dir_all(p).map_err(io_err(format!("creating {}", p.display())))?;
    }
    let model = std::fs::canonicalize(&cfg.model).unwrap_or_else(|_| cfg.model.clone());
    let catalog = Catalog::new();
    let mut runs = Vec::new();
    let mut results = Vec::new();
    let mut m = Samples::default();
    let last = (cfg.first_route + cfg.episodes).min(cfg.split.len());
    for (i, route_id) in (cfg.first_route..last).enumerate() {
        let route = catalog.route(cfg.split, route_id).map_err(|e| RunError::Route {
            split: cfg.split,
            route: route_id,
            what: e.to_string(),
        })?;
        let run = match &cfg.arducopter {
            Some(ap) => crate::real::run_one(cfg, ap, &model, route_id, &route, &mut m)?,
            None => run_one(cfg, &model, route_id, &route, &mut m)?,
        };
        if let (Some(r), Some(dir)) = (run.result, &cfg.plot) {
            if let Some(traj) = &m.last_trajectory {
                if let Err(e) = plot(&catalog, &route, traj, &r, dir) {
                    tracing::warn!("plot of route {route_id}: {e}");
                }
            }
        }
        if let Some(r) = run.result {
            results.push(r);
        }
        progress(i as u32, &run);
        runs.push(run);
    }
    if results.is_empty() {
        return Err(RunError::NoResults(cfg.log_dir.clone()));
    }
    Ok(RunReport {
        report: EvalReport::from_results(cfg.split, &results),
        episodes: runs,
        measurements: m.finish(),
        model,
        speed: cfg.speed,
    })
}

fn run_one(
    cfg: &RunConfig,
    model: &Path,
    route_id: u32,
    route: &aerodpo_sim::Route,
    m: &mut Samples,
) -> Result<EpisodeRun, RunError> {
    let t0 = Instant::now();
    let dir = cfg.log_dir.join(format!("{}_{:04}", cfg.split, route_id));
    std::fs::create_dir_all(&dir).map_err(io_err(format!("creating {}", dir.display())))?;
    for f in ["world.json", "runtime.json"] {
        let _ = std::fs::remove_file(dir.join(f));
    }
    let port = free_udp_port()?;
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let service = format!("aerodpo/hil/{}/{nanos}/camera", std::process::id());
    let t = route.target;
    let toml = fly_toml(
        model,
        cfg.threads,
        &service,
        cfg.view_size,
        &format!("udpin:127.0.0.1:{port}"),
        cfg.flavour,
        [t.north, t.east, t.down],
        &route.description,
        cfg.decision_timeout_ms,
        cfg.stall_land_ms,
    );
    let fly_cfg = dir.join("fly.toml");
    std::fs::write(&fly_cfg, toml).map_err(io_err(format!("writing {}", fly_cfg.display())))?;
    let log = |name: &str| -> Result<std::fs::File, RunError> {
        let p = dir.join(name);
        std::fs::File::create(&p).map_err(io_err(format!("creating {}", p.display())))
    };
    let speed = match cfg.speed {
        Speed::Lockstep => "max".to_string(),
        Speed::Factor(f) => format!("{f}"),
    };
    let mut sitl_cmd = Command::new(&cfg.hil_bin);
    sitl_cmd
        .arg("sitl")
        .args(["--split", &cfg.split.to_string(), "--route", &route_id.to_string()])
        .args(["--peer", &format!("127.0.0.1:{port}"), "--speed", &speed])
        .args(["--view", &cfg.view_size.to_string(), "--service", &service])
        .args([
            "--autopilot",
            match cfg.flavour {
                Flavour::Px4 => "px4",
                Flavour::Ardupilot => "ardupilot",
            },
        ])
        .args([
            "--drive",
            match cfg.drive {
                Drive::Tracker => "tracker",
                Drive::Setpoints => "setpoints",
            },
        ])
        .args(["--drop-frames", &cfg.drop_frames.to_string()])
        .args(["--frame-delay-ms", &cfg.frame_delay_ms.to_string()])
        .args(["--mavlink-loss", &cfg.mavlink_loss.to_string()])
        .args(["--seed", &(cfg.seed ^ u64::from(route_id)).to_string()])
        // The world stops (landing a vehicle still under external control) and writes its
        // record before the harness's own limit kills what is left.
        .args(["--wall-limit-s", &world_wall_limit(cfg.episode_timeout).as_secs().to_string()])
        .args(["--lockstep-timeout-s", &cfg.lockstep_timeout_s.to_string()])
        .arg("--result")
        .arg(dir.join("world.json"))
        .arg("--progress")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(log("sitl.log")?);
    let mut sitl = Reaped { child: Some(sitl_cmd.spawn().map_err(io_err("starting aerodpo-hil sitl"))?) };
    let (tx, rx) = mpsc::channel::<u32>();
    if let Some(out) = sitl.child.as_mut().and_then(|c| c.stdout.take()) {
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if let Some(step) = serde_json::from_str::<serde_json::Value>(&line)
                    .ok()
                    .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                {
                    let _ = tx.send(step as u32);
                }
            }
        });
    }
    let mut notes = Vec::new();
    let mut fly_cmd = Command::new(&cfg.fly_bin);
    fly_cmd.args(["run", "--fc-clock", "--announce"]);
    if let Some(ms) = cfg.stall_policy_ms {
        fly_cmd.args(["--stall-policy-ms", &ms.to_string(), "--stall-at-step", &cfg.stall_at_step.to_string()]);
        notes.push(format!("runtime policy stalled {ms} ms (wall) on decision {}", cfg.stall_at_step));
    }
    fly_cmd
        .arg("--config")
        .arg(&fly_cfg)
        .arg("--report")
        .arg(dir.join("runtime.json"))
        .stdin(Stdio::null())
        .stdout(log("runtime.out")?)
        .stderr(log("runtime.log")?);
    let mut fly = Reaped { child: Some(fly_cmd.spawn().map_err(io_err("starting aerodpo-fly run"))?) };
    let mut stalled = false;
    let mut killed = false;
    let deadline = t0 + cfg.episode_timeout;
    let mut fly_status = None;
    loop {
        while let Ok(step) = rx.try_recv() {
            if let (Some(k), false) = (cfg.kill_runtime_at_step, killed) {
                if step >= k {
                    fly.kill();
                    killed = true;
                    notes.push(format!("runtime killed after step {step}"));
                }
            }
            if let (Some(ms), false) = (cfg.freeze_runtime_ms, stalled) {
                if step >= cfg.stall_at_step {
                    if let Some(pid) = fly.pid() {
                        signal(pid, libc::SIGSTOP);
                        std::thread::sleep(Duration::from_millis(ms));
                        signal(pid, libc::SIGCONT);
                        notes.push(format!("runtime process frozen {ms} ms (wall) after step {step}"));
                    }
                    stalled = true;
                }
            }
        }
        if fly_status.is_none() {
            fly_status = fly.try_wait();
        }
        if sitl.try_wait().is_some() {
            break;
        }
        if Instant::now() >= deadline {
            notes.push(format!("episode wall-clock limit {:?} reached: processes killed", cfg.episode_timeout));
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // The world has ended: give the runtime a moment to write its log, then make sure.
    if fly_status.is_none() {
        fly_status = fly.wait_timeout(Duration::from_secs(10));
        if fly_status.is_none() {
            notes.push("runtime still running after the world ended: killed".into());
            fly_status = fly.kill();
        }
    }
    sitl.kill();
    Ok(collect(&dir, route_id, fly_status, notes, t0, m))
}

fn plot(
    catalog: &Catalog,
    route: &aerodpo_sim::Route,
    traj: &[aerodpo_core::Pose],
    r: &EpisodeResult,
    dir: &Path,
) -> Result<(), aerodpo_sim::plot::PlotError> {
    aerodpo_sim::plot::plot_episode(&catalog.world(route.map), route, traj, r, dir).map(|_| ())
}
