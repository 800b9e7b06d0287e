//! `aerodpo-fly`: the onboard AeroDPO policy.
//!
//! * `run --config fly.toml` — fly a mission: camera frames from iceoryx2, the
//!   GGUF policy through llama.cpp, motion targets through the firmware bridge
//!   (MAVLink: connect, stream, OFFBOARD/GUIDED, arm, take-off, then one primitive
//!   per decision; exit status 3 when the vehicle ends the mission itself).
//! * `once --model DIR --image mosaic.png --object "..." --bearing-deg 30` — one
//!   decision with per-stage timings (the debugging tool, like `llama-mtmd-cli`).
//! * `bench --model DIR` — decision latency per stage, plain and fast paths, and
//!   the ratio to a bare llama-cpp-2 `mtmd` loop on the same prompt.

use aerodpo_bridge::{
    AutopilotChoice, Bridge, BridgeConfig, Clock, ClockChoice, FcClock, Geofence, LinkAddress, WallClock,
};
use aerodpo_core::{DirectionHint, UserTurn};
use aerodpo_runtime::bench::run_bench;
use aerodpo_runtime::bridge_sink::{BridgeSink, SinkOptions};
use aerodpo_runtime::config::{Autopilot, ClockKind, FlyConfig};
use aerodpo_runtime::decision_loop::{EndReason, LoopError};
use aerodpo_runtime::frames::{FrameSource, IceoryxFrameSource, PngFrameSource};
use aerodpo_runtime::{
    run_episode, CacheType, DecodeMode, FlashAttention, LlamaConfig, LlamaPolicy, Observation, Policy, PolicyOutput,
};
use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "aerodpo-fly",
    version,
    about = "The onboard AeroDPO policy: llama.cpp over GGUF, iceoryx2 camera frames, motion targets for the flight controller."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Fly the mission of a fly.toml (see configs/fly.example.toml).
    Run(RunArgs),
    /// Decide once on a mosaic PNG and print the decision with per-stage timings.
    Once {
        #[command(flatten)]
        model: ModelArgs,
        /// The mosaic: square views stacked top to bottom (front over down), RGB or RGBA PNG.
        #[arg(long)]
        image: PathBuf,
        /// Object description used in the prompt.
        #[arg(long)]
        object: String,
        /// Body-frame bearing to the target in degrees (positive = right); picks the fuzzy direction.
        #[arg(long, allow_hyphen_values = true)]
        bearing_deg: f64,
        /// Print JSON on stdout instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Measure decision latency (plain and fast paths) against a bare llama-cpp-2 mtmd loop.
    Bench {
        #[command(flatten)]
        model: ModelArgs,
        /// Observations measured (seeded synthetic mosaics, hints and descriptions).
        #[arg(long, default_value_t = 100)]
        n: usize,
        /// Observations run first and not measured.
        #[arg(long, default_value_t = 5)]
        warmup: usize,
        /// View size in px (the mosaic is VIEW × 2·VIEW); default: the model card's mosaic, else 96.
        #[arg(long)]
        view: Option<u32>,
        /// Seed of the synthetic observations.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print JSON on stdout instead of text.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
struct RunArgs {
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

#[derive(Args)]
struct ModelArgs {
    /// Model directory: model.gguf, mmproj.gguf, optional adapter*.gguf and model.toml.
    #[arg(long)]
    model: PathBuf,
    /// Decoder threads (default: physical cores).
    #[arg(long)]
    threads: Option<u32>,
    /// Prompt threads (default: physical cores).
    #[arg(long)]
    threads_batch: Option<u32>,
    /// Layers offloaded to the GPU (needs a `cuda` build).
    #[arg(long, default_value_t = 0)]
    gpu_layers: u32,
    /// Context size in tokens (capped at the model's trained context). The prompt at
    /// 384 px views (2304 image tokens) needs more than the default.
    #[arg(long, default_value_t = LlamaConfig::default().n_ctx)]
    context: u32,
    /// LoRA scale for one adapter file, NAME=SCALE (repeatable; default 1.0).
    #[arg(long, value_parser = parse_scale)]
    adapter_scale: Vec<(String, f32)>,
    /// Use the plain decoding path instead of the fast one (`once` only).
    #[arg(long)]
    plain: bool,
    /// Fast path: decode forced tokens (the separators) in one call with the token before
    /// them (true) or one call per token (false). Default: true with GPU layers, false on
    /// the CPU, where ggml's kernels for 2-row batches cost more than two 1-row calls.
    #[arg(long)]
    batch_forced: Option<bool>,
    /// Fast path: distinct earlier actions kept as drafts for the next one (0 = none).
    /// A draft is decoded in one call and kept as far as greedy decoding confirms it.
    #[arg(long, default_value_t = LlamaConfig::default().action_drafts)]
    action_drafts: usize,
    /// Flash attention in the decoder (auto: where the backend has the kernel).
    #[arg(long, value_enum, default_value = "auto")]
    flash_attn: FlashAttention,
    /// Element type of the K cache.
    #[arg(long, value_enum, default_value = "f16")]
    cache_type_k: CacheType,
    /// Element type of the V cache (quantized types need flash attention).
    #[arg(long, value_enum, default_value = "f16")]
    cache_type_v: CacheType,
    /// Fast path: the image, the text after it and the draft in one decoder call
    /// where that is exact (false: the image in one call, the text in another).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    merge_image_text: bool,
}

fn parse_scale(s: &str) -> Result<(String, f32), String> {
    let (n, v) = s.split_once('=').ok_or_else(|| format!("{s:?} is not NAME=SCALE"))?;
    let v: f32 = v.parse().map_err(|_| format!("{v:?} is not a number"))?;
    if !v.is_finite() {
        return Err(format!("{v} is not finite"));
    }
    Ok((n.to_string(), v))
}

impl ModelArgs {
    fn config(&self) -> LlamaConfig {
        LlamaConfig {
            n_threads: self.threads,
            n_threads_batch: self.threads_batch,
            n_gpu_layers: self.gpu_layers,
            n_ctx: self.context,
            adapter_scales: self.adapter_scale.iter().cloned().collect::<BTreeMap<_, _>>(),
            mode: if self.plain { DecodeMode::Plain } else { DecodeMode::Fast },
            batch_forced: self.batch_forced,
            action_drafts: self.action_drafts,
            flash_attn: self.flash_attn,
            cache_type_k: self.cache_type_k,
            cache_type_v: self.cache_type_v,
            merge_image_text: self.merge_image_text,
            ..LlamaConfig::default()
        }
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    // iceoryx2 reports a missing config file as a warning; only errors matter here
    // (override with IOX2_LOG_LEVEL).
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let cli = Cli::parse();
    match real_main(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("aerodpo-fly: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn real_main(cli: Cli) -> Result<ExitCode> {
    match cli.cmd {
        Cmd::Run(args) => run(args),
        Cmd::Once { model, image, object, bearing_deg, json } => once(model, image, object, bearing_deg, json),
        Cmd::Bench { model, n, warmup, view, seed, json } => bench(model, n, warmup, view, seed, json),
    }
}

fn run(args: RunArgs) -> Result<ExitCode> {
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

fn once(model: ModelArgs, image: PathBuf, object: String, bearing_deg: f64, json: bool) -> Result<ExitCode> {
    let mut src = PngFrameSource::open(&image)?;
    let hint = DirectionHint::from_bearing_deg(bearing_deg)?;
    let turn = UserTurn::new(hint, &object)?;
    let mut policy = LlamaPolicy::load(&model.model, &model.config())?;
    let out = src
        .latest(Duration::ZERO, |view| {
            let obs = Observation::from_frame(view, &turn);
            policy.decide(&obs)
        })?
        .ok_or_else(|| anyhow!("{} yielded no frame", image.display()))??;
    let a = out.decision.action();
    let pieces: Vec<String> =
        policy.last_tokens().iter().map(|&t| String::from_utf8_lossy(&policy.piece(t)).into_owned()).collect();
    if json {
        let v = serde_json::json!({
            "decision": out.decision.to_string(),
            "bins": out.decision.bins,
            "land": out.decision.land,
            "stop": out.decision.is_stop(),
            "action": a,
            "hint": hint.text().trim_end(),
            "tokens": policy.last_tokens().to_vec(),
            "pieces": pieces,
            "timings_ms": out.timings,
            "prompt_tokens": out.prompt_tokens,
            "generated_tokens": out.generated_tokens,
            "decode_calls": out.decode_calls,
            "drafted_tokens": out.drafted_tokens,
            "accepted_draft_tokens": out.accepted_draft_tokens,
            "decode": policy.mode(),
            "threads": policy.threads(),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let t = out.timings;
        println!("decision  {}", out.decision);
        println!(
            "action    forward {:.2} m, down {:.2} m, yaw {:.3} rad{}",
            a.forward_m,
            a.down_m,
            a.yaw_rad,
            if out.decision.is_stop() { " (stop)" } else { "" }
        );
        println!("hint      {:?}", hint.text());
        println!("tokens    {pieces:?}");
        println!(
            "timings   tokenize {:.2} ms, encode {:.2} ms, prefill {:.2} ms, decode {:.2} ms, total {:.2} ms",
            t.tokenize_ms, t.encode_ms, t.prefill_ms, t.decode_ms, t.total_ms
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn bench(model: ModelArgs, n: usize, warmup: usize, view: Option<u32>, seed: u64, json: bool) -> Result<ExitCode> {
    if model.plain {
        bail!("--plain has no meaning for bench: it measures both paths");
    }
    let files = aerodpo_runtime::ModelFiles::discover(&model.model, &BTreeMap::new())?;
    let view = view.or_else(|| files.card.as_ref().and_then(|c| c.mosaic).map(|[w, _]| w)).unwrap_or(96);
    if view == 0 || view > aerodpo_core::frame::MAX_VIEW_SIZE {
        bail!("--view {view} is outside 1..={}", aerodpo_core::frame::MAX_VIEW_SIZE);
    }
    let bar = indicatif::ProgressBar::new((n + warmup) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {elapsed}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_prefix("bench");
    let r = run_bench(&model.model, &model.config(), n, warmup, view, seed, |i, _| bar.set_position(i as u64))?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        let row = |name: &str, q: &aerodpo_runtime::bench::StageQuantiles| {
            println!(
                "{name:<6} total {:>7.3} / {:>7.3}  tokenize {:>6.3} / {:>6.3}  encode {:>6.3} / {:>6.3}  prefill {:>6.3} / {:>6.3}  decode {:>6.3} / {:>6.3}",
                q.total_ms.median, q.total_ms.p90, q.tokenize_ms.median, q.tokenize_ms.p90, q.encode_ms.median,
                q.encode_ms.p90, q.prefill_ms.median, q.prefill_ms.p90, q.decode_ms.median, q.decode_ms.p90
            )
        };
        println!(
            "{} observations of {}×{} px, threads {:?}, flash attention {:?}, KV cache {}/{}, image + text {} (ms, median / p90)",
            r.observations,
            r.mosaic[0],
            r.mosaic[1],
            r.threads,
            r.flash_attn,
            r.kv_cache[0],
            r.kv_cache[1],
            if r.merged_image_text { "in one call" } else { "in two calls" }
        );
        row("plain", &r.plain);
        row("fast", &r.fast);
        println!(
            "bare   total {:>7.3} / {:>7.3}  tokenize {:>6.3} / {:>6.3}  eval {:>6.3} / {:>6.3}  decode {:>6.3} / {:>6.3}",
            r.bare.total_ms.median, r.bare.total_ms.p90, r.bare.tokenize_ms.median, r.bare.tokenize_ms.p90,
            r.bare.eval_ms.median, r.bare.eval_ms.p90, r.bare.decode_ms.median, r.bare.decode_ms.p90
        );
        println!(
            "runtime / bare: plain {:.3} [{:.3}, {:.3}], fast {:.3} [{:.3}, {:.3}] (95 % bootstrap; floor {:.3}: encode + prefill only); fast == plain on {:.1}%",
            r.ratio_plain,
            r.ratio_plain_ci95[0],
            r.ratio_plain_ci95[1],
            r.ratio_fast,
            r.ratio_fast_ci95[0],
            r.ratio_fast_ci95[1],
            r.ratio_fast_floor,
            100.0 * r.agreement
        );
        println!(
            "decoder calls per decision: plain {:.2}, fast {:.2}; {:.2} action tokens; bare greedy == runtime tokens on {:.1}%",
            r.mean_decode_calls[0],
            r.mean_decode_calls[1],
            r.mean_tokens,
            100.0 * r.bare_greedy_agreement
        );
        println!(
            "fast path drafts: {:.2} tokens decoded, {:.2} kept per decision",
            r.mean_drafted_tokens, r.mean_accepted_draft_tokens
        );
    }
    Ok(ExitCode::SUCCESS)
}
