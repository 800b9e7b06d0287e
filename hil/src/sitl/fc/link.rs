//! What goes out to the companion computer: heartbeat, telemetry, health, texts, answers.

use super::{FlightController, Output};
use crate::sitl::config::Flavour;
use aerodpo_bridge::dialect as mav;

impl FlightController {
    pub(super) fn send(&mut self, msg: mav::MavMessage) {
        self.out.push_back(Output::Mavlink(msg));
    }

    pub(super) fn send_heartbeat(&mut self) {
        let mut base = mav::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.armed {
            base |= mav::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let hb = mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
            custom_mode: self.mode.custom_mode(self.cfg.flavour),
            mavtype: mav::MavType::MAV_TYPE_QUADROTOR,
            autopilot: match self.cfg.flavour {
                Flavour::Px4 => mav::MavAutopilot::MAV_AUTOPILOT_PX4,
                Flavour::Ardupilot => mav::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            },
            base_mode: base,
            system_status: if self.armed { mav::MavState::MAV_STATE_ACTIVE } else { mav::MavState::MAV_STATE_STANDBY },
            mavlink_version: 3,
        });
        self.send(hb);
    }

    pub(super) fn send_state(&mut self) {
        let p = self.pose();
        let vel = self.velocity();
        let t = self.boot_ms();
        self.send(mav::MavMessage::LOCAL_POSITION_NED(mav::LOCAL_POSITION_NED_DATA {
            time_boot_ms: t,
            x: p.position.north,
            y: p.position.east,
            z: p.position.down,
            vx: vel.north,
            vy: vel.east,
            vz: vel.down,
        }));
        self.send(mav::MavMessage::ATTITUDE(mav::ATTITUDE_DATA {
            time_boot_ms: t,
            roll: 0.0,
            pitch: 0.0,
            yaw: p.yaw_rad,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: 0.0,
        }));
    }

    /// SYS_STATUS with the pre-arm health bit, EKF_STATUS_REPORT (ArduPilot), and the
    /// periodic pre-arm complaint while there is no position estimate.
    pub(super) fn send_health(&mut self) {
        const PREARM: u32 = 0x1000_0000;
        let ready = self.position_estimate() || self.armed;
        let bits = mav::MavSysStatusSensor::from_bits_retain(PREARM);
        self.send(mav::MavMessage::SYS_STATUS(mav::SYS_STATUS_DATA {
            onboard_control_sensors_present: bits,
            onboard_control_sensors_enabled: bits,
            onboard_control_sensors_health: if ready { bits } else { mav::MavSysStatusSensor::empty() },
            battery_remaining: -1,
            voltage_battery: u16::MAX,
            ..Default::default()
        }));
        if self.cfg.flavour == Flavour::Ardupilot {
            // With: attitude, velocities, horizontal position (rel, abs, predicted), vertical.
            // Without: attitude and velocities in constant-position mode.
            let flags: u16 = if ready { 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512 } else { 1 | 2 | 4 | 128 };
            self.send(mav::MavMessage::EKF_STATUS_REPORT(mav::EKF_STATUS_REPORT_DATA {
                flags: mav::EkfStatusFlags::from_bits_retain(flags),
                ..Default::default()
            }));
        }
        if !ready && self.last_prearm_text_ms.is_none_or(|t| self.now_ms >= t + 30_000) {
            self.last_prearm_text_ms = Some(self.now_ms);
            let text = match self.cfg.flavour {
                Flavour::Ardupilot => "PreArm: Need Position Estimate",
                Flavour::Px4 => "Preflight Fail: No valid position estimate",
            };
            self.status_text(mav::MavSeverity::MAV_SEVERITY_CRITICAL, text);
        }
    }

    pub(super) fn status_text(&mut self, severity: mav::MavSeverity, text: &str) {
        let msg = mav::MavMessage::STATUSTEXT(mav::STATUSTEXT_DATA { severity, text: text.into() });
        self.send(msg);
        self.event(format!("STATUSTEXT {text}"));
    }

    pub(super) fn ack(&mut self, command: mav::MavCmd, result: mav::MavResult) {
        self.send(mav::MavMessage::COMMAND_ACK(mav::COMMAND_ACK_DATA { command, result }));
    }
}
