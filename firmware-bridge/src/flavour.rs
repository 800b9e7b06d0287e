//! Autopilot flavours and their flight-mode encodings.
//!
//! PX4 packs its mode into HEARTBEAT `custom_mode` as main mode (bits 16–23) and sub mode
//! (bits 24–31); `MAV_CMD_DO_SET_MODE` takes param1 = 1 (custom mode enabled), param2 = main,
//! param3 = sub. ArduPilot Copter uses the plain mode number in `custom_mode` and in param2.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::time::Duration;

/// Which flight stack is on the other end of the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Autopilot {
    /// PX4, flown in OFFBOARD.
    Px4,
    /// ArduPilot Copter, flown in GUIDED.
    ArduPilot,
}

impl Autopilot {
    /// The flavour a HEARTBEAT's `autopilot` field announces, if it is one we fly.
    pub fn from_mav_autopilot(raw: u8) -> Option<Self> {
        match raw {
            12 => Some(Autopilot::Px4),      // MAV_AUTOPILOT_PX4
            3 => Some(Autopilot::ArduPilot), // MAV_AUTOPILOT_ARDUPILOTMEGA
            _ => None,
        }
    }

    /// How long the autopilot keeps flying the last *velocity* target after our stream
    /// stops: PX4 leaves offboard after `COM_OF_LOSS_T` (1 s by default); ArduCopter keeps
    /// the velocity for `GUID_TIMEOUT` (3 s). The limiter keeps velocity setpoints inside
    /// the geofence over this horizon.
    pub fn velocity_keepalive(self) -> Duration {
        match self {
            Autopilot::Px4 => Duration::from_secs(1),
            Autopilot::ArduPilot => Duration::from_secs(3),
        }
    }

    /// Whether the autopilot needs a running setpoint stream before it accepts the
    /// external-control mode (PX4: > 2 Hz for > 1 s before OFFBOARD).
    pub fn needs_stream_before_mode_switch(self) -> bool {
        matches!(self, Autopilot::Px4)
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Autopilot::Px4 => "px4",
            Autopilot::ArduPilot => "ardupilot",
        }
    }
}

impl fmt::Display for Autopilot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The flight modes the bridge asks for or reports, independent of the flavour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FlightMode {
    /// External control: PX4 OFFBOARD, ArduPilot GUIDED.
    External,
    /// The autopilot holds position and altitude on its own, whatever the sticks say:
    /// PX4 AUTO.LOITER, ArduPilot BRAKE. (ArduPilot's LOITER is *not* this: see
    /// [`FlightMode::Loiter`].)
    Hold,
    /// ArduPilot LOITER: position hold whose climb rate comes from the pilot's throttle
    /// stick (`ArduCopter/mode_loiter.cpp`, `get_pilot_desired_climb_rate()`), so with no RC,
    /// or the stick low, the vehicle descends. The bridge reports it and never asks for it.
    /// PX4 has no such mode.
    Loiter,
    /// Land where the vehicle is: PX4 AUTO.LAND, ArduPilot LAND.
    Land,
    /// The autopilot's own take-off mode: PX4 AUTO.TAKEOFF (ArduPilot takes off inside GUIDED).
    Takeoff,
    /// Return to launch: PX4 AUTO.RTL, ArduPilot RTL.
    ReturnToLaunch,
    /// A position-controlled manual mode: PX4 POSCTL, ArduPilot POSHOLD.
    Position,
    /// Any other mode, by its raw `custom_mode`.
    Other(u32),
}

const PX4_MAIN_POSCTL: u32 = 3;
const PX4_MAIN_AUTO: u32 = 4;
const PX4_MAIN_OFFBOARD: u32 = 6;
const PX4_AUTO_TAKEOFF: u32 = 2;
const PX4_AUTO_LOITER: u32 = 3;
const PX4_AUTO_RTL: u32 = 5;
const PX4_AUTO_LAND: u32 = 6;

const APM_GUIDED: u32 = 4;
const APM_LOITER: u32 = 5;
const APM_RTL: u32 = 6;
const APM_LAND: u32 = 9;
const APM_POSHOLD: u32 = 16;
const APM_BRAKE: u32 = 17;

/// ArduCopter's name of a mode number the bridge does not fly (`ArduCopter/mode.h`).
pub fn ardupilot_mode_name(raw: u32) -> Option<&'static str> {
    Some(match raw {
        0 => "STABILIZE",
        1 => "ACRO",
        2 => "ALT_HOLD",
        3 => "AUTO",
        7 => "CIRCLE",
        11 => "DRIFT",
        13 => "SPORT",
        14 => "FLIP",
        15 => "AUTOTUNE",
        18 => "THROW",
        19 => "AVOID_ADSB",
        20 => "GUIDED_NOGPS",
        21 => "SMART_RTL",
        22 => "FLOWHOLD",
        23 => "FOLLOW",
        24 => "ZIGZAG",
        25 => "SYSTEMID",
        26 => "AUTOROTATE",
        27 => "AUTO_RTL",
        _ => return None,
    })
}

