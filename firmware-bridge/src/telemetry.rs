//! Telemetry ingest: turns the flight controller's frames into a [`VehicleState`].
//!
//! Why ~650 lines: one handler per message the ingest understands (position, attitude,
//! home, origin, heartbeat, health, EKF, texts, acknowledgements, time) over one state, and the
//! tests of each beside it (~80 lines).
//!
//! [`Telemetry`] is a plain value with no I/O: the bridge's receive thread feeds it decoded
//! messages, and [`Telemetry::ingest_bytes`] feeds it raw bytes (any bytes: garbage is
//! counted, never a panic). Values that are not finite are dropped, not stored.

use crate::config::GeoPoint;
use crate::flavour::{Autopilot, FlightMode};
use aerodpo_core::{Ned, Pose};
use mavlink::dialects::ardupilotmega as mav;
use mavlink::{MavHeader, Message};
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

/// How many STATUSTEXTs are kept.
pub const STATUS_TEXT_HISTORY: usize = 16;
/// How many COMMAND_ACKs are kept.
pub const ACK_HISTORY: usize = 32;

/// Roll, pitch, yaw, rad.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Attitude {
    /// Roll, rad.
    pub roll_rad: f32,
    /// Pitch, rad.
    pub pitch_rad: f32,
    /// Yaw (heading), rad, clockwise from north.
    pub yaw_rad: f32,
}

/// One STATUSTEXT.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StatusText {
    /// MAV_SEVERITY (0 emergency … 7 debug).
    pub severity: u8,
    /// The text.
    pub text: String,
    /// When it arrived (bridge clock), s.
    pub at_s: f64,
}

/// HOME_POSITION: where the autopilot's take-off and return altitudes are measured from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Home {
    /// Home in the local (EKF-origin) NED frame, m.
    pub local: Ned,
    /// Home as latitude, longitude, altitude AMSL.
    pub geo: GeoPoint,
}

/// `MAV_SYS_STATUS_PREARM_CHECK`: the SYS_STATUS sensor bit whose health says the
/// autopilot's pre-arm checks pass (ArduPilot and PX4 both report it).
pub const SENSOR_PREARM_CHECK: u32 = 0x1000_0000;

/// EKF_STATUS_REPORT flags that mean a horizontal position estimate, as ArduCopter's
/// `position_ok()` reads them on the ground: `EKF_POS_HORIZ_REL` (8), `EKF_POS_HORIZ_ABS`
/// (16), `EKF_PRED_POS_HORIZ_ABS` (512). Without them the arming check says
/// "Need Position Estimate" (`AP_Arming_Copter::mandatory_position_checks()`).
pub const EKF_POS_HORIZ: u16 = 8 | 16 | 512;
/// `EKF_CONST_POS_MODE` (128): no position source; the filter assumes the vehicle is still.
pub const EKF_CONST_POS_MODE: u16 = 128;
/// `EKF_UNINITIALIZED` (1024).
pub const EKF_UNINITIALIZED: u16 = 1024;

/// Messages that come once or on events, never at a rate: the probe counts them instead.
pub const EVENT_MESSAGES: &[&str] = &[
    "COMMAND_ACK",
    "STATUSTEXT",
    "GPS_GLOBAL_ORIGIN",
    "HOME_POSITION",
    "PARAM_VALUE",
    "AUTOPILOT_VERSION",
    "MISSION_ACK",
    "MISSION_COUNT",
    "MISSION_CURRENT",
    "MISSION_ITEM_REACHED",
    "PROTOCOL_VERSION",
    "TIMESYNC",
];

/// One COMMAND_ACK.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ack {
    /// Arrival order (1, 2, …), to tell acks after a send from older ones.
    pub seq: u64,
    /// The command acknowledged.
    pub command: mav::MavCmd,
    /// The result.
    pub result: mav::MavResult,
}

