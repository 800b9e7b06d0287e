//! `aerodpo-fly run`: fly the mission of a fly.toml.

use aerodpo_bridge::{
    AutopilotChoice, Bridge, BridgeConfig, Clock, ClockChoice, FcClock, Geofence, LinkAddress, WallClock,
};
use aerodpo_runtime::bridge_sink::{BridgeSink, SinkOptions};
use aerodpo_runtime::config::{Autopilot, ClockKind, FlyConfig};
use aerodpo_runtime::decision_loop::{EndReason, LoopError};
use aerodpo_runtime::frames::{FrameSource, IceoryxFrameSource};
use aerodpo_runtime::{run_episode, LlamaPolicy, Observation, Policy, PolicyOutput};
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

#[derive(Args)]
pub(crate) struct RunArgs {
    /// The configuration file.
    #[arg(long)]
    config: PathBuf,
    /// Print the validated configuration as JSON on stdout before flying.
    #[arg(long)]
    json: bool,
    /// Run on the flight controller's clock (its `time_boot_ms`) instead of the wall clock,
    /// whatever `limits.clock` says: the decision deadline, the stall landing, the frame and
    /// settle waits and every rate, timeout and failsafe of the link then follow simulated
    /// time (hardware-in-the-loop worlds running faster or slower than real time).
    #[arg(long)]
    fc_clock: bool,
    /// Fault injection (hardware-in-the-loop tests): decision number `--stall-at-step`
    /// blocks this many ms of wall time before deciding, while the bridge, its setpoint
    /// stream and the loop's watchdog keep running.
    #[arg(long)]
    stall_policy_ms: Option<u64>,
    /// Which decision `--stall-policy-ms` stalls (0-based, counting decisions).
    #[arg(long, default_value_t = 2)]
    stall_at_step: u32,
    /// Announce each motion primitive to the vehicle (MAV_CMD_USER_1) and wait for the
    /// vehicle to report it finished, so a simulated world steps exactly with the policy.
    #[arg(long)]
    announce: bool,
    /// Announce to this component of the vehicle instead of the autopilot (implies
    /// `--announce`): 100 for a world that is the camera behind a real autopilot.
    #[arg(long, value_name = "COMPID")]
    announce_to: Option<u8>,
    /// Before launching, wait up to this many seconds for the autopilot to report it can
    /// arm (a position estimate, pre-arm checks passing), as a real vehicle needs after boot.
    #[arg(long, value_name = "SECONDS")]
    wait_ready: Option<f64>,
    /// Write the flight log (every step, why it ended, frame counters, frame-to-decision
    /// latency, setpoint stream counters) as JSON to this file (written atomically).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Take-off height in m above home (the autopilot's take-off reference; above the local
    /// origin where it reports no home); default: the height the vehicle is at.
    #[arg(long)]
    takeoff_alt: Option<f32>,
    /// Decisions on a grey mosaic right after loading, before connecting to the vehicle, so
    /// that the first decision of the flight is not a cold one (0: none).
    #[arg(long, default_value_t = 2)]
    warmup: usize,
}