/// PX4 `custom_mode` from main and sub mode.
pub const fn px4_custom_mode(main: u32, sub: u32) -> u32 {
    (main << 16) | (sub << 24)
}

impl FlightMode {
    /// Decodes a HEARTBEAT `custom_mode` for `autopilot`.
    pub fn decode(autopilot: Autopilot, custom_mode: u32) -> Self {
        match autopilot {
            Autopilot::Px4 => {
                let main = (custom_mode >> 16) & 0xFF;
                let sub = (custom_mode >> 24) & 0xFF;
                match (main, sub) {
                    (PX4_MAIN_OFFBOARD, _) => FlightMode::External,
                    (PX4_MAIN_POSCTL, _) => FlightMode::Position,
                    (PX4_MAIN_AUTO, PX4_AUTO_LOITER) => FlightMode::Hold,
                    (PX4_MAIN_AUTO, PX4_AUTO_LAND) => FlightMode::Land,
                    (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF) => FlightMode::Takeoff,
                    (PX4_MAIN_AUTO, PX4_AUTO_RTL) => FlightMode::ReturnToLaunch,
                    _ => FlightMode::Other(custom_mode),
                }
            }
            Autopilot::ArduPilot => match custom_mode {
                APM_GUIDED => FlightMode::External,
                APM_BRAKE => FlightMode::Hold,
                APM_LOITER => FlightMode::Loiter,
                APM_LAND => FlightMode::Land,
                APM_RTL => FlightMode::ReturnToLaunch,
                APM_POSHOLD => FlightMode::Position,
                other => FlightMode::Other(other),
            },
        }
    }

