//! The autopilots' rules the endpoint imitates: their default parameters, modes and
//! the guided-timeout behaviour, each with the source it comes from. Pure functions.

use super::config::Flavour;
use aerodpo_core::{ActionBins, Decision, MotionPrimitive, Ned, Pose};
use aerodpo_sim::Setpoint;

/// Simulated time per physics sub-step, ms (the world's 50 Hz).
pub const SUBSTEP_MS: u64 = 20;
/// In lockstep, simulated time may run this far past the last setpoint received, ms.
pub const LOCKSTEP_WINDOW_MS: u64 = 100;
/// PX4 `COM_OF_LOSS_T`: offboard loss after this long without a setpoint, ms.
pub const OFFBOARD_LOSS_MS: u64 = 1000;
/// ArduPilot `GUID_TIMEOUT`, ms.
pub const GUID_TIMEOUT_MS: u64 = 3000;
/// Descent rate of LAND above the slow-down height (PX4 `MPC_Z_V_AUTO_DN`, ArduPilot `WPNAV_SPEED_DN`), m/s.
pub const LAND_FAST_MPS: f32 = 1.5;
/// Height above the surface where LAND slows down (PX4 `MPC_LAND_ALT1`, ArduPilot `LAND_ALT_LOW`), m.
pub const LAND_SLOW_ALT_M: f32 = 10.0;
/// PX4 `MPC_LAND_ALT2`: below it PX4 descends at `MPC_LAND_SPEED`, m.
pub const PX4_LAND_ALT2_M: f32 = 5.0;
/// PX4 `MPC_LAND_SPEED`, m/s.
pub const PX4_LAND_SPEED_MPS: f32 = 0.7;
/// ArduPilot `LAND_SPEED`, m/s.
pub const ARDUPILOT_LAND_SPEED_MPS: f32 = 0.5;

/// LAND's descent rate at `agl_m` above the surface, m/s (the stack's default parameters).
pub fn land_rate_mps(flavour: Flavour, agl_m: f32) -> f32 {
    match flavour {
        Flavour::Px4 if agl_m >= LAND_SLOW_ALT_M => LAND_FAST_MPS,
        Flavour::Px4 if agl_m <= PX4_LAND_ALT2_M => PX4_LAND_SPEED_MPS,
        Flavour::Px4 => {
            let k = (agl_m - PX4_LAND_ALT2_M) / (LAND_SLOW_ALT_M - PX4_LAND_ALT2_M);
            PX4_LAND_SPEED_MPS + k * (LAND_FAST_MPS - PX4_LAND_SPEED_MPS)
        }
        Flavour::Ardupilot if agl_m >= LAND_SLOW_ALT_M => LAND_FAST_MPS,
        Flavour::Ardupilot => ARDUPILOT_LAND_SPEED_MPS,
    }
}

/// Simulated time from touchdown to disarm (PX4 `COM_DISARM_LAND`; ArduPilot's land detector), ms.
pub fn disarm_after_touchdown_ms(flavour: Flavour) -> u64 {
    match flavour {
        Flavour::Px4 => 2000,
        Flavour::Ardupilot => 1000,
    }
}
/// Our MAVLink system and component id (an autopilot).
pub const SYSTEM_ID: u8 = 1;
/// Our component id.
pub const COMPONENT_ID: u8 = 1;

/// ArduCopter `THR_DZ`: the throttle dead zone around mid-stick, in control units (0–1000).
pub const THR_DZ: f32 = 100.0;
/// ArduCopter `PILOT_SPEED_UP` / `PILOT_SPEED_DN` (0 = up's), m/s.
pub const PILOT_SPEED_MPS: f32 = 2.5;
/// The world's EKF origin (it has no geodesy): ArduPilot's SITL home, CMAC.
pub const EKF_ORIGIN: (i32, i32, i32) = (-353_632_621, 1_491_652_374, 584_090);

/// `Copter::get_pilot_desired_climb_rate()`: the climb rate the throttle stick asks for, m/s up.
pub fn pilot_climb_rate_mps(throttle_us: f32) -> f32 {
    let control = (throttle_us - 1000.0).clamp(0.0, 1000.0);
    let (bottom, top) = (500.0 - THR_DZ, 500.0 + THR_DZ);
    if control < bottom {
        PILOT_SPEED_MPS * (control - bottom) / bottom
    } else if control > top {
        PILOT_SPEED_MPS * (control - top) / (1000.0 - top)
    } else {
        0.0
    }
}

