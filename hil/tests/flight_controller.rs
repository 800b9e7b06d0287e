//! The endpoint's flight controller as a pure state machine: no socket, no camera, no wall
//! clock. Each test drives it with MAVLink messages and 20 ms ticks and reads what it does.

use aerodpo_bridge::dialect as mav;
use aerodpo_bridge::{Autopilot, FlightMode};
use aerodpo_core::{ActionBins, Decision, MotionPrimitive};
use aerodpo_hil::sitl::{
    Drive, FcConfig, Flavour, FlightController, Mode, Output, Phase, LAND_FAST_MPS, OFFBOARD_LOSS_MS, SUBSTEP_MS,
};
use aerodpo_runtime::bridge_sink::{announce_params, ANNOUNCE_COMMAND};
use aerodpo_sim::{Catalog, EndReason, Episode, Split, Status};

fn episode() -> Episode {
    let catalog = Catalog::new();
    let route = catalog.route(Split::Seen, 3).expect("route");
    Episode::new(catalog.world(route.map), route)
}

fn fc(flavour: Flavour, position_after_s: f64, rc_throttle_us: f32) -> FlightController {
    let cfg = FcConfig {
        flavour,
        drive: Drive::Tracker,
        loss_land_s: 2.0,
        position_after_s,
        rc_throttle_us,
        camera_hz: None,
    };
    FlightController::new(cfg, episode())
}

fn autopilot(f: Flavour) -> Autopilot {
    match f {
        Flavour::Px4 => Autopilot::Px4,
        Flavour::Ardupilot => Autopilot::ArduPilot,
    }
}

fn drain(fc: &mut FlightController) -> Vec<Output> {
    std::iter::from_fn(|| fc.next_output()).collect()
}

fn command(command: mav::MavCmd, p: [f32; 7]) -> mav::MavMessage {
    aerodpo_bridge::command_long((1, 1), command, p, 0)
}

fn set_mode(f: Flavour, m: FlightMode) -> mav::MavMessage {
    let p = m.set_mode_params(autopilot(f)).expect("mode params");
    command(mav::MavCmd::MAV_CMD_DO_SET_MODE, [p[0], p[1], p[2], 0.0, 0.0, 0.0, 0.0])
}

fn arm() -> mav::MavMessage {
    command(mav::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
}

/// A position + yaw setpoint in LOCAL_NED where the vehicle is, stamped `t_ms`.
fn setpoint(fc: &FlightController, t_ms: u32, frame: mav::MavFrame) -> mav::MavMessage {
    let p = fc.pose();
    let ignore = 0b111_000 | 0b111_000_000 | (1 << 11);
    mav::MavMessage::SET_POSITION_TARGET_LOCAL_NED(mav::SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms: t_ms,
        x: p.position.north,
        y: p.position.east,
        z: p.position.down,
        yaw: p.yaw_rad,
        type_mask: mav::PositionTargetTypemask::from_bits_retain(ignore),
        coordinate_frame: frame,
        ..Default::default()
    })
}

fn acks(out: &[Output]) -> Vec<(mav::MavCmd, mav::MavResult)> {
    out.iter()
        .filter_map(|o| match o {
            Output::Mavlink(mav::MavMessage::COMMAND_ACK(a)) => Some((a.command, a.result)),
            _ => None,
        })
        .collect()
}

fn texts(out: &[Output]) -> Vec<String> {
    out.iter()
        .filter_map(|o| match o {
            Output::Mavlink(mav::MavMessage::STATUSTEXT(t)) => Some(t.text.to_str().unwrap_or("").to_string()),
            _ => None,
        })
        .collect()
}

/// Ticks `ms` of simulated time, sending a setpoint every 100 ms (10 Hz) when `stream`.
fn fly(fc: &mut FlightController, ms: u64, stream: bool) -> Vec<Output> {
    let mut out = Vec::new();
    for _ in 0..ms / SUBSTEP_MS {
        if stream && fc.now_ms().is_multiple_of(100) {
            let sp = setpoint(fc, fc.now_ms() as u32, mav::MavFrame::MAV_FRAME_LOCAL_NED);
            fc.receive(sp);
        }
        fc.tick();
        out.extend(drain(fc));
    }
    out
}

/// PX4 from the pad to the first frame: a warm stream, OFFBOARD, arm.
fn px4_in_mission() -> FlightController {
    let mut fc = fc(Flavour::Px4, 0.0, 1500.0);
    fly(&mut fc, 1200, true);
    fc.receive(set_mode(Flavour::Px4, FlightMode::External));
    fc.receive(arm());
    let out = drain(&mut fc);
    assert_eq!(
        acks(&out),
        [
            (mav::MavCmd::MAV_CMD_DO_SET_MODE, mav::MavResult::MAV_RESULT_ACCEPTED),
            (mav::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, mav::MavResult::MAV_RESULT_ACCEPTED)
        ]
    );
    let started = out.iter().position(|o| matches!(o, Output::MissionStarted)).expect("mission started");
    assert!(matches!(out[started + 1], Output::Frame), "the first frame follows the mission start");
    assert_eq!((fc.phase(), fc.mode(), fc.armed()), (Phase::Await, Mode::External, true));
    fc
}

