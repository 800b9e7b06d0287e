//! Criterion benches of the setpoint path: SET_POSITION_TARGET_LOCAL_NED built from a
//! [`Setpoint`] and encoded as a MAVLink 2 frame, then sent through the `mavlink`
//! crate's UDP transport over loopback to a plain socket that receives it — each
//! with signing off and on, so `signed / unsigned` is a ratio measured in the same run.
//!
//! Groups (ids as the suite reads them): `setpoint_encode/{unsigned,signed}` and
//! `setpoint_udp/{unsigned,signed}` (send → received by the socket), in wall-clock
//! time, and the same in CPU time of the process (`setpoint_encode_cpu/…`,
//! `setpoint_udp_cpu/…`, see `common/`) — the source of the suite's signed / unsigned
//! ratios, since on a busy machine the wall clock also counts waiting for a core.

use aerodpo_bridge::dialect::MavMessage;
use aerodpo_bridge::{BodyVelocity, Setpoint};
use aerodpo_core::Ned;
mod common;

use common::CpuTime;
use criterion::measurement::Measurement;
use criterion::{BenchmarkId, Criterion, Throughput};
use mavlink::{MavConnection, MavHeader, SigningConfig, SigningData};
use std::hint::black_box;
use std::net::UdpSocket;
use std::time::Duration;

/// A key for the bench only; the bridge's real keys come from its configuration.
const KEY: [u8; 32] = [0x5a; 32];

fn setpoints() -> [Setpoint; 2] {
    [
        Setpoint::Position { position: Ned::new(12.5, -3.25, -10.0), yaw_rad: 0.4 },
        Setpoint::BodyVelocity(BodyVelocity { forward_mps: 1.0, right_mps: 0.0, down_mps: -0.5, yaw_rate_rps: 0.2 }),
    ]
}

fn header(sequence: u8) -> MavHeader {
    MavHeader { system_id: 245, component_id: 191, sequence }
}

fn encode<M: Measurement>(c: &mut Criterion<M>, group: &str) {
    let sps = setpoints();
    let signing = SigningData::from_config(SigningConfig::new(KEY, 1, true, false));
    let mut g = c.benchmark_group(group);
    g.throughput(Throughput::Elements(1));
    for signed in [false, true] {
        let id = BenchmarkId::from_parameter(if signed { "signed" } else { "unsigned" });
        let mut buf = Vec::with_capacity(300);
        let mut k = 0u32;
        g.bench_function(id, |b| {
            b.iter(|| {
                buf.clear();
                let msg = sps[(k & 1) as usize].to_message(black_box(k), 1, 1);
                let n = if signed {
                    mavlink::write_v2_msg_signed(&mut buf, header(k as u8), &msg, Some(&signing))
                } else {
                    mavlink::write_v2_msg(&mut buf, header(k as u8), &msg)
                }
                .expect("encode into a Vec");
                k = k.wrapping_add(1);
                black_box(n)
            })
        });
    }
    g.finish();
}

fn udp<M: Measurement>(c: &mut Criterion<M>, group: &str) {
    let sps = setpoints();
    let rx = UdpSocket::bind("127.0.0.1:0").expect("bind a loopback receiver");
    rx.set_read_timeout(Some(Duration::from_secs(2))).expect("read timeout");
    let port = rx.local_addr().expect("receiver address").port();
    let mut g = c.benchmark_group(group);
    g.throughput(Throughput::Elements(1));
    for signed in [false, true] {
        let mut conn =
            mavlink::connect::<MavMessage>(&format!("udpout:127.0.0.1:{port}")).expect("udpout to the receiver");
        if signed {
            conn.setup_signing(Some(SigningConfig::new(KEY, 1, true, false)));
        }
        let mut buf = [0u8; 512];
        let mut k = 0u32;
        let id = BenchmarkId::from_parameter(if signed { "signed" } else { "unsigned" });
        g.bench_function(id, |b| {
            b.iter(|| {
                let msg = sps[(k & 1) as usize].to_message(k, 1, 1);
                conn.send(&header(0), &msg).expect("send over loopback");
                let n = rx.recv(&mut buf).expect("the frame arrives on loopback");
                // A stale or foreign datagram would make the measurement meaningless.
                assert!(buf[0] == 0xFD && n >= 12 && (!signed || n > 13), "not a MAVLink 2 frame ({n} bytes)");
                k = k.wrapping_add(1);
                black_box(n)
            })
        });
    }
    g.finish();
}

fn config<M: Measurement>(c: Criterion<M>) -> Criterion<M> {
    c.warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(2)).configure_from_args()
}

fn main() {
    let mut wall = config(Criterion::default());
    encode(&mut wall, "setpoint_encode");
    udp(&mut wall, "setpoint_udp");
    let mut cpu = config(Criterion::default().with_measurement(CpuTime));
    encode(&mut cpu, "setpoint_encode_cpu");
    udp(&mut cpu, "setpoint_udp_cpu");
    wall.final_summary();
}
