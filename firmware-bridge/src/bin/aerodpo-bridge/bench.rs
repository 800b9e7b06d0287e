//! `aerodpo-bridge bench`: the setpoint stream's rate and jitter against a loopback
//! flight controller, under optional CPU load.

use aerodpo_bridge::dialect as mav;
use aerodpo_bridge::{Bridge, BridgeConfig, StreamConfig, StreamStatus};
use anyhow::{bail, Result};
use mavlink::{Connectable, MavConnection, MavHeader};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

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

pub(crate) fn bench(
    rate: f64,
    seconds: f64,
    load_threads: usize,
    realtime_priority: Option<u8>,
    json: bool,
) -> Result<()> {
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
