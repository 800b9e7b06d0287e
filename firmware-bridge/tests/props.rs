//! Properties: no setpoint ever leaves the geofence / altitude band or exceeds a limit,
//! whatever the targets and vehicle poses; telemetry ingest of arbitrary bytes never panics.

use aerodpo_bridge::dialect as mav;
use aerodpo_bridge::{
    BodyVelocity, Geofence, Limits, MotionTarget, Setpoint, SetpointLimiter, StreamConfig, StreamCore, Telemetry,
};
use aerodpo_core::{Action, MotionPrimitive, Ned, Pose};
use proptest::prelude::*;
use std::time::Duration;

const EPS: f32 = 2e-3;

fn any_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        8 => -500.0f32..500.0,
        1 => prop::num::f32::ANY,
        1 => Just(f32::NAN),
        1 => prop_oneof![Just(f32::INFINITY), Just(f32::NEG_INFINITY), Just(1e30f32), Just(-1e30f32)],
    ]
}

fn any_ned() -> impl Strategy<Value = Ned> {
    (any_f32(), any_f32(), any_f32()).prop_map(|(n, e, d)| Ned::new(n, e, d))
}

fn finite_ned() -> impl Strategy<Value = Ned> {
    (-400.0f32..400.0, -400.0f32..400.0, -120.0f32..20.0).prop_map(|(n, e, d)| Ned::new(n, e, d))
}

fn limits() -> impl Strategy<Value = Limits> {
    let fence = prop_oneof![
        (-50.0f32..50.0, -50.0f32..50.0, 1.0f32..300.0).prop_map(|(n, e, r)| Geofence::Cylinder {
            center_north_m: n,
            center_east_m: e,
            radius_m: r
        }),
        (-100.0f32..100.0, 1.0f32..200.0, -100.0f32..100.0, 1.0f32..200.0).prop_map(|(n, w, e, h)| Geofence::Box {
            min_north_m: n,
            max_north_m: n + w,
            min_east_m: e,
            max_east_m: e + h
        }),
    ];
    (0.1f32..5.0, 0.1f32..3.0, 0.1f32..2.0, 0.0f32..10.0, 1.0f32..100.0, fence).prop_map(|(h, v, y, lo, span, g)| {
        Limits {
            max_horizontal_speed_mps: h,
            max_vertical_speed_mps: v,
            max_yaw_rate_rps: y,
            min_altitude_m: lo,
            max_altitude_m: lo + span,
            geofence: g,
        }
    })
}

fn target() -> impl Strategy<Value = MotionTarget> {
    let pose = (any_ned(), any_f32()).prop_map(|(p, y)| Pose { position: p, yaw_rad: y });
    let action =
        (0.0f32..5.0, -5.0f32..5.0, -1.1f32..1.1).prop_map(|(f, d, y)| Action { forward_m: f, down_m: d, yaw_rad: y });
    prop_oneof![
        (finite_ned(), -3.2f32..3.2, action)
            .prop_map(|(p, y, a)| MotionTarget::Primitive(MotionPrimitive::new(Pose { position: p, yaw_rad: y }, &a))),
        Just(MotionTarget::Hold),
        pose.prop_map(MotionTarget::HoldAt),
        (any_f32(), any_f32(), any_f32(), any_f32()).prop_map(|(f, r, d, y)| MotionTarget::Velocity(BodyVelocity {
            forward_mps: f,
            right_mps: r,
            down_mps: d,
            yaw_rate_rps: y
        })),
    ]
}