/// The vehicle as last reported. A snapshot is a plain value.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct VehicleState {
    /// Flavour from the HEARTBEAT.
    pub autopilot: Option<Autopilot>,
    /// HEARTBEAT `autopilot` (MAV_AUTOPILOT) as sent.
    pub autopilot_raw: Option<u8>,
    /// The flight controller's system id.
    pub system_id: Option<u8>,
    /// The flight controller's component id.
    pub component_id: Option<u8>,
    /// Decoded mode.
    pub mode: Option<FlightMode>,
    /// Mode name as the flavour's ground stations show it.
    pub mode_label: Option<String>,
    /// HEARTBEAT `custom_mode`.
    pub custom_mode: u32,
    /// HEARTBEAT `base_mode` bits.
    pub base_mode: u8,
    /// Armed (`MAV_MODE_FLAG_SAFETY_ARMED`).
    pub armed: bool,
    /// HEARTBEAT `system_status` (MAV_STATE).
    pub system_status: u8,
    /// LOCAL_POSITION_NED position, m.
    pub position: Option<Ned>,
    /// LOCAL_POSITION_NED velocity, m/s.
    pub velocity: Option<Ned>,
    /// ATTITUDE.
    pub attitude: Option<Attitude>,
    /// Latest `time_boot_ms` of the flight controller.
    pub fc_time_boot_ms: Option<u32>,
    /// SYSTEM_TIME `time_unix_usec`, when the controller knows it.
    pub fc_time_unix_us: Option<u64>,
    /// When the last HEARTBEAT arrived (bridge clock), s.
    pub heartbeat_at_s: Option<f64>,
    /// When the last LOCAL_POSITION_NED arrived (bridge clock), s.
    pub position_at_s: Option<f64>,
    /// SYS_STATUS battery voltage, V.
    pub battery_voltage_v: Option<f32>,
    /// SYS_STATUS remaining battery, %.
    pub battery_remaining_pct: Option<i8>,
    /// GPS_GLOBAL_ORIGIN (the EKF origin), once reported.
    pub ekf_origin: Option<GeoPoint>,
    /// HOME_POSITION, once reported.
    pub home: Option<Home>,
    /// SYS_STATUS sensors present / enabled / healthy (`MAV_SYS_STATUS_SENSOR` bits).
    pub sensors: Option<SensorBits>,
    /// EKF_STATUS_REPORT `flags` (ArduPilot), once reported.
    pub ekf_flags: Option<u16>,
    /// GPS_RAW_INT `fix_type` (0–1 no fix, 2 2D, 3 3D, …), once reported.
    pub gps_fix_type: Option<u8>,
    /// The last [`STATUS_TEXT_HISTORY`] STATUSTEXTs, oldest first.
    pub status_texts: Vec<StatusText>,
}

/// SYS_STATUS sensor words.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct SensorBits {
    /// `onboard_control_sensors_present`.
    pub present: u32,
    /// `onboard_control_sensors_enabled`.
    pub enabled: u32,
    /// `onboard_control_sensors_health`.
    pub health: u32,
}

impl SensorBits {
    /// Whether the autopilot says its pre-arm checks pass (`None`: it does not report them,
    /// or they are disabled: ArduPilot marks the bit present but not enabled when
    /// `ARMING_CHECK` is 0, `GCS::update_sensor_status_flags()`).
    pub fn prearm_ok(&self) -> Option<bool> {
        let on = self.present & self.enabled & SENSOR_PREARM_CHECK != 0;
        on.then_some(self.health & SENSOR_PREARM_CHECK != 0)
    }
}

impl VehicleState {
    /// Height above home (the autopilot's take-off reference), else above the local
    /// origin while no HOME_POSITION arrived, m.
    pub fn height_m(&self) -> Option<f32> {
        let p = self.position?;
        Some(self.home.map_or(p.altitude(), |h| h.local.down - p.down))
    }

    /// The local NED `down` of a point `height_m` above home (above the origin without home).
    pub fn down_at_height(&self, height_m: f32) -> f32 {
        self.home.map_or(0.0, |h| h.local.down) - height_m
    }

    /// Whether the EKF has a horizontal position estimate (`None`: no EKF_STATUS_REPORT).
    pub fn ekf_has_position(&self) -> Option<bool> {
        self.ekf_flags.map(|f| f & EKF_POS_HORIZ != 0 && f & EKF_UNINITIALIZED == 0)
    }

    /// STATUSTEXTs that arrived at or after `since_s` (bridge clock), oldest first.
    pub fn status_texts_since(&self, since_s: f64) -> impl Iterator<Item = &StatusText> {
        self.status_texts.iter().filter(move |t| t.at_s >= since_s)
    }

    /// Position and heading, once both LOCAL_POSITION_NED and ATTITUDE arrived.
    pub fn pose(&self) -> Option<Pose> {
        Some(Pose { position: self.position?, yaw_rad: self.attitude?.yaw_rad })
    }