#[test]
fn px4_refuses_offboard_without_a_warm_stream() {
    let mut fc = fc(Flavour::Px4, 0.0, 1500.0);
    // Half a second of stream is not "> 2 Hz for > 1 s".
    fly(&mut fc, 500, true);
    fc.receive(set_mode(Flavour::Px4, FlightMode::External));
    let out = drain(&mut fc);
    assert_eq!(acks(&out), [(mav::MavCmd::MAV_CMD_DO_SET_MODE, mav::MavResult::MAV_RESULT_TEMPORARILY_REJECTED)]);
    assert_eq!(fc.mode(), Mode::Manual);
    assert!(fc.events().iter().any(|e| e.what.starts_with("OFFBOARD refused")));
}

#[test]
fn an_announced_primitive_flies_exactly_as_the_episode_steps_it() {
    let mut fc = px4_in_mission();
    let mut reference = episode();
    for (f, d, y) in [(60u8, 49u8, 49u8), (30, 40, 70), (80, 52, 30)] {
        let decision = Decision::new(ActionBins::new(f, d, y).unwrap());
        let m = MotionPrimitive::new(fc.pose(), &decision.action());
        fc.receive(command(ANNOUNCE_COMMAND, announce_params(&m)));
        let out = drain(&mut fc);
        assert_eq!(acks(&out), [(ANNOUNCE_COMMAND, mav::MavResult::MAV_RESULT_IN_PROGRESS)]);
        assert!(matches!(out.last(), Some(Output::ActionBegan)));
        assert_eq!(fc.phase(), Phase::Acting);
        // A retry of the running announcement is answered IN_PROGRESS, not started again.
        fc.receive(command(ANNOUNCE_COMMAND, announce_params(&m)));
        assert_eq!(acks(&drain(&mut fc)), [(ANNOUNCE_COMMAND, mav::MavResult::MAV_RESULT_IN_PROGRESS)]);
        let mut out = Vec::new();
        while fc.phase() == Phase::Acting {
            out.extend(fly(&mut fc, SUBSTEP_MS, true));
        }
        // The state, then the frame, then the answer.
        let fin = out.iter().position(|o| matches!(o, Output::ActionFinished { why: "done", .. })).expect("finished");
        let frame = out.iter().position(|o| matches!(o, Output::Frame)).expect("next frame");
        let ack = out
            .iter()
            .position(|o| matches!(o, Output::Mavlink(mav::MavMessage::COMMAND_ACK(a)) if a.result == mav::MavResult::MAV_RESULT_ACCEPTED))
            .expect("accepted");
        assert!(fin < frame && frame < ack, "{fin} {frame} {ack}");
        reference.step(&decision);
        assert_eq!(fc.episode().pose(), reference.pose(), "bit-identical to Episode::step");
        assert_eq!(fc.episode().steps(), reference.steps());
    }
    assert_eq!(fc.stats_mut().unmatched_primitives, 0);
    assert_eq!(fc.stats_mut().start_mismatches, 0);
}

#[test]
fn px4_offboard_loss_holds_then_lands_touches_down_and_disarms() {
    let mut fc = px4_in_mission();
    // The stream stops: after COM_OF_LOSS_T the failsafe holds.
    let out = fly(&mut fc, OFFBOARD_LOSS_MS + 2 * SUBSTEP_MS, false);
    assert!(texts(&out).contains(&"Failsafe: offboard lost, holding".to_string()), "{:?}", texts(&out));
    assert_eq!((fc.mode(), fc.phase()), (Mode::Hold, Phase::Ended));
    assert!(fc.autopilot_busy());
    // After the hold time (2 s here) it lands.
    let out = fly(&mut fc, 2100, false);
    assert!(texts(&out).contains(&"Failsafe: landing".to_string()));
    assert_eq!(fc.mode(), Mode::Land);
    let z0 = fc.pose().position.down;
    fly(&mut fc, 1000, false);
    let sink = fc.pose().position.down - z0;
    assert!((sink - LAND_FAST_MPS).abs() < 0.05, "descends at MPC_Z_V_AUTO_DN: {sink} m in 1 s");
    // Down to the surface, then disarmed after COM_DISARM_LAND.
    let mut t = 0;
    while fc.armed() && t < 600_000 {
        fly(&mut fc, 1000, false);
        t += 1000;
    }
    assert!(!fc.armed(), "disarmed after the touchdown");
    let td = fc.touchdown().expect("touchdown");
    let surface = fc.episode().world().surface_height(td.position.north, td.position.east);
    assert!((td.surface_m - surface).abs() < 1e-4 && (td.position.altitude() - surface).abs() < 1e-4);
    assert!(!fc.autopilot_busy());
}

