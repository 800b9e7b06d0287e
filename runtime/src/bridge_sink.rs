//! The decision loop's vehicle side over the firmware bridge: a [`MotionSink`] and
//! [`VehicleStateSource`] backed by [`aerodpo_bridge::Bridge`] and its setpoint stream.
//!
//! Every primitive goes to the stream as [`MotionTarget::Primitive`]; the stream turns it
//! into setpoints at its own rate. With `announce` on (hardware-in-the-loop worlds), the
//! primitive is also announced to the vehicle with [`ANNOUNCE_COMMAND`] so the world can
//! count steps exactly as the policy took them; the vehicle answers `IN_PROGRESS` at once
//! and `ACCEPTED` when the primitive is finished, which is what [`MotionSink::wait_settled`]
//! waits for. Without an announcement, settling is judged from telemetry.

use crate::decision_loop::{MotionSink, SinkError, VehicleState, VehicleStateSource};
use aerodpo_bridge::dialect as mav;
use aerodpo_bridge::{Bridge, FlightMode, MotionTarget, SetpointStreamer};
use aerodpo_core::{wrap_angle, MotionPrimitive, Pose};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The COMMAND_LONG announcing one primitive: params 1–4 the target north, east, down (m)
/// and heading (rad); 5–7 the start north, east, down (m).
pub const ANNOUNCE_COMMAND: mav::MavCmd = mav::MavCmd::MAV_CMD_USER_1;

/// The COMMAND_LONG parameters announcing `m`.
pub fn announce_params(m: &MotionPrimitive) -> [f32; 7] {
    let t = m.target_position;
    let s = m.start.position;
    [t.north, t.east, t.down, m.target_yaw_rad, s.north, s.east, s.down]
}

/// Position error below which telemetry counts as "arrived", m.
const SETTLE_POS_M: f32 = 0.05;
/// Speed below which telemetry counts as "at rest", m/s.
const SETTLE_VEL_MPS: f32 = 0.05;
/// Heading error below which telemetry counts as "turned", rad.
const SETTLE_YAW_RAD: f32 = 0.01;

/// How the sink behaves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SinkOptions {
    /// Announce each primitive with [`ANNOUNCE_COMMAND`] and wait for its completion.
    pub announce: bool,
    /// The component the announcement goes to: `None` the autopilot itself (a world that
    /// is the flight controller); `Some(100)` a world that is the vehicle's camera behind a
    /// real autopilot, which routes the command there.
    pub announce_component: Option<u8>,
}

/// [`MotionSink`] + [`VehicleStateSource`] over a connected, launched bridge.
pub struct BridgeSink {
    bridge: Bridge,
    stream: SetpointStreamer,
    opts: SinkOptions,
    finished: AtomicBool,
    target: Mutex<Option<MotionPrimitive>>,
}

impl std::fmt::Debug for BridgeSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BridgeSink").field("bridge", &self.bridge).field("opts", &self.opts).finish()
    }
}

impl BridgeSink {
    /// Wraps a bridge whose stream is running (see [`Bridge::launch`]).
    pub fn new(bridge: Bridge, stream: SetpointStreamer, opts: SinkOptions) -> Self {
        BridgeSink { bridge, stream, opts, finished: AtomicBool::new(false), target: Mutex::new(None) }
    }

    /// The bridge.
    pub fn bridge(&self) -> &Bridge {
        &self.bridge
    }

    /// The setpoint stream.
    pub fn stream(&self) -> &SetpointStreamer {
        &self.stream
    }

    /// Closes the link (stops the stream and the bridge threads).
    pub fn close(self) {
        self.bridge.close();
    }

    /// Refuses to fly when the vehicle has left external control or disarmed (the
    /// vehicle ended the mission: a failsafe, a collision, an operator).
    fn check_flying(&self) -> Result<(), SinkError> {
        let s = self.bridge.state();
        if !s.armed {
            let why = s.status_texts.last().map(|t| format!(" (vehicle says: {})", t.text)).unwrap_or_default();
            return Err(SinkError(format!("vehicle disarmed{why}")));
        }
        if s.mode != Some(FlightMode::External) {
            let label = s.mode_label.unwrap_or_else(|| "unknown".into());
            return Err(SinkError(format!("vehicle left external control (mode {label})")));
        }
        if self.bridge.fc_lost() {
            return Err(SinkError("flight controller heartbeat lost".into()));
        }
        Ok(())
    }
}