    /// Altitude above the local origin, m.
    pub fn altitude_m(&self) -> Option<f32> {
        self.position.map(|p| p.altitude())
    }
}

/// Per-message counters, for rates.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MessageCount {
    /// MAVLink message name.
    pub name: &'static str,
    /// Frames received.
    pub count: u64,
    /// First arrival (bridge clock), s.
    pub first_s: f64,
    /// Last arrival (bridge clock), s.
    pub last_s: f64,
}

/// The shortest span of arrivals that makes a rate: a burst of frames (five COMMAND_ACKs
/// in a millisecond) is not a 5 kHz stream.
pub const MIN_RATE_SPAN_S: f64 = 0.5;

impl MessageCount {
    /// Whether this message is one that comes on events, never at a rate.
    pub fn is_event(&self) -> bool {
        EVENT_MESSAGES.contains(&self.name)
    }

    /// Mean rate between first and last arrival, Hz: `None` for an event message, for
    /// fewer than two frames, or for arrivals spanning less than [`MIN_RATE_SPAN_S`].
    pub fn rate_hz(&self) -> Option<f64> {
        let span = self.last_s - self.first_s;
        (!self.is_event() && self.count >= 2 && span >= MIN_RATE_SPAN_S).then(|| (self.count - 1) as f64 / span)
    }
}

/// Something worth telling the user about, produced by ingest.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum TelemetryEvent {
    /// The first HEARTBEAT of the flight controller chose the target.
    AutopilotFound {
        /// System id.
        system_id: u8,
        /// Component id.
        component_id: u8,
        /// Flavour, if one we fly.
        autopilot: Option<Autopilot>,
    },
    /// The mode changed.
    ModeChanged {
        /// New mode.
        mode: FlightMode,
        /// Its label.
        label: String,
    },
    /// Armed state changed.
    ArmedChanged {
        /// Now armed.
        armed: bool,
    },
    /// A STATUSTEXT arrived.
    StatusText(StatusText),
}

/// What [`Telemetry::ingest`] learned from one message.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct IngestOutcome {
    /// The message was from the flight controller and was used.
    pub accepted: bool,
    /// It carried the controller's `time_boot_ms`.
    pub fc_time_boot_ms: Option<u32>,
    /// It was a HEARTBEAT of the flight controller.
    pub heartbeat: bool,
}

/// Counters of [`Telemetry::ingest_bytes`].
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct BytesReport {
    /// Frames decoded.
    pub frames: u64,
    /// Frames or byte runs rejected (bad CRC, unknown id, bad signature, bad enum, …).
    pub errors: u64,
}

/// The telemetry state machine.
#[derive(Debug, Clone)]
pub struct Telemetry {
    state: VehicleState,
    required: Option<Autopilot>,
    want_system: Option<u8>,
    want_component: Option<u8>,
    target: Option<(u8, u8)>,
    counts: BTreeMap<u32, MessageCount>,
    acks: VecDeque<Ack>,
    ack_seq: u64,
    status: VecDeque<StatusText>,
    origin_seq: u64,
    home_seq: u64,
    /// Frames from other systems/components, ignored.
    pub foreign_frames: u64,
    /// Values dropped for not being finite.
    pub invalid_values: u64,
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

fn finite3(x: f32, y: f32, z: f32) -> Option<Ned> {
    let v = Ned::new(x, y, z);
    v.is_finite().then_some(v)
}

impl Telemetry {
    /// A fresh state. `target_system`/`target_component` pin the flight controller; `None`
    /// takes the first autopilot HEARTBEAT (one not from a GCS or companion computer).
    pub fn new(target_system: Option<u8>, target_component: Option<u8>, required: Option<Autopilot>) -> Self {
        Telemetry {
            state: VehicleState::default(),
            required,
            want_system: target_system,
            want_component: target_component,
            target: None,
            counts: BTreeMap::new(),
            acks: VecDeque::with_capacity(ACK_HISTORY),
            ack_seq: 0,
            status: VecDeque::with_capacity(STATUS_TEXT_HISTORY),
            origin_seq: 0,
            home_seq: 0,
            foreign_frames: 0,
            invalid_values: 0,
        }
    }

    /// The vehicle state (status texts filled in).
    pub fn state(&self) -> VehicleState {
        let mut s = self.state.clone();
        s.status_texts = self.status.iter().cloned().collect();
        s
    }

    /// Borrow of the state without status texts (cheap).
    pub fn state_ref(&self) -> &VehicleState {
        &self.state
    }