#[test]
fn ardupilot_refuses_to_arm_without_a_position_estimate_and_says_why_after_the_ack() {
    let mut fc = fc(Flavour::Ardupilot, 5.0, 1500.0);
    fly(&mut fc, 200, false);
    fc.receive(set_mode(Flavour::Ardupilot, FlightMode::External));
    fc.receive(arm());
    let out = drain(&mut fc);
    assert_eq!(
        acks(&out),
        [
            (mav::MavCmd::MAV_CMD_DO_SET_MODE, mav::MavResult::MAV_RESULT_ACCEPTED),
            (mav::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, mav::MavResult::MAV_RESULT_FAILED)
        ]
    );
    assert!(texts(&out).is_empty(), "the reason follows the ACK, not with it");
    let next = fly(&mut fc, SUBSTEP_MS, false);
    assert_eq!(texts(&next), ["Arm: Need Position Estimate"]);
    assert!(!fc.armed());
    // Once the EKF has a position, GUIDED needs no stream: arming starts the mission.
    fly(&mut fc, 5000, false);
    fc.receive(arm());
    let out = drain(&mut fc);
    assert_eq!(acks(&out), [(mav::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, mav::MavResult::MAV_RESULT_ACCEPTED)]);
    assert_eq!(fc.phase(), Phase::Await);
}

fn ardupilot_in_mission(rc_throttle_us: f32) -> FlightController {
    let mut fc = fc(Flavour::Ardupilot, 0.0, rc_throttle_us);
    fc.receive(set_mode(Flavour::Ardupilot, FlightMode::External));
    fc.receive(arm());
    drain(&mut fc);
    assert_eq!(fc.phase(), Phase::Await);
    fc
}

#[test]
fn ardupilot_loiter_with_the_stick_low_sinks_to_the_surface_and_hits_it_hard() {
    let mut fc = ardupilot_in_mission(1000.0);
    fc.receive(set_mode(Flavour::Ardupilot, FlightMode::Hold));
    fc.receive(command(mav::MavCmd::MAV_CMD_DO_SET_MODE, [1.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0]));
    drain(&mut fc);
    assert_eq!(fc.mode(), Mode::Loiter);
    assert_eq!(fc.phase(), Phase::Ended, "the stick flies now, not the policy");
    let mut out = Vec::new();
    for _ in 0..600 {
        out.extend(fly(&mut fc, 1000, false));
        if fc.touchdown().is_some() {
            break;
        }
    }
    assert!(texts(&out).contains(&"SIM Hit ground at 2.50 m/s".to_string()), "{:?}", texts(&out));
    assert_eq!(fc.stats_mut().hard_touchdowns, 1);
}

#[test]
#[allow(deprecated)] // MAV_FRAME_BODY_OFFSET_NED: ArduCopter still takes it
fn ardupilot_guided_stops_on_a_setpoint_in_an_unsupported_frame() {
    let mut fc = ardupilot_in_mission(1500.0);
    let sp = setpoint(&fc, 0, mav::MavFrame::MAV_FRAME_GLOBAL);
    fc.receive(sp);
    drain(&mut fc);
    assert_eq!(fc.stats_mut().setpoints_ignored, 1);
    assert!(fc.events().iter().any(|e| e.what.starts_with("GUIDED stopped: setpoint in unsupported frame")));
    // The offset frames PX4 lacks are ArduCopter's.
    let sp = setpoint(&fc, 0, mav::MavFrame::MAV_FRAME_BODY_OFFSET_NED);
    fc.receive(sp);
    assert_eq!(fc.stats_mut().setpoints, 1);
}

#[test]
fn land_while_waiting_for_a_decision_is_the_stop_decision() {
    let mut fc = px4_in_mission();
    fc.receive(set_mode(Flavour::Px4, FlightMode::Land));
    drain(&mut fc);
    assert_eq!((fc.mode(), fc.phase()), (Mode::Land, Phase::Ended));
    assert!(matches!(fc.episode().status(), Status::Ended(EndReason::StoppedFar | EndReason::Success)));
    // No way back to external control once the landing began.
    fc.receive(set_mode(Flavour::Px4, FlightMode::External));
    assert_eq!(acks(&drain(&mut fc)), [(mav::MavCmd::MAV_CMD_DO_SET_MODE, mav::MavResult::MAV_RESULT_DENIED)]);
}

#[test]
fn frozen_time_keeps_the_link_alive_with_the_same_stamps() {
    let mut fc = px4_in_mission();
    fc.keep_alive();
    fc.keep_alive();
    let stamps: Vec<u32> = drain(&mut fc)
        .iter()
        .filter_map(|o| match o {
            Output::Mavlink(mav::MavMessage::LOCAL_POSITION_NED(p)) => Some(p.time_boot_ms),
            _ => None,
        })
        .collect();
    assert_eq!(stamps.len(), 2);
    assert_eq!(stamps[0], stamps[1]);
    // A repeated frame re-sends no answer before any primitive was answered.
    fc.repeat_frame();
    let out = drain(&mut fc);
    assert!(matches!(out[..], [Output::Frame]), "{out:?}");
}