    /// The `custom_mode` that selects this mode on `autopilot`, or `None` where the
    /// flavour has no such mode (ArduPilot has no take-off mode).
    pub fn custom_mode(self, autopilot: Autopilot) -> Option<u32> {
        match autopilot {
            Autopilot::Px4 => Some(match self {
                FlightMode::External => px4_custom_mode(PX4_MAIN_OFFBOARD, 0),
                FlightMode::Position => px4_custom_mode(PX4_MAIN_POSCTL, 0),
                FlightMode::Hold => px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER),
                FlightMode::Land => px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND),
                FlightMode::Takeoff => px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
                FlightMode::ReturnToLaunch => px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_RTL),
                FlightMode::Loiter => return None,
                FlightMode::Other(raw) => raw,
            }),
            Autopilot::ArduPilot => match self {
                FlightMode::External => Some(APM_GUIDED),
                FlightMode::Hold => Some(APM_BRAKE),
                FlightMode::Loiter => Some(APM_LOITER),
                FlightMode::Land => Some(APM_LAND),
                FlightMode::ReturnToLaunch => Some(APM_RTL),
                FlightMode::Position => Some(APM_POSHOLD),
                FlightMode::Takeoff => None,
                FlightMode::Other(raw) => Some(raw),
            },
        }
    }

    /// `MAV_CMD_DO_SET_MODE` parameters 1–3 selecting this mode on `autopilot`.
    pub fn set_mode_params(self, autopilot: Autopilot) -> Option<[f32; 3]> {
        let custom = self.custom_mode(autopilot)?;
        // param1: MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.
        Some(match autopilot {
            Autopilot::Px4 => [1.0, ((custom >> 16) & 0xFF) as f32, ((custom >> 24) & 0xFF) as f32],
            Autopilot::ArduPilot => [1.0, custom as f32, 0.0],
        })
    }

    /// Name as the flavour's ground stations show it.
    pub fn label(self, autopilot: Autopilot) -> String {
        match (autopilot, self) {
            (Autopilot::Px4, FlightMode::External) => "OFFBOARD".into(),
            (Autopilot::Px4, FlightMode::Hold) => "AUTO.LOITER".into(),
            (Autopilot::Px4, FlightMode::Land) => "AUTO.LAND".into(),
            (Autopilot::Px4, FlightMode::Takeoff) => "AUTO.TAKEOFF".into(),
            (Autopilot::Px4, FlightMode::ReturnToLaunch) => "AUTO.RTL".into(),
            (Autopilot::Px4, FlightMode::Position) => "POSCTL".into(),
            (Autopilot::ArduPilot, FlightMode::External) => "GUIDED".into(),
            (Autopilot::ArduPilot, FlightMode::Hold) => "BRAKE".into(),
            (Autopilot::ArduPilot, FlightMode::Loiter) => "LOITER".into(),
            (Autopilot::Px4, FlightMode::Loiter) => "LOITER (ArduPilot only)".into(),
            (Autopilot::ArduPilot, FlightMode::Land) => "LAND".into(),
            (Autopilot::ArduPilot, FlightMode::Takeoff) => "TAKEOFF".into(),
            (Autopilot::ArduPilot, FlightMode::ReturnToLaunch) => "RTL".into(),
            (Autopilot::ArduPilot, FlightMode::Position) => "POSHOLD".into(),
            (Autopilot::ArduPilot, FlightMode::Other(raw)) => match ardupilot_mode_name(raw) {
                Some(n) => n.into(),
                None => format!("custom({raw:#x})"),
            },
            (_, FlightMode::Other(raw)) => format!("custom({raw:#x})"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_offboard_encoding_matches_heartbeat() {
        assert_eq!(FlightMode::External.custom_mode(Autopilot::Px4), Some(0x60000));
        assert_eq!(FlightMode::External.set_mode_params(Autopilot::Px4), Some([1.0, 6.0, 0.0]));
        assert_eq!(FlightMode::Land.set_mode_params(Autopilot::Px4), Some([1.0, 4.0, 6.0]));
        assert_eq!(FlightMode::decode(Autopilot::Px4, 0x60000), FlightMode::External);
        assert_eq!(FlightMode::decode(Autopilot::Px4, px4_custom_mode(4, 3)), FlightMode::Hold);
    }

    #[test]
    fn ardupilot_guided_is_four() {
        assert_eq!(FlightMode::External.custom_mode(Autopilot::ArduPilot), Some(4));
        assert_eq!(FlightMode::External.set_mode_params(Autopilot::ArduPilot), Some([1.0, 4.0, 0.0]));
        assert_eq!(FlightMode::decode(Autopilot::ArduPilot, 9), FlightMode::Land);
        assert_eq!(FlightMode::decode(Autopilot::ArduPilot, 0), FlightMode::Other(0));
        assert_eq!(FlightMode::Takeoff.custom_mode(Autopilot::ArduPilot), None);
    }

    #[test]
    fn ardupilot_hold_is_brake_never_the_stick_driven_loiter() {
        // LOITER (5) takes its climb rate from the throttle stick: with no RC the vehicle
        // sinks. The stick-free hold is BRAKE (17).
        assert_eq!(FlightMode::Hold.custom_mode(Autopilot::ArduPilot), Some(17));
        assert_eq!(FlightMode::Hold.set_mode_params(Autopilot::ArduPilot), Some([1.0, 17.0, 0.0]));
        assert_eq!(FlightMode::decode(Autopilot::ArduPilot, 5), FlightMode::Loiter);
        assert_eq!(FlightMode::decode(Autopilot::ArduPilot, 5).label(Autopilot::ArduPilot), "LOITER");
        assert_eq!(FlightMode::decode(Autopilot::ArduPilot, 17).label(Autopilot::ArduPilot), "BRAKE");
        // PX4's AUTO.LOITER holds altitude without sticks; PX4 has no stick-climb loiter.
        assert_eq!(FlightMode::Hold.set_mode_params(Autopilot::Px4), Some([1.0, 4.0, 3.0]));
        assert_eq!(FlightMode::Loiter.custom_mode(Autopilot::Px4), None);
        // Modes the bridge does not fly still read as ground stations show them.
        assert_eq!(FlightMode::decode(Autopilot::ArduPilot, 0).label(Autopilot::ArduPilot), "STABILIZE");
        assert_eq!(FlightMode::decode(Autopilot::ArduPilot, 99).label(Autopilot::ArduPilot), "custom(0x63)");
    }

    #[test]
    fn every_named_mode_round_trips() {
        for ap in [Autopilot::Px4, Autopilot::ArduPilot] {
            for m in [
                FlightMode::External,
                FlightMode::Hold,
                FlightMode::Land,
                FlightMode::Takeoff,
                FlightMode::ReturnToLaunch,
                FlightMode::Position,
                FlightMode::Loiter,
            ] {
                if let Some(c) = m.custom_mode(ap) {
                    assert_eq!(FlightMode::decode(ap, c), m, "{ap} {m:?}");
                }
            }
        }
        assert_eq!(Autopilot::from_mav_autopilot(12), Some(Autopilot::Px4));
        assert_eq!(Autopilot::from_mav_autopilot(3), Some(Autopilot::ArduPilot));
        assert_eq!(Autopilot::from_mav_autopilot(8), None);
    }
}