pub(crate) fn run(args: RunArgs) -> Result<ExitCode> {
    let path = &args.config;
    let cfg = FlyConfig::load(path)?;
    let mut policy = LlamaPolicy::load(&cfg.model.dir, &cfg.llama_config())
        .with_context(|| format!("loading the model of {}", path.display()))?;
    let view = cfg.camera.view_size;
    let warmup_ms = policy
        .warm_up(args.warmup, view, 2 * view, &cfg.mission.description)
        .context("warming the policy up on a grey mosaic")?;
    if !warmup_ms.is_empty() {
        tracing::info!("warm-up decisions: {warmup_ms:?} ms");
    }
    let clock_kind = if args.fc_clock { ClockKind::FlightController } else { cfg.limits.clock };
    let frames = IceoryxFrameSource::open(&cfg.camera.service, Some(cfg.frame_layout()))?;
    if args.json {
        let v = serde_json::json!({
            "config": path.display().to_string(),
            "model": policy.files().dir.display().to_string(),
            "summary": {
                "architecture": policy.summary().architecture,
                "n_embd": policy.summary().n_embd,
                "projector": policy.summary().projector,
            },
            "threads": policy.threads(),
            "decode": policy.mode(),
            "camera": { "service": frames.service(), "view_size": cfg.camera.view_size, "depth": cfg.camera.depth },
            "mavlink": { "address": cfg.mavlink.address, "autopilot": cfg.mavlink.autopilot, "setpoint_hz": cfg.mavlink.setpoint_hz },
            "mission": { "target_ned": cfg.mission.target_ned, "description": cfg.mission.description },
            "limits": {
                "clock": clock_kind,
                "decision_timeout_ms": cfg.limits.decision_timeout_ms,
                "stall_land_ms": cfg.limits.stall_land_ms,
                "max_steps": cfg.limits.max_steps,
                "max_altitude_m": cfg.limits.max_altitude_m,
                "geofence_radius_m": cfg.limits.geofence_radius_m,
            },
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    }
    let (bcfg, _key_file) = bridge_config(&cfg, &args, clock_kind)?;
    // One clock for the bridge and the decision loop: the loop's deadlines and the link's
    // failsafes then agree on what time it is.
    let clock: Arc<dyn Clock> = match clock_kind {
        ClockKind::FlightController => Arc::new(FcClock::new()),
        ClockKind::Wall => Arc::new(WallClock::new()),
    };
    let bridge = Bridge::connect_with_clock(bcfg, clock.clone())
        .with_context(|| format!("connecting to the flight controller at {}", cfg.mavlink.address))?;
    // The height the vehicle is at, in the take-off's own reference (above home).
    let here = bridge.wait_state(Duration::from_secs(5), |s| s.pose().is_some()).and_then(|s| s.height_m());
    if let Some(secs) = args.wait_ready {
        if !(secs.is_finite() && secs > 0.0) {
            anyhow::bail!("--wait-ready needs a positive number of seconds, got {secs}");
        }
        bridge
            .wait_ready(
                Duration::from_secs_f64(secs),
                |r| tracing::info!(missing = ?r.missing(), "waiting to be ready"),
            )
            .context("waiting for the autopilot to be ready to arm")?;
    }
    let stream = bridge.launch(args.takeoff_alt.or(here)).context("launch (stream, external mode, arm, take-off)")?;
    let announce =
        SinkOptions { announce: args.announce || args.announce_to.is_some(), announce_component: args.announce_to };
    let sink = BridgeSink::new(bridge, stream, announce);
    let mut frames = TimedFrames { inner: frames, latency_ms: Vec::new() };
    let cancel = AtomicBool::new(false);
    let mut policy =
        Stalling { inner: policy, stall: args.stall_policy_ms.map(|ms| (args.stall_at_step, ms)), step: 0 };
    let limits = cfg.loop_limits();
    let result = run_episode(&mut policy, &mut frames, &sink, &sink, &cfg.mission(), &limits, &*clock, &cancel);
    let stream_stats = sink.stream().stats();
    let send_times: Vec<f64> = sink.stream().send_times().iter().map(|t| t.as_secs_f64()).collect();
    let (code, log, error) = match result {
        // The vehicle ended the mission (failsafe, collision, disarm): a flight outcome, not a
        // crash; the log keeps every step flown.
        Ok(r) if r.end == EndReason::VehicleEnded => {
            let e = r.vehicle_error.clone().unwrap_or_default();
            eprintln!("aerodpo-fly: the vehicle ended the mission: {e}");
            (ExitCode::from(EXIT_VEHICLE_ENDED), Some(r), Some(e))
        }
        Ok(r) => (ExitCode::SUCCESS, Some(r), None),
        Err(LoopError::Sink(e)) => {
            eprintln!("aerodpo-fly: the vehicle ended the mission: {e}");
            (ExitCode::from(EXIT_VEHICLE_ENDED), None, Some(e.to_string()))
        }
        Err(e) => return Err(e.into()),
    };
    if let Some(out) = &args.report {
        let v = serde_json::json!({
            "log": log,
            "vehicle_error": error,
            "frames": frames.inner.stats(),
            "frame_to_decision_ms": frames.latency_ms,
            "stream": stream_stats,
            "setpoint_send_times_s": send_times,
            "clock": clock_kind,
            "warmup_ms": warmup_ms,
            "stall_injected": args.stall_policy_ms.map(|ms| serde_json::json!({ "step": args.stall_at_step, "ms": ms })),
        });
        write_atomic(out, serde_json::to_string(&v)?.as_bytes())?;
    }
    sink.close();
    Ok(code)
}

/// Exit status when the vehicle ended the mission (disarmed, left external control).
const EXIT_VEHICLE_ENDED: u8 = 3;

/// The bridge configuration of a fly.toml (and the temporary signing key file it may need).
fn bridge_config(
    cfg: &FlyConfig,
    args: &RunArgs,
    clock: ClockKind,
) -> Result<(BridgeConfig, Option<tempfile_key::KeyFile>)> {
    let address: LinkAddress =
        cfg.mavlink.address.parse().with_context(|| format!("mavlink.address {:?}", cfg.mavlink.address))?;
    let mut b = BridgeConfig::new(address);
    b.system_id = cfg.mavlink.system_id;
    b.component_id = cfg.mavlink.component_id;
    b.autopilot = match cfg.mavlink.autopilot {
        Autopilot::Px4 => AutopilotChoice::Px4,
        Autopilot::Ardupilot => AutopilotChoice::ArduPilot,
    };
    b.clock = match clock {
        ClockKind::FlightController => ClockChoice::FlightController,
        ClockKind::Wall => ClockChoice::Wall,
    };
    b.stream.rate_hz = f64::from(cfg.mavlink.setpoint_hz);
    b.limits.max_altitude_m = cfg.limits.max_altitude_m;
    b.limits.min_altitude_m = 0.1;
    b.limits.geofence =
        Geofence::Cylinder { center_north_m: 0.0, center_east_m: 0.0, radius_m: cfg.limits.geofence_radius_m };
    if args.announce || args.announce_to.is_some() {
        // The announcement is answered when the primitive is finished (up to the world's
        // longest action); wait for that on the vehicle's clock.
        b.confirm_timeout_s = b.confirm_timeout_s.max(cfg.limits.settle_timeout_ms as f64 / 1e3 + 5.0);
    }
    let key = match &cfg.mavlink.signing_key_hex {
        Some(hex) => {
            let k = tempfile_key::KeyFile::write(hex)?;
            b.signing_key_file = Some(k.path.clone());
            Some(k)
        }
        None => None,
    };
    b.validate().context("bridge configuration from the fly.toml")?;
    Ok((b, key))
}

mod tempfile_key {
    //! The bridge reads its signing key from a file: a private one, removed on drop.
    use anyhow::{Context, Result};
    use std::io::Write;
    use std::path::PathBuf;

    pub struct KeyFile {
        pub path: PathBuf,
    }

    impl KeyFile {
        pub fn write(hex: &str) -> Result<KeyFile> {
            use std::os::unix::fs::OpenOptionsExt;
            let path = std::env::temp_dir().join(format!("aerodpo-fly-key-{}", std::process::id()));
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create(true)
                .truncate(true)
                .mode(0o600)
                .open(&path)
                .with_context(|| format!("writing the signing key to {}", path.display()))?;
            f.write_all(hex.as_bytes())?;
            Ok(KeyFile { path })
        }
    }

    impl Drop for KeyFile {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Writes `bytes` to `path` through a temporary file and a rename.
fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// The policy, with an optional injected stall (`--stall-policy-ms`) before one decision.
struct Stalling {
    inner: LlamaPolicy,
    /// (step, wall ms).
    stall: Option<(u32, u64)>,
    step: u32,
}

impl Policy for Stalling {
    type Error = aerodpo_runtime::DecideError;

    fn decide(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, Self::Error> {
        if let Some((at, ms)) = self.stall {
            if self.step == at {
                tracing::warn!(step = at, ms, "injected policy stall");
                std::thread::sleep(Duration::from_millis(ms));
            }
        }
        self.step += 1;
        self.inner.decide(obs)
    }

    fn begin_episode(&mut self) {
        self.step = 0;
        self.inner.begin_episode();
    }
}

/// A frame source that records, per decision, the time from the frame's stamp (wall
/// clock, ns since the Unix epoch, set by the publisher) to the start of the decision.
struct TimedFrames {
    inner: IceoryxFrameSource,
    latency_ms: Vec<f64>,
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

impl FrameSource for TimedFrames {
    fn latest<R>(
        &mut self,
        timeout: Duration,
        f: impl FnOnce(&aerodpo_core::FrameView<'_>) -> R,
    ) -> Result<Option<R>, aerodpo_runtime::frames::FrameSourceError> {
        let lat = &mut self.latency_ms;
        self.inner.latest(timeout, |view| {
            let stamp = view.header().stamp_ns;
            if stamp > 0 {
                lat.push(unix_ns().saturating_sub(stamp) as f64 / 1e6);
            }
            f(view)
        })
    }

    fn stats(&self) -> aerodpo_runtime::FrameStats {
        self.inner.stats()
    }
}
