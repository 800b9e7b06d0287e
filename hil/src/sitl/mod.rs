//! `aerodpo-hil sitl`: one route of the world behind a MAVLink endpoint with PX4-like
//! (or ArduPilot-Copter-like) semantics, and its camera over iceoryx2.
//!
//! The pieces, one way down: [`endpoint`] (sockets, the camera, pacing against the wall
//! clock) drives [`fc::FlightController`] (the autopilot as a pure state machine: MAVLink
//! messages and 20 ms ticks of simulated time in, messages, frame requests and events out —
//! testable without a socket, `tests/flight_controller.rs`), which follows [`rules`] (the
//! stacks' parameters and modes) and fills a [`record`].
//!
//! * **Link.** HEARTBEAT with `custom_mode` (PX4 main/sub modes, ArduPilot plain numbers),
//!   COMMAND_LONG for modes, arming, take-off, message intervals; SET_POSITION_TARGET_LOCAL_NED
//!   in LOCAL_NED and BODY_NED honouring `type_mask` (other frames are dropped, as PX4 does);
//!   LOCAL_POSITION_NED and ATTITUDE every 20 ms of simulated time (50 Hz), SYSTEM_TIME and
//!   HEARTBEAT at 1 Hz, all stamped with simulated `time_boot_ms`.
//! * **PX4 rules.** OFFBOARD is accepted only after > 1 s of > 2 Hz setpoints; in OFFBOARD,
//!   1 s without a setpoint is offboard loss: hold (AUTO.LOITER), then land after
//!   [`SitlConfig::loss_land_s`]. **ArduPilot rules** (ArduCopter `mode_guided.cpp`,
//!   `GCS_Mavlink.cpp`): GUIDED needs no stream and has no companion-loss failsafe;
//!   frames LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED are accepted, any
//!   other frame stops guided control (hold); `GUID_TIMEOUT` (3 s) without a new target
//!   zeroes a velocity target and stops a yaw rate, while a position target is held
//!   (ArduPilot applies the timeout to velocity, acceleration, angle and rate targets only).
//!   Modes as ArduCopter has them: BRAKE (17) holds without pilot input (`mode_brake.cpp`);
//!   LOITER (5) takes its climb rate from the throttle stick (`mode_loiter.cpp`,
//!   `Copter::get_pilot_desired_climb_rate()`: `THR_DZ` 100 around mid-stick, `PILOT_SPEED_DN`
//!   2.5 m/s), and the stick is [`SitlConfig::rc_throttle_us`] — 1000 µs by default, as SITL
//!   feeds it (`AP_RCProtocol_UDP::set_default_pwm_input_values()`) — so LOITER sinks to the
//!   surface and reports `SIM Hit ground at … m/s` (a policy flight cannot go on under it).
//!   Home is the local origin (on the ground under the map origin) and HOME_POSITION says so;
//!   the EKF origin is the world's fixed one, and `SET_GPS_GLOBAL_ORIGIN` is ignored without
//!   an answer (`GCS_MAVLINK::set_ekf_origin()` refuses once an origin exists). Until
//!   [`SitlConfig::position_after_s`] the EKF has no position estimate (EKF_STATUS_REPORT,
//!   SYS_STATUS pre-arm health, a "PreArm: Need Position Estimate" text) and arming is
//!   refused with FAILED, its "Arm: …" reason following the ACK as ArduPilot queues it.
//! * **Landing.** LAND (commanded, or a failsafe's) descends at the stack's default rates —
//!   PX4 `MPC_Z_V_AUTO_DN` 1.5 m/s above `MPC_LAND_ALT1` (10 m), blending to
//!   `MPC_LAND_SPEED` 0.7 m/s at `MPC_LAND_ALT2` (5 m); ArduPilot `WPNAV_SPEED_DN` 1.5 m/s
//!   above `LAND_ALT_LOW` (10 m), then `LAND_SPEED` 0.5 m/s — to the surface under the
//!   vehicle (ground or roof), reports the touchdown, and disarms after the land detector's
//!   delay (PX4 `COM_DISARM_LAND` 2 s, ArduPilot 1 s), all in simulated time. The descent
//!   comes after the episode's last step: the episode's result and trajectory are untouched.
//! * **Steps.** The world steps on announced primitives
//!   ([`aerodpo_runtime::bridge_sink::ANNOUNCE_COMMAND`]): the announcement starts one action
//!   of the episode (`begin_action`), which runs to completion under
//!   [`Drive::Tracker`] (the sim's own primitive tracker: bit-identical to in-process
//!   `Episode::step`) or [`Drive::Setpoints`] (the MAVLink setpoints as flown by a real
//!   autopilot), and is answered `ACCEPTED` when finished. A LAND mode request during an
//!   episode is the stop decision. A collision is reported by STATUSTEXT and disarms.
//! * **Time.** [`Speed::Factor`] paces simulated time at N × the wall clock;
//!   [`Speed::Lockstep`] advances it only while the runtime keeps up — never more than
//!   [`LOCKSTEP_WINDOW_MS`] past the bridge clock stamped on the last setpoint, and not at all
//!   while a frame waits for its decision — so a decision costs no simulated time and the
//!   runtime's simulated-time deadline cannot fire by thinking alone. The stall guard is the
//!   world's, on the wall clock: when a frame stays unanswered (no announced primitive, no
//!   LAND) for `lockstep_timeout`, or the runtime sends nothing at all for that long, the
//!   lockstep is *released* — time runs at 1× — until the runtime answers; every
//!   simulated-time timer (the runtime's decision deadline and stall landing, its bridge's
//!   failsafes, PX4's offboard loss) then acts as it would on a vehicle. Each release and
//!   resumption is an event of the record.
//! * **Camera.** Mosaics (+ depth) rendered straight into loaned iceoryx2 samples: one per
//!   step in lockstep (re-sent while unanswered), at `camera_hz` of simulated time otherwise.

pub mod config;
pub mod endpoint;
pub mod error;
pub mod fc;
pub mod record;
pub mod rules;

pub use config::{Drive, Flavour, SitlConfig, Speed};
pub use endpoint::run_sitl;
pub use error::SitlError;
pub use fc::{FcConfig, FlightController, Output, Phase};
pub use record::{Event, FinalState, Quantiles, Samples, SitlRecord, SitlStats, Touchdown};
pub use rules::*;