impl MotionSink for BridgeSink {
    fn submit(&self, motion: &MotionPrimitive) -> Result<(), SinkError> {
        self.check_flying()?;
        self.finished.store(false, Ordering::Release);
        *self.target.lock().unwrap_or_else(|p| p.into_inner()) = Some(*motion);
        self.stream.set_target(MotionTarget::Primitive(*motion));
        if self.opts.announce {
            let component = self.opts.announce_component.unwrap_or(self.bridge.target().1);
            let r = self
                .bridge
                .command_to(component, ANNOUNCE_COMMAND, announce_params(motion))
                .map_err(|e| SinkError(format!("announcing the primitive: {e}")))?;
            if r.result == mav::MavResult::MAV_RESULT_ACCEPTED {
                self.finished.store(true, Ordering::Release);
            }
        }
        Ok(())
    }

    fn hold(&self) -> Result<(), SinkError> {
        let s = self.bridge.state();
        if !s.armed {
            // Nothing flies: nothing to hold.
            return Ok(());
        }
        if let Some(mode) = s.mode.filter(|m| *m != FlightMode::External) {
            // The autopilot has taken over (a failsafe's hold or landing, an operator): a hold
            // from here must not override it — a mode switch would abort a failsafe landing.
            tracing::warn!(mode = %mode.label(self.bridge.autopilot()), "not holding: the vehicle is not under external control");
            return Ok(());
        }
        self.bridge.hold().map(|how| tracing::debug!(?how, "holding")).map_err(|e| SinkError(e.to_string()))
    }

    fn land(&self) -> Result<(), SinkError> {
        self.bridge.land().map_err(|e| SinkError(e.to_string()))
    }

    fn wait_settled(&self, timeout: Duration) -> Result<bool, SinkError> {
        if self.finished.load(Ordering::Acquire) {
            return Ok(true);
        }
        let Some(m) = *self.target.lock().unwrap_or_else(|p| p.into_inner()) else { return Ok(true) };
        let start = Instant::now();
        let got = self.bridge.wait_state(timeout, |s| {
            if !s.armed || s.mode != Some(FlightMode::External) {
                return true;
            }
            match (s.pose(), s.velocity) {
                (Some(p), Some(v)) => {
                    (p.position - m.target_position).norm() < SETTLE_POS_M
                        && v.norm() < SETTLE_VEL_MPS
                        && wrap_angle(p.yaw_rad - m.target_yaw_rad).abs() < SETTLE_YAW_RAD
                }
                _ => false,
            }
        });
        tracing::debug!(waited_ms = start.elapsed().as_millis() as u64, settled = got.is_some(), "wait_settled");
        match got {
            Some(s) if s.armed && s.mode == Some(FlightMode::External) => Ok(true),
            Some(_) => self.check_flying().map(|_| false),
            None => Ok(false),
        }
    }
}

impl VehicleStateSource for BridgeSink {
    fn vehicle_state(&self) -> Result<VehicleState, SinkError> {
        let s = self.bridge.state();
        let pose: Pose = s.pose().ok_or_else(|| SinkError("no position from the vehicle yet".into()))?;
        Ok(VehicleState { pose, time_s: self.bridge.clock().now().as_secs_f64() })
    }

    fn link_lost(&self) -> Option<String> {
        self.bridge.fc_lost().then(|| "flight controller heartbeat lost".to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerodpo_core::{Action, Ned};

    #[test]
    fn announce_carries_target_and_start_bit_exactly() {
        let start = Pose { position: Ned::new(1.25, -3.5, -12.0), yaw_rad: 0.3 };
        let m = MotionPrimitive::new(start, &Action { forward_m: 2.0, down_m: -1.0, yaw_rad: 0.1 });
        let p = announce_params(&m);
        assert_eq!(p[0].to_bits(), m.target_position.north.to_bits());
        assert_eq!(p[3].to_bits(), m.target_yaw_rad.to_bits());
        assert_eq!(&p[4..], &[1.25, -3.5, -12.0]);
    }
}