fn dist_outside(l: &Limits, p: Ned) -> f32 {
    (l.project(p) - p).norm()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// The limiter alone: arbitrary (even non-finite) goals, arbitrary time steps.
    #[test]
    fn limiter_keeps_every_position_setpoint_inside_and_slow(
        l in limits(),
        start in finite_ned(),
        goals in prop::collection::vec((any_ned(), any_f32(), 1u64..200), 1..60),
    ) {
        let max_dt = Duration::from_millis(100);
        let mut lim = SetpointLimiter::new(l, max_dt);
        let mut now = Duration::ZERO;
        lim.reseed(Pose { position: start, yaw_rad: 0.0 }, now);
        let mut prev = lim.last().unwrap();
        prop_assert!(l.contains(prev.position));
        for (g, yaw, dt_ms) in goals {
            let dt = Duration::from_millis(dt_ms);
            now += dt;
            let (p, y) = lim.limit_position(Pose { position: g, yaw_rad: yaw }, prev, now);
            prop_assert!(l.contains(p), "{p:?} outside {l:?}");
            prop_assert!(y.is_finite());
            let dt_eff = dt.min(max_dt).as_secs_f32();
            let step = p - prev.position;
            prop_assert!(step.horizontal_norm() <= l.max_horizontal_speed_mps * dt_eff + EPS, "h step {step:?} dt {dt_eff}");
            prop_assert!(step.down.abs() <= l.max_vertical_speed_mps * dt_eff + EPS, "v step {step:?}");
            let dy = aerodpo_core::wrap_angle(y - prev.yaw_rad).abs();
            prop_assert!(dy <= l.max_yaw_rate_rps * dt_eff + 1e-4, "yaw step {dy}");
            prev = Pose { position: p, yaw_rad: y };
        }
    }

    /// The whole stream core: arbitrary targets, arbitrary vehicle poses (in or out of the
    /// fence), ticks at the stream period. Position setpoints stay inside and move slowly;
    /// velocity setpoints respect every speed limit and keep the autopilot inside the fence
    /// for its keep-alive horizon (or head back in when the vehicle is outside).
    #[test]
    fn stream_core_never_leaves_the_fence_or_exceeds_a_limit(
        l in limits(),
        rate in 5.0f64..50.0,
        keepalive_s in 0.5f32..3.0,
        start in finite_ned(),
        steps in prop::collection::vec((prop::option::of(target()), finite_ned(), -3.2f32..3.2, 1u32..4), 1..50),
    ) {
        let cfg = StreamConfig { rate_hz: rate, decision_timeout_s: 0.5, realtime_priority: None };
        let keepalive = Duration::from_secs_f32(keepalive_s);
        let mut now = Duration::ZERO;
        let mut core = StreamCore::new(&cfg, l, keepalive, Pose { position: start, yaw_rad: 0.0 }, now);
        let period = cfg.period();
        let mut prev_pos: Option<(Ned, Duration)> = None;
        for (t, vehicle_pos, vehicle_yaw, ticks) in steps {
            let vehicle = Pose { position: vehicle_pos, yaw_rad: vehicle_yaw };
            if let Some(t) = t {
                core.set_target(t, now, Some(vehicle));
            }
            for _ in 0..ticks {
                now += period;
                let (sp, _) = core.tick(now, Some(vehicle));
                match sp {
                    Some(Setpoint::Position { position, yaw_rad }) => {
                        prop_assert!(l.contains(position), "{position:?} outside {l:?}");
                        prop_assert!(yaw_rad.is_finite());
                        if let Some((pp, pt)) = prev_pos {
                            let dt = (now - pt).min(period * 2).as_secs_f32();
                            let step = position - pp;
                            prop_assert!(step.horizontal_norm() <= l.max_horizontal_speed_mps * dt + EPS);
                            prop_assert!(step.down.abs() <= l.max_vertical_speed_mps * dt + EPS);
                        }
                        prev_pos = Some((position, now));
                    }
                    Some(Setpoint::BodyVelocity(v)) => {
                        prev_pos = None; // a position stream restarts from the vehicle
                        let ned = v.to_ned(vehicle_yaw);
                        prop_assert!(ned.is_finite() && v.yaw_rate_rps.is_finite());
                        prop_assert!(ned.horizontal_norm() <= l.max_horizontal_speed_mps + EPS, "{ned:?}");
                        prop_assert!(ned.down.abs() <= l.max_vertical_speed_mps + EPS);
                        prop_assert!(v.yaw_rate_rps.abs() <= l.max_yaw_rate_rps + 1e-5);
                        let end = vehicle_pos + ned * keepalive_s;
                        if l.contains(vehicle_pos) {
                            prop_assert!(l.contains(end), "{vehicle_pos:?} + {ned:?}·{keepalive_s} leaves {l:?}");
                        } else {
                            prop_assert!(dist_outside(&l, end) <= dist_outside(&l, vehicle_pos) + EPS);
                        }
                    }
                    None => prop_assert!(false, "a pose was known, a setpoint is due"),
                }
            }
        }
    }

    /// Arbitrary bytes into telemetry: never a panic, never a non-finite state.
    #[test]
    fn ingest_of_arbitrary_bytes_never_panics(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        let mut t = Telemetry::new(None, None, None);
        let mut ev = Vec::new();
        let r = t.ingest_bytes(&bytes, Duration::from_secs(1), None, &mut ev);
        prop_assert!(r.frames as usize <= bytes.len() / 12 + 1);
        let s = t.state();
        prop_assert!(s.position.is_none_or(|p| p.is_finite()));
    }

    /// Arbitrary bytes around real frames, with signing required: never a panic, and
    /// unsigned frames are not accepted.
    #[test]
    fn ingest_with_signing_rejects_unsigned_and_survives_noise(
        pre in prop::collection::vec(any::<u8>(), 0..300),
        post in prop::collection::vec(any::<u8>(), 0..300),
        x in any::<f32>(), y in any::<f32>(), z in any::<f32>(),
    ) {
        let header = mavlink::MavHeader { system_id: 1, component_id: 1, sequence: 0 };
        let hb = mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
            mavtype: mav::MavType::MAV_TYPE_QUADROTOR,
            autopilot: mav::MavAutopilot::MAV_AUTOPILOT_PX4,
            ..Default::default()
        });
        let lp = mav::MavMessage::LOCAL_POSITION_NED(mav::LOCAL_POSITION_NED_DATA { x, y, z, ..Default::default() });
        let mut bytes = pre.clone();
        mavlink::write_v2_msg(&mut bytes, header, &hb).unwrap();
        mavlink::write_v2_msg(&mut bytes, header, &lp).unwrap();
        bytes.extend_from_slice(&post);
        // Unsigned: any state it reaches must be finite.
        let mut t = Telemetry::new(None, None, None);
        let mut ev = Vec::new();
        t.ingest_bytes(&bytes, Duration::ZERO, None, &mut ev);
        prop_assert!(t.state().position.is_none_or(|p| p.is_finite()));
        // Signing required: the unsigned frames are dropped.
        let signing = mavlink::SigningData::from_config(mavlink::SigningConfig::new([9u8; 32], 0, false, false));
        let mut t = Telemetry::new(None, None, None);
        t.ingest_bytes(&bytes, Duration::ZERO, Some(&signing), &mut ev);
        // Noise cannot forge a 48-bit signature: nothing is accepted.
        prop_assert!(t.target().is_none());
        prop_assert_eq!(t.state().autopilot, None);
    }
}

