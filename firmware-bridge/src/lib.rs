//! # aerodpo-bridge
//!
//! The link between the AeroDPO policy and the flight controller: MAVLink 2 to PX4
//! (OFFBOARD) and ArduPilot Copter (GUIDED) over UDP, TCP or serial, with optional signing.
//!
//! * [`Bridge`] — connects, keeps the [`VehicleState`] from telemetry, sends our HEARTBEAT
//!   at 1 Hz as an onboard controller, watches the controller's heartbeat, and runs
//!   commands with bounded retries (mode switches, arming, EKF origin, take-off, hold, land)
//!   in each flavour's order.
//! * [`SetpointStreamer`] — its own thread sending SET_POSITION_TARGET_LOCAL_NED at a fixed
//!   rate (20 Hz default, up to 50) for the latest [`MotionTarget`], typically one
//!   [`aerodpo_core::MotionPrimitive`] per decision. It never waits on the caller.
//! * [`Limits`] — every setpoint is clamped to speed, yaw-rate, altitude and geofence limits.
//! * [`Clock`] — every rate, timeout and watchdog runs on an injectable clock: the wall
//!   clock, or the flight controller's `time_boot_ms` ([`FcClock`]) so a simulated vehicle
//!   can run faster than real time.
//!
//! ```no_run
//! use aerodpo_bridge::{Bridge, BridgeConfig, MotionTarget};
//! use aerodpo_core::{Action, MotionPrimitive};
//! # fn main() -> anyhow::Result<()> {
//! let cfg = BridgeConfig::new("udpin:0.0.0.0:14540".parse()?);
//! let bridge = Bridge::connect(cfg)?;
//! let stream = bridge.launch(Some(5.0))?; // stream → OFFBOARD/GUIDED → arm → climb
//! let pose = bridge.state().pose().expect("position after take-off");
//! let action = Action { forward_m: 2.0, down_m: 0.0, yaw_rad: 0.1 };
//! stream.set_target(MotionTarget::Primitive(MotionPrimitive::new(pose, &action)));
//! // ... next decision, next target; then:
//! bridge.land()?;
//! # Ok(()) }
//! ```
#![warn(missing_docs)]

pub mod bridge;
pub mod clock;
pub mod command;
pub mod config;
pub mod error;
pub mod flavour;
pub mod limits;
mod link;
pub mod setpoint;
mod shared;
pub mod streamer;
pub mod telemetry;

pub use bridge::{Bridge, HoldHow, OriginOutcome, Readiness};
pub use clock::{Clock, FcClock, ManualClock, WallClock};
pub use command::command_long;
pub use config::{
    AddressError, AutopilotChoice, BridgeConfig, ClockChoice, ConfigError, GeoPoint, HoldChoice, LinkAddress, Signing,
    SigningKeyError, StreamConfig,
};
pub use error::{
    ArmError, CommandError, CommandReport, ConnectError, EngageError, HoldError, ModeError, OriginError, ReadyError,
    StreamError, TakeoffError,
};
pub use flavour::{Autopilot, FlightMode};
pub use limits::{Geofence, Limits, LimitsError, SetpointLimiter};
pub use link::{LinkError, RECV_POLL};
pub use setpoint::{BodyVelocity, MotionPlan, MotionTarget, Setpoint};
pub use shared::{BridgeEvent, EVENT_QUEUE};
pub use streamer::{SetpointStreamer, StreamCore, StreamEvent, StreamStats, StreamStatus};
pub use telemetry::{
    Attitude, BytesReport, Home, MessageCount, SensorBits, StatusText, Telemetry, TelemetryEvent, VehicleState,
};

/// The MAVLink dialect the bridge speaks (ardupilotmega, a superset of common).
pub use mavlink::dialects::ardupilotmega as dialect;
