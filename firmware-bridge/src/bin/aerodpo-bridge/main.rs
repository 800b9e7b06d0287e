//! `aerodpo-bridge`: bench tool for the MAVLink 2 link to PX4 offboard / ArduPilot guided —
//! probe a link, take off, go to a point, hold, land, and measure the setpoint stream.
//!
//! [`link`] holds the link flags every subcommand shares, [`flight`] what the flight
//! commands (take-off, go-to, hold, land) print and wait for, [`probe`] and [`bench`]
//! the two measuring commands.

mod bench;
mod flight;
mod link;
mod probe;

use aerodpo_bridge::MotionTarget;
use aerodpo_core::{Ned, Pose};
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use flight::{hold_then_hand_over, report_origin, report_state, wait_ready};
use link::LinkArgs;
use std::time::Duration;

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

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Probe { link, duration, json } => probe::probe(&link, duration, json),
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
            bench::bench(rate, seconds, load_threads, realtime_priority, json)
        }
    }
}
