//! `aerodpo-bridge probe`: listen to a link and report what the autopilot says.

use super::link::LinkArgs;
use anyhow::Result;
use std::time::{Duration, Instant};

pub(crate) fn probe(link: &LinkArgs, duration: f64, json: bool) -> Result<()> {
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
