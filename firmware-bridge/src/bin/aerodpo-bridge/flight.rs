//! What the flight commands print and wait for: the origin outcome, readiness, the
//! vehicle's state, and the hold that hands over to the autopilot.

use aerodpo_bridge::{Bridge, FlightMode};
use anyhow::{bail, Result};
use std::time::Duration;

/// Prints what the bridge decided about the EKF origin, if it is worth saying.
pub(crate) fn report_origin(outcome: &aerodpo_bridge::OriginOutcome) {
    if let aerodpo_bridge::OriginOutcome::KeptAutopilot { current, requested } = outcome {
        eprintln!(
            "note: the autopilot already has an EKF origin ({:.7}, {:.7}, {:.1} m) and ignores SET_GPS_GLOBAL_ORIGIN; \
             --origin {:.7},{:.7},{:.1} is not used",
            current.lat_deg, current.lon_deg, current.alt_m, requested.lat_deg, requested.lon_deg, requested.alt_m
        );
    }
}

/// Waits until the autopilot can arm, showing what it still lacks.
pub(crate) fn wait_ready(bridge: &Bridge, timeout_s: f64) -> Result<()> {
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

/// Keeps the stream on its target (the take-off height, the goto point: not wherever the
/// vehicle happens to be) for `secs`, then hands over so that exiting does not trip the
/// offboard-loss failsafe: PX4 switches to AUTO.LOITER; ArduPilot stays in GUIDED, which
/// keeps holding its last position target without a stream.
pub(crate) fn hold_then_hand_over(bridge: &Bridge, stream: &aerodpo_bridge::SetpointStreamer, secs: f64) -> Result<()> {
    std::thread::sleep(Duration::from_secs_f64(secs.max(0.0)));
    if bridge.autopilot() == aerodpo_bridge::Autopilot::Px4 {
        bridge.set_mode(FlightMode::Hold)?;
    }
    stream.pause();
    Ok(())
}

pub(crate) fn report_state(bridge: &Bridge, json: bool, what: &str) -> Result<()> {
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
