//! `aerodpo-bridge`: bench tool for the MAVLink 2 link to PX4 offboard / ArduPilot guided —
//! probe a link, take off, go to a point, hold, land, and measure the setpoint stream.

use aerodpo_bridge::dialect as mav;
use aerodpo_bridge::{
    AutopilotChoice, Bridge, BridgeConfig, FlightMode, GeoPoint, LinkAddress, MotionTarget, StreamConfig, StreamStatus,
};
use aerodpo_core::{Ned, Pose};
use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use mavlink::{Connectable, MavConnection, MavHeader};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(
    name = "aerodpo-bridge",
    version,
    about = "MAVLink 2 bridge to PX4 OFFBOARD / ArduPilot GUIDED: probe a link, take off, go to a point, hold, land, benchmark the setpoint stream.",
    long_about = "MAVLink 2 bridge to PX4 OFFBOARD / ArduPilot GUIDED, for bench tests on a real vehicle or SITL.\n\n\
ADDR is udpin:HOST:PORT (listen, e.g. udpin:0.0.0.0:14540 for PX4 SITL), udpout:HOST:PORT, \
tcpin:HOST:PORT, tcpout:HOST:PORT (e.g. tcpout:127.0.0.1:5760 for ArduPilot SITL) or serial:DEVICE:BAUD.\n\n\
Logs go to stderr (RUST_LOG=info for more); results go to stdout."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Connect, listen for a while and report autopilot, mode, armed state, position and message rates.
    Probe {
        #[command(flatten)]
        link: LinkArgs,
        /// Seconds to listen after the first heartbeat (rates are measured over this time).
        #[arg(long, default_value_t = 3.0)]
        duration: f64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Run the flavour's launch sequence (stream, OFFBOARD/GUIDED, arm, climb) and hold.
    Takeoff {
        #[command(flatten)]
        link: LinkArgs,
        /// Take-off height above home, m (the autopilot's take-off reference; above the EKF
        /// origin where it reports no home). Default: the config's `takeoff_altitude_m`.
        #[arg(long)]
        alt: Option<f32>,
        /// First wait until the autopilot reports it can arm (position estimate, pre-arm
        /// checks), with progress, for at most TIMEOUT seconds (default 120); otherwise
        /// name what it still lacks.
        #[arg(long, value_name = "TIMEOUT", num_args = 0..=1, default_missing_value = "120")]
        wait_ready: Option<f64>,
        /// Seconds to keep holding with the stream before handing over to the autopilot's hold and exiting.
        #[arg(long, default_value_t = 5.0)]
        hold_for: f64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Fly to a local NED point (vehicle already armed in OFFBOARD/GUIDED, or use --launch).
    Goto {
        #[command(flatten)]
        link: LinkArgs,
        /// North of the local origin, m.
        #[arg(long, allow_hyphen_values = true)]
        north: f32,
        /// East of the local origin, m.
        #[arg(long, allow_hyphen_values = true)]
        east: f32,
        /// Altitude above the local origin, m (positive up).
        #[arg(long)]
        alt: f32,
        /// Heading, degrees clockwise from north (default: keep the current one).
        #[arg(long, allow_hyphen_values = true)]
        yaw_deg: Option<f32>,
        /// Take off first (full launch sequence) if not already flying under the bridge.
        #[arg(long)]
        launch: bool,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 60.0)]
        timeout: f64,
        /// Seconds to keep holding at the point before handing over to the autopilot's hold.
        #[arg(long, default_value_t = 2.0)]
        hold_for: f64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Hold where the vehicle is, whatever the sticks say: ArduPilot GUIDED with a position
    /// target at the current position (config `hold = "autopilot"`: BRAKE), PX4 AUTO.LOITER.
    /// Never ArduPilot LOITER, whose climb follows the throttle stick.
    Hold {
        #[command(flatten)]
        link: LinkArgs,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Land where the vehicle is (PX4 AUTO.LAND, ArduPilot LAND).
    Land {
        #[command(flatten)]
        link: LinkArgs,
        /// Wait until the autopilot reports disarmed (touchdown).
        #[arg(long)]
        wait: bool,
        /// Give up waiting after this many seconds.
        #[arg(long, default_value_t = 60.0)]
        timeout: f64,
    },
    /// Measure the setpoint stream (rate, inter-send jitter) against an in-process loopback
    /// flight controller while other threads saturate CPU cores.
    Bench {
        /// Stream rate, Hz (at most 50).
        #[arg(long, default_value_t = 50.0)]
        rate: f64,
        /// Seconds to measure.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Busy threads competing for the CPU while measuring.
        #[arg(long, default_value_t = 1)]
        load_threads: usize,
        /// Run the stream thread under SCHED_FIFO at this priority (1-99; needs CAP_SYS_NICE).
        #[arg(long)]
        realtime_priority: Option<u8>,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum Flavour {
    /// Detect from the heartbeat.
    Auto,
    /// PX4 (OFFBOARD).
    Px4,
    /// ArduPilot Copter (GUIDED).
    Ardupilot,
}

#[derive(Args)]
struct LinkArgs {
    /// Flight-controller address (see --help).
    addr: String,
    /// TOML configuration (limits, stream rate, timeouts, EKF origin, ...); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Which autopilot to expect.
    #[arg(long, value_enum, default_value_t = Flavour::Auto)]
    flavour: Flavour,
    /// MAVLink 2 signing key file (32 raw bytes or 64 hex digits); unsigned frames are then rejected.
    #[arg(long)]
    signing_key: Option<PathBuf>,
    /// Signing link id.
    #[arg(long, default_value_t = 0)]
    link_id: u8,
    /// Our system id.
    #[arg(long)]
    sysid: Option<u8>,
    /// Our component id (191 = onboard computer).
    #[arg(long)]
    compid: Option<u8>,
    /// Seconds to wait for the first flight-controller heartbeat.
    #[arg(long)]
    connect_timeout: Option<f64>,
    /// EKF origin for ArduPilot without GPS: LAT,LON,ALT (degrees, degrees, m AMSL).
    #[arg(long, value_parser = parse_origin, allow_hyphen_values = true)]
    origin: Option<GeoPoint>,
}

fn parse_origin(s: &str) -> Result<GeoPoint, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|_| format!("`{x}` is not a number")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [lat, lon, alt] => Ok(GeoPoint { lat_deg: *lat, lon_deg: *lon, alt_m: *alt }),
        _ => Err(format!("expected LAT,LON,ALT, got {} values", v.len())),
    }
}

impl LinkArgs {
    fn config(&self) -> Result<BridgeConfig> {
        let addr: LinkAddress = self.addr.parse()?;
        let mut c = match &self.config {
            Some(p) => {
                let mut c = BridgeConfig::from_toml_file(p)?;
                c.address = addr;
                c
            }
            None => BridgeConfig::new(addr),
        };
        c.autopilot = match self.flavour {
            Flavour::Auto => c.autopilot,
            Flavour::Px4 => AutopilotChoice::Px4,
            Flavour::Ardupilot => AutopilotChoice::ArduPilot,
        };
        if let Some(k) = &self.signing_key {
            c.signing_key_file = Some(k.clone());
            c.signing_link_id = self.link_id;
        }
        if let Some(s) = self.sysid {
            c.system_id = s;
        }
        if let Some(s) = self.compid {
            c.component_id = s;
        }
        if let Some(t) = self.connect_timeout {
            c.connect_timeout_s = t;
        }
        if self.origin.is_some() {
            c.ekf_origin = self.origin;
        }
        c.validate()?;
        Ok(c)
    }

    fn connect(&self) -> Result<Bridge> {
        let c = self.config()?;
        let addr = c.address.to_string();
        Bridge::connect(c).with_context(|| format!("connecting to {addr}"))
    }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .init();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("aerodpo-bridge: {}", error_chain(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The error and its causes as one line, each text once: an error whose message already
/// quotes its cause (`take-off: arming: …`) does not repeat it.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// Prints what the bridge decided about the EKF origin, if it is worth saying.
fn report_origin(outcome: &aerodpo_bridge::OriginOutcome) {
    if let aerodpo_bridge::OriginOutcome::KeptAutopilot { current, requested } = outcome {
        eprintln!(
            "note: the autopilot already has an EKF origin ({:.7}, {:.7}, {:.1} m) and ignores SET_GPS_GLOBAL_ORIGIN; \
             --origin {:.7},{:.7},{:.1} is not used",
            current.lat_deg, current.lon_deg, current.alt_m, requested.lat_deg, requested.lon_deg, requested.alt_m
        );
    }
}

/// Waits until the autopilot can arm, showing what it still lacks.
fn wait_ready(bridge: &Bridge, timeout_s: f64) -> Result<()> {
    if !(timeout_s.is_finite() && timeout_s > 0.0) {
        bail!("--wait-ready needs a positive number of seconds, got {timeout_s}");
    }
    let pb = indicatif::ProgressBar::new_spinner();
    pb.enable_steady_tick(Duration::from_millis(200));
    pb.set_message("waiting for the autopilot to be ready to arm");
    let r = bridge.wait_ready(Duration::from_secs_f64(timeout_s), |r| {
        let missing = r.missing();
        if missing.is_empty() {
            pb.set_message("ready to arm");
        } else {
            pb.set_message(format!("waiting: {}", missing.join("; ")));
        }
    });
    pb.finish_and_clear();
    let r = r?;
    eprintln!("ready to arm (EKF flags {:#06x})", r.ekf_flags.unwrap_or(0));
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Probe { link, duration, json } => probe(&link, duration, json),
        Cmd::Takeoff { link, alt, wait_ready: ready, hold_for, json } => {
            let bridge = link.connect()?;
            if let Some(t) = ready {
                wait_ready(&bridge, t)?;
            }
            report_origin(&bridge.ensure_origin()?);
            let stream = bridge.launch(alt)?;
            hold_then_hand_over(&bridge, &stream, hold_for)?;
            report_state(&bridge, json, "took off")
        }
        Cmd::Goto { link, north, east, alt, yaw_deg, launch, timeout, hold_for, json } => {
            let bridge = link.connect()?;
            let stream = if launch {
                bridge.launch(None)?
            } else {
                let s = bridge.start_streaming(bridge.config().stream)?;
                bridge.engage()?;
                if !bridge.state().armed {
                    bail!("vehicle is not armed: use --launch to take off first");
                }
                s
            };
            let here = bridge.state().pose().context("no position")?;
            let goal = Pose {
                position: Ned::new(north, east, -alt),
                yaw_rad: yaw_deg.map(f32::to_radians).unwrap_or(here.yaw_rad),
            };
            // The limiter moves the setpoint towards the goal at the speed limits.
            stream.set_target(MotionTarget::HoldAt(goal));
            let clamped = bridge.config().limits.project(goal.position);
            let reached = bridge.wait_state(Duration::from_secs_f64(timeout), |s| {
                s.position.is_some_and(|p| (p - clamped).norm() < 0.5)
            });
            if reached.is_none() {
                stream.hold();
                bail!("did not reach {clamped:?} within {timeout} s (holding where it is)");
            }
            hold_then_hand_over(&bridge, &stream, hold_for)?;
            report_state(&bridge, json, "reached")
        }
        Cmd::Hold { link, json } => {
            let bridge = link.connect()?;
            let how = bridge.hold()?;
            let s = bridge.state();
            let mode = s.mode_label.clone().unwrap_or_default();
            if json {
                println!(
                    "{}",
                    serde_json::json!({ "hold": how, "mode": mode, "position": s.position, "height_m": s.height_m() })
                );
            } else {
                let what = match how {
                    aerodpo_bridge::HoldHow::Stream => "the setpoint stream holds the current position",
                    aerodpo_bridge::HoldHow::PositionTarget => "a position target at the current position",
                    aerodpo_bridge::HoldHow::AutopilotMode => "the autopilot's own hold",
                };
                eprintln!("holding in {mode}: {what} (height {:.2} m)", s.height_m().unwrap_or(f32::NAN));
            }
            Ok(())
        }
        Cmd::Land { link, wait, timeout } => {
            let bridge = link.connect()?;
            bridge.land()?;
            if wait && bridge.wait_state(Duration::from_secs_f64(timeout), |s| !s.armed).is_none() {
                bail!("still armed after {timeout} s");
            }
            eprintln!("landing");
            Ok(())
        }
        Cmd::Bench { rate, seconds, load_threads, realtime_priority, json } => {
            bench(rate, seconds, load_threads, realtime_priority, json)
        }
    }
}

/// Keeps the stream on its target (the take-off height, the goto point: not wherever the
/// vehicle happens to be) for `secs`, then hands over so that exiting does not trip the
/// offboard-loss failsafe: PX4 switches to AUTO.LOITER; ArduPilot stays in GUIDED, which
/// keeps holding its last position target without a stream.
fn hold_then_hand_over(bridge: &Bridge, stream: &aerodpo_bridge::SetpointStreamer, secs: f64) -> Result<()> {
    std::thread::sleep(Duration::from_secs_f64(secs.max(0.0)));
    if bridge.autopilot() == aerodpo_bridge::Autopilot::Px4 {
        bridge.set_mode(FlightMode::Hold)?;
    }
    stream.pause();
    Ok(())
}

fn report_state(bridge: &Bridge, json: bool, what: &str) -> Result<()> {
    let s = bridge.state();
    if json {
        let mut v = serde_json::to_value(&s)?;
        v["height_m"] = serde_json::json!(s.height_m());
        println!("{v}");
    } else {
        println!(
            "{what}: mode {} armed {} position {:?} height {:.2} m above {}",
            s.mode_label.clone().unwrap_or_default(),
            s.armed,
            s.position.unwrap_or_default(),
            s.height_m().unwrap_or(f32::NAN),
            if s.home.is_some() { "home" } else { "the EKF origin" }
        );
    }
    Ok(())
}

fn probe(link: &LinkArgs, duration: f64, json: bool) -> Result<()> {
    let bridge = link.connect()?;
    let pb = indicatif::ProgressBar::new((duration * 10.0) as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template("{msg} {bar:30} {elapsed}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    pb.set_message("listening");
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < duration {
        std::thread::sleep(Duration::from_millis(100));
        pb.inc(1);
    }
    pb.finish_and_clear();
    let s = bridge.state();
    let counts = bridge.message_counts();
    // A rate needs a stream: one-off and event messages (COMMAND_ACK, GPS_GLOBAL_ORIGIN, …)
    // are reported as seen, with when.
    let rates: serde_json::Map<String, serde_json::Value> = counts
        .values()
        .filter_map(|c| c.rate_hz().map(|r| (c.name.to_string(), serde_json::json!((r * 100.0).round() / 100.0))))
        .collect();
    let t0 = counts.values().map(|c| c.first_s).fold(f64::INFINITY, f64::min);
    let seen: serde_json::Map<String, serde_json::Value> = counts
        .values()
        .filter(|c| c.rate_hz().is_none())
        .map(|c| {
            let r3 = |x: f64| ((x - t0) * 1000.0).round() / 1000.0;
            (
                c.name.to_string(),
                serde_json::json!({ "count": c.count, "first_s": r3(c.first_s), "last_s": r3(c.last_s) }),
            )
        })
        .collect();
    let (sys, comp) = bridge.target();
    let out = serde_json::json!({
        "address": link.addr,
        "autopilot": bridge.autopilot(),
        "system_id": sys,
        "component_id": comp,
        "mode": s.mode_label,
        "custom_mode": s.custom_mode,
        "armed": s.armed,
        "system_status": s.system_status,
        "position": s.position,
        "velocity": s.velocity,
        "attitude": s.attitude,
        "fc_time_boot_ms": s.fc_time_boot_ms,
        "battery_voltage_v": s.battery_voltage_v,
        "battery_remaining_pct": s.battery_remaining_pct,
        "ekf_origin": s.ekf_origin,
        "status_texts": s.status_texts,
        "message_rates_hz": rates,
        "messages_seen": seen,
        "home": s.home,
        "height_m": s.height_m(),
        "ekf_flags": s.ekf_flags,
        "readiness": aerodpo_bridge::Readiness::of(&s),
        "bad_frames": bridge.bad_frames(),
        "fc_lost": bridge.fc_lost(),
        "listened_s": duration,
    });
    if json {
        println!("{out}");
    } else {
        println!("autopilot   {} (system {sys}, component {comp})", bridge.autopilot());
        println!("mode        {}  armed {}", s.mode_label.unwrap_or_default(), s.armed);
        println!("position    {:?}", s.position);
        println!("attitude    {:?}", s.attitude);
        for (name, r) in out["message_rates_hz"].as_object().into_iter().flatten() {
            println!("  {name:<28} {r} Hz");
        }
        for (name, v) in out["messages_seen"].as_object().into_iter().flatten() {
            match v["count"].as_u64() {
                Some(1) => println!("  {name:<28} seen once at {} s", v["first_s"]),
                n => println!("  {name:<28} seen {} times, {}–{} s", n.unwrap_or(0), v["first_s"], v["last_s"]),
            }
        }
    }
    Ok(())
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn jitter_stats(times: &[f64], period: f64) -> serde_json::Value {
    let mut j: Vec<f64> = times.windows(2).map(|w| ((w[1] - w[0]) - period).abs() * 1e3).collect();
    j.sort_by(|a, b| a.total_cmp(b));
    serde_json::json!({
        "p50": percentile(&j, 0.5),
        "p99": percentile(&j, 0.99),
        "max": j.last().copied().unwrap_or(0.0),
        "samples": j.len(),
    })
}

/// A minimal flight controller on loopback: heartbeats and position so the bridge connects
/// and streams; it records when each setpoint arrives.
fn loopback_fc(stop: Arc<AtomicBool>) -> Result<(u16, std::thread::JoinHandle<Vec<f64>>)> {
    let sock = std::net::UdpSocket::bind("127.0.0.1:0")?;
    let port = sock.local_addr()?.port();
    sock.set_read_timeout(Some(Duration::from_millis(5)))?;
    let conn = mavlink::UdpConfig::from_socket(sock, mavlink::UdpMode::Udpin)?.connect::<mav::MavMessage>()?;
    let h = std::thread::spawn(move || {
        let header = MavHeader { system_id: 1, component_id: 1, sequence: 0 };
        let t0 = Instant::now();
        let mut arrivals = Vec::with_capacity(8192);
        let mut last_tel = t0 - Duration::from_secs(1);
        let hb = mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
            custom_mode: 0x60000,
            mavtype: mav::MavType::MAV_TYPE_QUADROTOR,
            autopilot: mav::MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: mav::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: mav::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        while !stop.load(Ordering::Acquire) {
            if let Ok((_, mav::MavMessage::SET_POSITION_TARGET_LOCAL_NED(_))) = conn.recv() {
                arrivals.push(t0.elapsed().as_secs_f64());
            }
            if last_tel.elapsed() >= Duration::from_millis(100) {
                last_tel = Instant::now();
                let ms = t0.elapsed().as_millis() as u32;
                let _ = conn.send(&header, &hb);
                let _ = conn.send(
                    &header,
                    &mav::MavMessage::LOCAL_POSITION_NED(mav::LOCAL_POSITION_NED_DATA {
                        time_boot_ms: ms,
                        z: -5.0,
                        ..Default::default()
                    }),
                );
                let _ = conn.send(
                    &header,
                    &mav::MavMessage::ATTITUDE(mav::ATTITUDE_DATA { time_boot_ms: ms, ..Default::default() }),
                );
            }
        }
        arrivals
    });
    Ok((port, h))
}

fn bench(rate: f64, seconds: f64, load_threads: usize, realtime_priority: Option<u8>, json: bool) -> Result<()> {
    if !(rate > 2.0 && rate <= 50.0) {
        bail!("--rate must be above 2 and at most 50 Hz, got {rate}");
    }
    if !(seconds > 0.5 && seconds < 3600.0) {
        bail!("--seconds must be between 0.5 and 3600, got {seconds}");
    }
    let stop = Arc::new(AtomicBool::new(false));
    let (port, fc) = loopback_fc(stop.clone())?;
    let mut cfg = BridgeConfig::new(format!("udpout:127.0.0.1:{port}").parse()?);
    cfg.stream = StreamConfig { rate_hz: rate, decision_timeout_s: seconds + 10.0, realtime_priority };
    let bridge = Bridge::connect(cfg)?;
    let stream = bridge.start_streaming(bridge.config().stream)?;
    // Competing load: each thread spins a core flat out.
    let load_stop = Arc::new(AtomicBool::new(false));
    let loads: Vec<_> = (0..load_threads)
        .map(|_| {
            let s = load_stop.clone();
            std::thread::spawn(move || {
                let mut x = 1u64;
                while !s.load(Ordering::Relaxed) {
                    for _ in 0..10_000 {
                        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                    }
                }
                x
            })
        })
        .collect();
    // Skip the first half second (thread start-up), then measure.
    std::thread::sleep(Duration::from_millis(500));
    let t_begin = bridge.clock().now();
    let pb = indicatif::ProgressBar::new((seconds * 10.0) as u64);
    pb.set_message(format!("streaming at {rate} Hz with {load_threads} busy thread(s)"));
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        std::thread::sleep(Duration::from_millis(100));
        pb.inc(1);
    }
    pb.finish_and_clear();
    let t_end = bridge.clock().now();
    let status = stream.status();
    let realtime = stream.stats().realtime;
    load_stop.store(true, Ordering::Relaxed);
    for l in loads {
        let _ = l.join();
    }
    let sends: Vec<f64> =
        stream.send_times().into_iter().filter(|t| *t >= t_begin && *t <= t_end).map(|t| t.as_secs_f64()).collect();
    stream.stop();
    drop(bridge);
    stop.store(true, Ordering::Release);
    let arrivals = fc.join().unwrap_or_default();
    let arrivals: Vec<f64> = arrivals.iter().copied().skip_while(|t| *t < 0.5).collect();
    let period = 1.0 / rate;
    let measured_rate =
        if sends.len() >= 2 { (sends.len() - 1) as f64 / (sends[sends.len() - 1] - sends[0]) } else { 0.0 };
    let send_j = jitter_stats(&sends, period);
    let recv_j = jitter_stats(&arrivals, period);
    let p99 = send_j["p99"].as_f64().unwrap_or(f64::INFINITY);
    let out = serde_json::json!({
        "bench": "setpoint_stream",
        "target_rate_hz": rate,
        "measured_rate_hz": measured_rate,
        "sent": sends.len(),
        "seconds": seconds,
        "load_threads": load_threads,
        "realtime_priority": realtime_priority,
        "realtime_granted": realtime,
        "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "send_jitter_ms": send_j,
        "receive_jitter_ms": recv_j,
        "stream_status": format!("{status:?}"),
        "goal": "50 Hz with p99 inter-send jitter < 5 ms",
        "meets_goal": (measured_rate - rate).abs() < 0.5 && p99 < 5.0 && status == StreamStatus::Sending,
    });
    if json {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}
