//! The bridge's errors: each names the command, mode or step that failed and why.

use crate::config::{ConfigError, SigningKeyError};
use crate::flavour::{Autopilot, FlightMode};
use crate::link::LinkError;
use crate::streamer::StreamStatus;
use mavlink::dialects::ardupilotmega as mav;
use std::time::Duration;

/// Why [`crate::Bridge::connect`] failed.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The signing key could not be loaded.
    #[error(transparent)]
    SigningKey(#[from] SigningKeyError),
    /// The transport could not be opened.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// No flight-controller HEARTBEAT within the connect timeout (with signing on, also the
    /// symptom of a wrong key or an unsigned peer).
    #[error("no flight-controller HEARTBEAT on {address} within {waited:?}{hint}")]
    NoHeartbeat {
        /// The address.
        address: String,
        /// How long we waited (wall clock).
        waited: Duration,
        /// Extra hint (signing).
        hint: &'static str,
    },
    /// The autopilot is not one this bridge flies.
    #[error("flight controller {system_id}/{component_id} announces autopilot {raw}, which is neither PX4 (12) nor ArduPilot (3)")]
    UnsupportedAutopilot {
        /// System id.
        system_id: u8,
        /// Component id.
        component_id: u8,
        /// `MAV_AUTOPILOT` value.
        raw: u8,
    },
    /// The configuration asked for another flavour.
    #[error("configured for {wanted} but the flight controller is {found}")]
    FlavourMismatch {
        /// Configured.
        wanted: Autopilot,
        /// Found.
        found: Autopilot,
    },
    /// A thread could not be started.
    #[error("starting the {what} thread: {source}")]
    Thread {
        /// Which thread.
        what: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Why a command failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// The autopilot answered with a final refusal (or kept rejecting temporarily).
    #[error("{command:?} rejected with {result:?} after {attempts} attempt(s)")]
    Rejected {
        /// The command.
        command: mav::MavCmd,
        /// The last ACK result.
        result: mav::MavResult,
        /// Attempts made.
        attempts: u32,
    },
    /// No COMMAND_ACK arrived.
    #[error("{command:?}: no COMMAND_ACK after {attempts} attempt(s) of {timeout:?} each")]
    NoAck {
        /// The command.
        command: mav::MavCmd,
        /// Attempts made.
        attempts: u32,
        /// Wait per attempt (bridge clock).
        timeout: Duration,
    },
    /// Sending failed at the transport.
    #[error("{command:?}: sending failed: {reason}")]
    Send {
        /// The command.
        command: mav::MavCmd,
        /// The I/O error.
        reason: String,
    },
}

/// The result of a successful command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandReport {
    /// The command.
    pub command: mav::MavCmd,
    /// `MAV_RESULT_ACCEPTED`, or `MAV_RESULT_IN_PROGRESS` when no final ack followed.
    pub result: mav::MavResult,
    /// Attempts it took (1 = first try).
    pub attempts: u32,
}

/// Why a mode switch failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModeError {
    /// The flavour has no such mode.
    #[error("{autopilot} has no {mode:?} mode")]
    Unsupported {
        /// Flavour.
        autopilot: Autopilot,
        /// Mode asked for.
        mode: FlightMode,
    },
    /// `MAV_CMD_DO_SET_MODE` failed.
    #[error("switching to {label}: {source}")]
    Command {
        /// Mode name.
        label: String,
        /// The command failure.
        source: CommandError,
    },
    /// Accepted, but the HEARTBEAT did not show the mode in time.
    #[error("switching to {label}: accepted, but the HEARTBEAT still shows {seen} after {waited:?}")]
    NotConfirmed {
        /// Mode name.
        label: String,
        /// Mode seen.
        seen: String,
        /// How long we waited (bridge clock).
        waited: Duration,
    },
}

/// Why arming or disarming failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArmError {
    /// `MAV_CMD_COMPONENT_ARM_DISARM` failed (pre-arm checks are reported in STATUSTEXT).
    #[error("{what}: {source}{status}")]
    Command {
        /// "arming" / "disarming".
        what: &'static str,
        /// The command failure.
        source: CommandError,
        /// The latest STATUSTEXT, if any.
        status: String,
    },
    /// Accepted, but the HEARTBEAT did not show the state in time.
    #[error("{what}: accepted, but the HEARTBEAT does not show it after {waited:?}")]
    NotConfirmed {
        /// "arming" / "disarming".
        what: &'static str,
        /// How long we waited.
        waited: Duration,
    },
}

/// Why setting the EKF origin failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OriginError {
    /// Sending failed.
    #[error("SET_GPS_GLOBAL_ORIGIN: sending failed: {0}")]
    Send(String),
    /// The autopilot never reported GPS_GLOBAL_ORIGIN back.
    #[error("SET_GPS_GLOBAL_ORIGIN: no GPS_GLOBAL_ORIGIN confirmation after {attempts} attempt(s)")]
    NotConfirmed {
        /// Attempts made.
        attempts: u32,
    },
    /// ArduPilot reports no EKF origin (no GPS, or no fix yet) and none is configured.
    #[error("ArduPilot reports no EKF origin and none is configured (set `ekf_origin`): LOCAL_NED setpoints would be meaningless{}", gps_hint(*gps_fix_type))]
    Missing {
        /// GPS_RAW_INT fix type, if the autopilot reports a GPS.
        gps_fix_type: Option<u8>,
    },
}