#[test]
fn signed_frames_with_the_right_key_are_accepted() {
    let key = [5u8; 32];
    let signer = mavlink::SigningData::from_config(mavlink::SigningConfig::new(key, 1, true, false));
    let header = mavlink::MavHeader { system_id: 1, component_id: 1, sequence: 0 };
    let hb = mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
        mavtype: mav::MavType::MAV_TYPE_QUADROTOR,
        autopilot: mav::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        ..Default::default()
    });
    let mut bytes = Vec::new();
    mavlink::write_v2_msg_signed(&mut bytes, header, &hb, Some(&signer)).unwrap();
    let verifier = mavlink::SigningData::from_config(mavlink::SigningConfig::new(key, 1, false, false));
    let mut t = Telemetry::new(None, None, None);
    let mut ev = Vec::new();
    assert_eq!(t.ingest_bytes(&bytes, Duration::ZERO, Some(&verifier), &mut ev).frames, 1);
    assert_eq!(t.state().autopilot, Some(aerodpo_bridge::Autopilot::ArduPilot));
    let wrong = mavlink::SigningData::from_config(mavlink::SigningConfig::new([6u8; 32], 1, false, false));
    let mut t = Telemetry::new(None, None, None);
    assert_eq!(t.ingest_bytes(&bytes, Duration::ZERO, Some(&wrong), &mut ev).frames, 0);
}