/// The flight mode of the emulated autopilot (each flavour has its own numbers and names).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// On the pad, not in external control (PX4 POSCTL, ArduPilot STABILIZE).
    Manual,
    /// OFFBOARD / GUIDED.
    External,
    /// AUTO.LOITER / BRAKE: holds without pilot input.
    Hold,
    /// ArduPilot LOITER: climb rate from the throttle stick.
    Loiter,
    /// AUTO.LAND / LAND.
    Land,
}

impl Mode {
    /// HEARTBEAT `custom_mode` of this mode under flavour `f`.
    pub fn custom_mode(self, f: Flavour) -> u32 {
        let px4 = |main: u32, sub: u32| (main << 16) | (sub << 24);
        match (f, self) {
            (Flavour::Px4, Mode::Manual) => px4(3, 0),
            (Flavour::Px4, Mode::External) => px4(6, 0),
            (Flavour::Px4, Mode::Hold) => px4(4, 3),
            (Flavour::Px4, Mode::Land) => px4(4, 6),
            // Never entered on PX4 (no such mode); reported as AUTO.LOITER if it were.
            (Flavour::Px4, Mode::Loiter) => px4(4, 3),
            (Flavour::Ardupilot, Mode::Manual) => 0,
            (Flavour::Ardupilot, Mode::External) => 4,
            (Flavour::Ardupilot, Mode::Hold) => 17,
            (Flavour::Ardupilot, Mode::Loiter) => 5,
            (Flavour::Ardupilot, Mode::Land) => 9,
        }
    }
    /// The mode's name as the flavour's ground stations show it.
    pub fn label(self, f: Flavour) -> &'static str {
        match (f, self) {
            (Flavour::Px4, Mode::Manual) => "POSCTL",
            (Flavour::Px4, Mode::External) => "OFFBOARD",
            (Flavour::Px4, Mode::Hold) => "AUTO.LOITER",
            (Flavour::Px4, Mode::Land) => "AUTO.LAND",
            (Flavour::Px4, Mode::Loiter) => "AUTO.LOITER",
            (Flavour::Ardupilot, Mode::Manual) => "STABILIZE",
            (Flavour::Ardupilot, Mode::External) => "GUIDED",
            (Flavour::Ardupilot, Mode::Hold) => "BRAKE",
            (Flavour::Ardupilot, Mode::Loiter) => "LOITER",
            (Flavour::Ardupilot, Mode::Land) => "LAND",
        }
    }
    /// The mode a DO_SET_MODE (param2, param3) asks for.
    pub fn requested(f: Flavour, p2: f32, p3: f32) -> Option<Mode> {
        let (main, sub) = (p2 as u32, p3 as u32);
        match f {
            Flavour::Px4 => match (main, sub) {
                (6, _) => Some(Mode::External),
                (4, 3) => Some(Mode::Hold),
                (4, 6) => Some(Mode::Land),
                (3, _) | (2, _) => Some(Mode::Manual),
                _ => None,
            },
            Flavour::Ardupilot => match main {
                4 => Some(Mode::External),
                17 => Some(Mode::Hold),
                5 => Some(Mode::Loiter),
                9 => Some(Mode::Land),
                0 | 2 => Some(Mode::Manual),
                _ => None,
            },
        }
    }
}

/// What ArduCopter flies once `GUID_TIMEOUT` passed without a new target: `sp` is the
/// setpoint as it would be flown now, `last` the last one received (`rate`: its yaw was a rate).
pub fn guided_timeout(sp: Setpoint, last: Setpoint, rate: bool) -> Setpoint {
    match last.position {
        // Velocity control: zero velocity, heading held.
        None => Setpoint::HOLD,
        // Position (+ velocity) control: the position is held, the velocity feed-forward
        // zeroed, a yaw rate stopped (heading held).
        Some(p) => Setpoint { position: Some(p), velocity: None, yaw_rad: if rate { None } else { sp.yaw_rad } },
    }
}