/// Why [`crate::Bridge::hold`] could not hold.
#[derive(Debug, thiserror::Error)]
pub enum HoldError {
    /// Switching mode (GUIDED, BRAKE, AUTO.LOITER) failed.
    #[error("hold: {0}")]
    Mode(#[from] ModeError),
    /// ArduPilot GUIDED needs an EKF origin first.
    #[error("hold: {0}")]
    Origin(#[from] OriginError),
    /// No position to hold at.
    #[error("hold: no local position (LOCAL_POSITION_NED and ATTITUDE) after {waited:?}")]
    NoPosition {
        /// How long we waited.
        waited: Duration,
    },
    /// Sending the position target failed.
    #[error("hold: sending the position target failed: {0}")]
    Send(String),
}

/// Why [`crate::Bridge::wait_ready`] gave up.
#[derive(Debug, thiserror::Error)]
pub enum ReadyError {
    /// The autopilot did not report it can arm in time; `missing` names what it still lacks.
    #[error("not ready to arm after {waited:?}: {}", missing.join("; "))]
    NotReady {
        /// How long we waited.
        waited: Duration,
        /// What is still missing, in words.
        missing: Vec<String>,
    },
    /// ArduPilot: the EKF origin is missing or could not be set.
    #[error("waiting to be ready: {0}")]
    Origin(#[from] OriginError),
}

fn gps_hint(fix: Option<u8>) -> String {
    match fix {
        // 0 is `GPS_FIX_TYPE_NO_GPS`: a vehicle without GPS needs `ekf_origin`, nothing else.
        Some(f) if (1..3).contains(&f) => format!(
            "; its GPS has no 3D fix yet (fix type {f}): the origin comes with the fix (`takeoff --wait-ready` waits for it)"
        ),
        _ => String::new(),
    }
}

/// Why the stream could not start.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// The stream configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// No LOCAL_POSITION_NED + ATTITUDE yet: there is no position to hold.
    #[error("no local position yet (LOCAL_POSITION_NED and ATTITUDE) after {waited:?}: nothing to hold")]
    NoPosition {
        /// How long we waited.
        waited: Duration,
    },
    /// A stream is already running on this bridge.
    #[error("a setpoint stream is already running on this bridge")]
    AlreadyStreaming,
    /// The thread could not be started.
    #[error("starting the setpoint thread: {0}")]
    Thread(std::io::Error),
}

/// Why handing control to the bridge (OFFBOARD / GUIDED) failed.
#[derive(Debug, thiserror::Error)]
pub enum EngageError {
    /// The stream did not reach > 2 Hz for > 1 s in time (PX4 would refuse OFFBOARD).
    #[error("setpoint stream not warm after {waited:?} (sent {sent}, {rate_hz:.1} Hz, status {status:?}); not asking for OFFBOARD")]
    NotWarm {
        /// How long we waited.
        waited: Duration,
        /// Setpoints sent.
        sent: u64,
        /// Rate over the last second.
        rate_hz: f64,
        /// Stream status.
        status: StreamStatus,
    },
    /// No stream is running.
    #[error("no setpoint stream running: start one with Bridge::start_streaming first")]
    NoStream,
    /// The mode switch failed.
    #[error(transparent)]
    Mode(#[from] ModeError),
    /// ArduPilot: the EKF origin is missing or could not be set.
    #[error(transparent)]
    Origin(#[from] OriginError),
}

/// Why a take-off (or the launch sequence) failed; names the step.
#[derive(Debug, thiserror::Error)]
pub enum TakeoffError {
    /// Setting the EKF origin failed.
    #[error("take-off: {0}")]
    Origin(#[from] OriginError),
    /// Starting the stream failed.
    #[error("take-off: {0}")]
    Stream(#[from] StreamError),
    /// Engaging external control failed.
    #[error("take-off: {0}")]
    Engage(#[from] EngageError),
    /// Arming failed.
    #[error("take-off: {0}")]
    Arm(#[from] ArmError),
    /// Mode switch failed.
    #[error("take-off: {0}")]
    Mode(#[from] ModeError),
    /// `MAV_CMD_NAV_TAKEOFF` failed.
    #[error("take-off: {0}")]
    Command(#[from] CommandError),
    /// The altitude was not reached in time.
    #[error("take-off: altitude {reached_m:.2} m of {target_m:.2} m after {waited:?}")]
    AltitudeNotReached {
        /// Target, m.
        target_m: f32,
        /// Best reached, m.
        reached_m: f32,
        /// How long we waited.
        waited: Duration,
    },
    /// The vehicle is not armed in external mode (PX4 take-off needs both).
    #[error("take-off: vehicle must be armed in {mode} first")]
    NotReady {
        /// The mode needed.
        mode: String,
    },
}