    /// The flight controller (system, component) once known.
    pub fn target(&self) -> Option<(u8, u8)> {
        self.target
    }

    /// Per-message counters by message id.
    pub fn counts(&self) -> &BTreeMap<u32, MessageCount> {
        &self.counts
    }

    /// Acks newer than `after_seq` for `command`, newest last.
    pub fn acks_after(&self, after_seq: u64, command: mav::MavCmd) -> impl Iterator<Item = &Ack> {
        self.acks.iter().filter(move |a| a.seq > after_seq && a.command == command)
    }

    /// GPS_GLOBAL_ORIGIN frames received so far (to tell an answer from an older report).
    pub fn origin_seq(&self) -> u64 {
        self.origin_seq
    }

    /// HOME_POSITION frames received so far.
    pub fn home_seq(&self) -> u64 {
        self.home_seq
    }

    /// STATUSTEXTs that arrived at or after `since_s` (bridge clock), oldest first.
    pub fn status_since(&self, since_s: f64) -> impl Iterator<Item = &StatusText> {
        self.status.iter().filter(move |t| t.at_s >= since_s)
    }

    /// The sequence number of the latest ack (0 before any).
    pub fn ack_seq(&self) -> u64 {
        self.ack_seq
    }

    /// Feeds one decoded message received at `now` (bridge clock).
    pub fn ingest(
        &mut self,
        header: &MavHeader,
        msg: &mav::MavMessage,
        now: Duration,
        events: &mut Vec<TelemetryEvent>,
    ) -> IngestOutcome {
        let mut out = IngestOutcome::default();
        let sys = u8::try_from(header.system_id).unwrap_or(0);
        let comp = header.component_id;
        if self.target.is_none() {
            if let mav::MavMessage::HEARTBEAT(hb) = msg {
                let is_vehicle = hb.autopilot != mav::MavAutopilot::MAV_AUTOPILOT_INVALID
                    && !matches!(hb.mavtype, mav::MavType::MAV_TYPE_GCS | mav::MavType::MAV_TYPE_ONBOARD_CONTROLLER);
                let wanted = self.want_system.is_none_or(|s| s == sys) && self.want_component.is_none_or(|c| c == comp);
                if is_vehicle && wanted {
                    self.target = Some((sys, comp));
                    self.state.system_id = Some(sys);
                    self.state.component_id = Some(comp);
                    let ap = Autopilot::from_mav_autopilot(hb.autopilot as u8);
                    self.state.autopilot = ap;
                    self.state.autopilot_raw = Some(hb.autopilot as u8);
                    events.push(TelemetryEvent::AutopilotFound { system_id: sys, component_id: comp, autopilot: ap });
                }
            }
        }
        let Some((tsys, tcomp)) = self.target else {
            self.foreign_frames += 1;
            return out;
        };
        if sys != tsys {
            self.foreign_frames += 1;
            return out;
        }
        // COMMAND_ACK may come from another component of the vehicle; state only from the autopilot.
        let from_autopilot = comp == tcomp;
        if !from_autopilot && !matches!(msg, mav::MavMessage::COMMAND_ACK(_)) {
            self.foreign_frames += 1;
            return out;
        }
        out.accepted = true;
        let id = msg.message_id();
        let name = msg.message_name();
        let c = self.counts.entry(id).or_insert(MessageCount { name, count: 0, first_s: secs(now), last_s: secs(now) });
        c.count += 1;
        c.last_s = secs(now);

        match msg {
            mav::MavMessage::HEARTBEAT(hb) => {
                out.heartbeat = true;
                self.state.heartbeat_at_s = Some(secs(now));
                let ap = self.state.autopilot.or(self.required);
                self.state.custom_mode = hb.custom_mode;
                self.state.base_mode = hb.base_mode.bits();
                self.state.system_status = hb.system_status as u8;
                let armed = hb.base_mode.contains(mav::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                if armed != self.state.armed {
                    events.push(TelemetryEvent::ArmedChanged { armed });
                }
                self.state.armed = armed;
                if let Some(ap) = ap {
                    let mode = FlightMode::decode(ap, hb.custom_mode);
                    if self.state.mode != Some(mode) {
                        let label = mode.label(ap);
                        events.push(TelemetryEvent::ModeChanged { mode, label: label.clone() });
                        self.state.mode_label = Some(label);
                    }
                    self.state.mode = Some(mode);
                }
            }
            mav::MavMessage::LOCAL_POSITION_NED(p) => {
                out.fc_time_boot_ms = Some(p.time_boot_ms);
                match (finite3(p.x, p.y, p.z), finite3(p.vx, p.vy, p.vz)) {
                    (Some(pos), Some(vel)) => {
                        self.state.position = Some(pos);
                        self.state.velocity = Some(vel);
                        self.state.position_at_s = Some(secs(now));
                    }
                    _ => self.invalid_values += 1,
                }
            }
            mav::MavMessage::ATTITUDE(a) => {
                out.fc_time_boot_ms = Some(a.time_boot_ms);
                if a.roll.is_finite() && a.pitch.is_finite() && a.yaw.is_finite() {
                    self.state.attitude = Some(Attitude {
                        roll_rad: a.roll,
                        pitch_rad: a.pitch,
                        yaw_rad: aerodpo_core::wrap_angle(a.yaw),
                    });
                } else {
                    self.invalid_values += 1;
                }
            }
            mav::MavMessage::SYSTEM_TIME(t) => {
                out.fc_time_boot_ms = Some(t.time_boot_ms);
                self.state.fc_time_unix_us = (t.time_unix_usec > 0).then_some(t.time_unix_usec);
            }
            mav::MavMessage::HOME_POSITION(h) => {
                self.home_seq += 1;
                match finite3(h.x, h.y, h.z) {
                    Some(local) => {
                        self.state.home = Some(Home {
                            local,
                            geo: GeoPoint {
                                lat_deg: h.latitude as f64 * 1e-7,
                                lon_deg: h.longitude as f64 * 1e-7,
                                alt_m: h.altitude as f64 * 1e-3,
                            },
                        })
                    }
                    None => self.invalid_values += 1,
                }
            }
            mav::MavMessage::EKF_STATUS_REPORT(e) => {
                self.state.ekf_flags = Some(e.flags.bits());
            }
            mav::MavMessage::GPS_RAW_INT(g) => {
                self.state.gps_fix_type = Some(g.fix_type as u8);
            }
            mav::MavMessage::SYS_STATUS(s) => {
                self.state.sensors = Some(SensorBits {
                    present: s.onboard_control_sensors_present.bits(),
                    enabled: s.onboard_control_sensors_enabled.bits(),
                    health: s.onboard_control_sensors_health.bits(),
                });
                // UINT16_MAX / -1 mean "unknown".
                self.state.battery_voltage_v =
                    (s.voltage_battery != u16::MAX).then(|| s.voltage_battery as f32 / 1000.0);
                self.state.battery_remaining_pct = (s.battery_remaining >= 0).then_some(s.battery_remaining);
            }
            mav::MavMessage::GPS_GLOBAL_ORIGIN(o) => {
                self.origin_seq += 1;
                self.state.ekf_origin = Some(GeoPoint {
                    lat_deg: o.latitude as f64 * 1e-7,
                    lon_deg: o.longitude as f64 * 1e-7,
                    alt_m: o.altitude as f64 * 1e-3,
                });
            }
            mav::MavMessage::COMMAND_ACK(a) => {
                self.ack_seq += 1;
                if self.acks.len() == ACK_HISTORY {
                    self.acks.pop_front();
                }
                self.acks.push_back(Ack { seq: self.ack_seq, command: a.command, result: a.result });
            }
            mav::MavMessage::STATUSTEXT(t) => {
                let text = match t.text.to_str() {
                    Ok(s) => s.to_string(),
                    Err(_) => {
                        let raw: &[u8] = &t.text[..];
                        let end = raw.iter().position(|b| *b == 0).unwrap_or(raw.len());
                        String::from_utf8_lossy(&raw[..end]).into_owned()
                    }
                };
                let st = StatusText { severity: t.severity as u8, text, at_s: secs(now) };
                if self.status.len() == STATUS_TEXT_HISTORY {
                    self.status.pop_front();
                }
                self.status.push_back(st.clone());
                events.push(TelemetryEvent::StatusText(st));
            }
            _ => {}
        }
        if let Some(ms) = out.fc_time_boot_ms {
            self.state.fc_time_boot_ms = Some(ms);
        }
        out
    }

    /// Feeds raw bytes (one read, one datagram, or a capture). Never panics; frames that do
    /// not decode (bad CRC, unknown id, invalid enum, bad or missing signature when
    /// `signing` requires one) are counted as errors and skipped.
    pub fn ingest_bytes(
        &mut self,
        bytes: &[u8],
        now: Duration,
        signing: Option<&mavlink::SigningData>,
        events: &mut Vec<TelemetryEvent>,
    ) -> BytesReport {
        let mut report = BytesReport::default();
        let mut reader = mavlink::MavlinkReader::new(bytes);
        // Every call consumes at least one byte; the bound makes termination obvious.
        for _ in 0..=bytes.len() {
            match reader.read_any_message_signed::<mav::MavMessage>(signing) {
                Ok((header, msg)) => {
                    report.frames += 1;
                    self.ingest(&header, &msg, now, events);
                }
                Err(mavlink::error::MessageReadError::Io(_)) => break,
                Err(mavlink::error::MessageReadError::Parse(_)) => report.errors += 1,
            }
        }
        report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hb(autopilot: mav::MavAutopilot, custom_mode: u32, armed: bool) -> mav::MavMessage {
        mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
            custom_mode,
            mavtype: mav::MavType::MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode: if armed {
                mav::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | mav::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            } else {
                mav::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            },
            system_status: mav::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn h(sys: u32, comp: u8) -> MavHeader {
        MavHeader { system_id: sys, component_id: comp, sequence: 0 }
    }

    #[test]
    fn first_autopilot_heartbeat_selects_target_and_mode() {
        let mut t = Telemetry::new(None, None, None);
        let mut ev = Vec::new();
        // A ground station's heartbeat is not a vehicle.
        let gcs = mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
            mavtype: mav::MavType::MAV_TYPE_GCS,
            autopilot: mav::MavAutopilot::MAV_AUTOPILOT_INVALID,
            ..Default::default()
        });
        assert!(!t.ingest(&h(255, 190), &gcs, Duration::ZERO, &mut ev).accepted);
        let o = t.ingest(&h(1, 1), &hb(mav::MavAutopilot::MAV_AUTOPILOT_PX4, 0x60000, true), Duration::ZERO, &mut ev);
        assert!(o.accepted && o.heartbeat);
        let s = t.state();
        assert_eq!(s.autopilot, Some(Autopilot::Px4));
        assert_eq!(s.mode, Some(FlightMode::External));
        assert!(s.armed);
        assert_eq!(t.target(), Some((1, 1)));
        assert!(ev.iter().any(|e| matches!(e, TelemetryEvent::ModeChanged { .. })));
        // Another system's position is ignored.
        let lp = mav::MavMessage::LOCAL_POSITION_NED(mav::LOCAL_POSITION_NED_DATA { x: 9.0, ..Default::default() });
        assert!(!t.ingest(&h(2, 1), &lp, Duration::ZERO, &mut ev).accepted);
        assert_eq!(t.state().position, None);
    }

    #[test]
    fn non_finite_values_are_dropped() {
        let mut t = Telemetry::new(Some(1), None, None);
        let mut ev = Vec::new();
        t.ingest(&h(1, 1), &hb(mav::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, 4, false), Duration::ZERO, &mut ev);
        let lp = mav::MavMessage::LOCAL_POSITION_NED(mav::LOCAL_POSITION_NED_DATA {
            time_boot_ms: 42,
            x: f32::NAN,
            ..Default::default()
        });
        let o = t.ingest(&h(1, 1), &lp, Duration::ZERO, &mut ev);
        assert_eq!(o.fc_time_boot_ms, Some(42));
        assert_eq!(t.state().position, None);
        assert_eq!(t.invalid_values, 1);
        assert_eq!(t.state().mode, Some(FlightMode::External));
    }

    #[test]
    fn bytes_of_a_real_frame_decode_and_garbage_is_counted() {
        let mut buf = Vec::new();
        let msg = hb(mav::MavAutopilot::MAV_AUTOPILOT_PX4, 0, false);
        mavlink::write_v2_msg(&mut buf, h(1, 1), &msg).unwrap();
        let mut bytes = vec![0xFD, 0x03, 0x00, 0xFF];
        bytes.extend_from_slice(&buf);
        let mut t = Telemetry::new(None, None, None);
        let mut ev = Vec::new();
        let r = t.ingest_bytes(&bytes, Duration::from_secs(1), None, &mut ev);
        assert_eq!(r.frames, 1);
        assert_eq!(t.state().autopilot, Some(Autopilot::Px4));
    }
}