/// The decision whose primitive from `pose` is exactly `target` (heading and position), if any.
pub fn decision_for(pose: Pose, target_pos: Ned, target_yaw: f32) -> Option<Decision> {
    let prim = |f: u8, d: u8, y: u8| {
        ActionBins::new(f, d, y).ok().map(|b| MotionPrimitive::new(pose, &Decision::new(b).action()))
    };
    let y = (0..=98u8).find(|&y| prim(0, 49, y).is_some_and(|m| m.target_yaw_rad.to_bits() == target_yaw.to_bits()))?;
    let d = (0..=98u8)
        .find(|&d| prim(0, d, y).is_some_and(|m| m.target_position.down.to_bits() == target_pos.down.to_bits()))?;
    let f = (0..=98u8).find(|&f| {
        prim(f, d, y).is_some_and(|m| {
            m.target_position.north.to_bits() == target_pos.north.to_bits()
                && m.target_position.east.to_bits() == target_pos.east.to_bits()
        })
    })?;
    let dec = Decision::new(ActionBins::new(f, d, y).ok()?);
    // `00 49 49` is the stop; a primitive never announces a stop.
    (!dec.is_stop()).then_some(dec)
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerodpo_bridge::{Autopilot, FlightMode};

    #[test]
    fn every_non_stop_decision_is_recovered_from_its_primitive() {
        let poses = [
            Pose { position: Ned::new(3.5, -20.25, -12.0), yaw_rad: 0.3 },
            Pose { position: Ned::new(-150.0, 77.7, -40.5), yaw_rad: -3.1 },
        ];
        for pose in poses {
            for (f, d, y) in [(0u8, 49u8, 50u8), (88, 44, 44), (98, 0, 98), (11, 88, 88), (40, 60, 10)] {
                let dec = Decision::new(ActionBins::new(f, d, y).unwrap());
                let m = MotionPrimitive::new(pose, &dec.action());
                let back = decision_for(pose, m.target_position, m.target_yaw_rad).expect("recovered");
                let m2 = MotionPrimitive::new(pose, &back.action());
                assert_eq!(m2, m, "{dec} -> {back}");
            }
        }
        // A target no action reaches exactly.
        let p = poses[0];
        assert!(decision_for(p, p.position + Ned::new(0.123, 0.0, 0.0), p.yaw_rad + 0.0001).is_none());
    }

    #[test]
    fn modes_speak_the_bridge_dialect() {
        for (f, ap) in [(Flavour::Px4, Autopilot::Px4), (Flavour::Ardupilot, Autopilot::ArduPilot)] {
            for (m, want) in
                [(Mode::External, FlightMode::External), (Mode::Hold, FlightMode::Hold), (Mode::Land, FlightMode::Land)]
            {
                assert_eq!(FlightMode::decode(ap, m.custom_mode(f)), want);
                let p = want.set_mode_params(ap).unwrap();
                assert_eq!(Mode::requested(f, p[1], p[2]), Some(m));
                assert_eq!(m.label(f), want.label(ap));
            }
        }
    }

    #[test]
    fn land_descends_at_each_stacks_default_rates() {
        assert_eq!(land_rate_mps(Flavour::Px4, 30.0), LAND_FAST_MPS);
        assert_eq!(land_rate_mps(Flavour::Px4, 3.0), PX4_LAND_SPEED_MPS);
        // Blended between MPC_LAND_ALT1 and MPC_LAND_ALT2.
        assert!((land_rate_mps(Flavour::Px4, 7.5) - 1.1).abs() < 1e-6);
        assert_eq!(land_rate_mps(Flavour::Ardupilot, 30.0), LAND_FAST_MPS);
        assert_eq!(land_rate_mps(Flavour::Ardupilot, 9.9), ARDUPILOT_LAND_SPEED_MPS);
        assert!(disarm_after_touchdown_ms(Flavour::Px4) > disarm_after_touchdown_ms(Flavour::Ardupilot));
    }

    #[test]
    fn guided_timeout_stops_velocity_and_yaw_rate_but_holds_a_position() {
        let v = Setpoint { position: None, velocity: Some(Ned::new(2.0, 0.0, 0.0)), yaw_rad: Some(0.3) };
        assert_eq!(guided_timeout(v, v, true), Setpoint::HOLD);
        let p = Ned::new(10.0, -4.0, -20.0);
        let pv = Setpoint { position: Some(p), velocity: Some(Ned::new(1.0, 0.0, 0.0)), yaw_rad: Some(1.0) };
        let after = guided_timeout(pv, pv, false);
        assert_eq!((after.position, after.velocity, after.yaw_rad), (Some(p), None, Some(1.0)));
        // A yaw rate stops (heading held); the position stays the target.
        let after = guided_timeout(pv, pv, true);
        assert_eq!((after.position, after.yaw_rad), (Some(p), None));
    }
}
