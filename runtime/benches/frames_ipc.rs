//! Criterion benches of camera frames crossing processes through iceoryx2: the
//! bench re-runs its own executable as the camera publisher (like
//! `tests/frames_ipc.rs`), which writes each frame straight into the loaned
//! shared-memory sample, and receives in this process through
//! [`IceoryxFrameSource`] (event wake-up, no polling).
//!
//! Frames: the full mosaic `FrameLayout::mosaic(384, true)` (384 × 768 RGB8 + f32
//! depth, what the HIL camera sends, 2.06 MB) and the RGB-only 384 mosaic (0.88 MB).
//! Per layout:
//! * `frames_ipc_latency/<layout>` — `send()` in the publisher → the subscriber holds the
//!   frame: the publisher stamps the wall clock (the one clock both processes share)
//!   into the frame after filling it, the subscriber reads it on arrival;
//! * `frames_ipc/cycle/<layout>` — request → publisher fills 2 MB in place and sends → received
//!   and checked; throughput in bytes;
//! * `frames_ipc/memcpy/<layout>` — one in-process copy of the same bytes: the same-run
//!   reference for what a copying transport would add to every frame.

use aerodpo_core::FrameLayout;
use aerodpo_runtime::frames::{FrameSource, IceoryxFramePublisher, IceoryxFrameSource};
use criterion::{criterion_group, Criterion, Throughput};
use std::hint::black_box;
use std::io::{BufRead, BufReader, Read, Write};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

const ENV_SERVICE: &str = "AERODPO_BENCH_IPC_SERVICE";
const ENV_VIEW: &str = "AERODPO_BENCH_IPC_VIEW";
const ENV_DEPTH: &str = "AERODPO_BENCH_IPC_DEPTH";
const VIEW: u32 = 384;

fn wall_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

fn pattern(seq: u64) -> u8 {
    (seq as u8).wrapping_mul(31).wrapping_add(7)
}

/// The publisher process: one frame per `f` read on stdin, until `q` or end of input.
fn publisher(service: &str, layout: FrameLayout) {
    let mut p = IceoryxFramePublisher::open(service, layout).expect("publisher");
    let mut out = std::io::stdout();
    writeln!(out, "ready").expect("stdout");
    out.flush().expect("stdout");
    let mut stdin = std::io::stdin().lock();
    let mut cmd = [0u8; 1];
    let mut seq = 0u64;
    while stdin.read_exact(&mut cmd).is_ok() && cmd[0] == b'f' {
        let r = p
            .publish_in_place(seq, |v| {
                v.rgb.fill(pattern(seq));
                if let Some(d) = v.depth {
                    d.fill(seq as f32);
                }
                // Stamped last: the latency measured is send → receive, not the fill.
                v.rgb[..8].copy_from_slice(&wall_ns().to_le_bytes());
                Ok::<(), std::convert::Infallible>(())
            })
            .expect("publish");
        let Ok(s) = r;
        seq = s + 1;
    }
}

/// The subscriber's end of one publisher process.
struct Link {
    child: Child,
    to_child: ChildStdin,
    sub: IceoryxFrameSource,
    seq: u64,
}

impl Link {
    fn spawn(layout: FrameLayout) -> Link {
        let service = format!("aerodpo/bench/ipc/{}/{}", std::process::id(), wall_ns());
        // Subscribe first: the service keeps no history.
        let sub = IceoryxFrameSource::open(&service, Some(layout)).expect("subscriber");
        let mut child = Command::new(std::env::current_exe().expect("own executable"))
            .env(ENV_SERVICE, &service)
            .env(ENV_VIEW, layout.width().to_string())
            .env(ENV_DEPTH, if layout.has_depth() { "1" } else { "0" })
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn the publisher");
        let to_child = child.stdin.take().expect("child stdin");
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("child stdout")).read_line(&mut line).expect("child ready");
        assert_eq!(line.trim(), "ready", "the publisher did not start");
        Link { child, to_child, sub, seq: 0 }
    }

    /// Asks for one frame and waits for it: (send → receive latency, whole cycle).
    fn frame(&mut self) -> (Duration, Duration) {
        let t0 = Instant::now();
        self.to_child.write_all(b"f").and_then(|_| self.to_child.flush()).expect("request a frame");
        let seq = self.seq;
        let latency_ns = self
            .sub
            .latest(Duration::from_secs(5), |v| {
                let now = wall_ns();
                let rgb = v.rgb();
                let mut stamp = [0u8; 8];
                stamp.copy_from_slice(&rgb[..8]);
                // The frame is the one asked for, filled to its last byte.
                assert_eq!(v.header().seq, seq);
                assert_eq!(rgb[rgb.len() - 1], pattern(seq));
                now.saturating_sub(u64::from_le_bytes(stamp))
            })
            .expect("receive")
            .expect("the frame arrives within 5 s");
        let cycle = t0.elapsed();
        self.seq += 1;
        (Duration::from_nanos(latency_ns), cycle)
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        let _ = self.to_child.write_all(b"q");
        let _ = self.child.wait();
    }
}

fn frames_ipc(c: &mut Criterion) {
    for depth in [true, false] {
        let layout = FrameLayout::mosaic(VIEW, depth).expect("layout");
        let name = format!("mosaic_{VIEW}{}", if depth { "_depth" } else { "_rgb" });
        let bytes = layout.payload_len() as u64;
        let mut link = Link::spawn(layout);
        // Latency has no throughput: bytes per second of a one-way delay mean nothing.
        let mut g = c.benchmark_group("frames_ipc_latency");
        g.bench_function(&name, |b| b.iter_custom(|iters| (0..iters).map(|_| link.frame().0).sum()));
        g.finish();
        let mut g = c.benchmark_group("frames_ipc");
        g.throughput(Throughput::Bytes(bytes));
        g.bench_function(format!("cycle/{name}"), |b| b.iter_custom(|iters| (0..iters).map(|_| link.frame().1).sum()));
        let src = vec![7u8; bytes as usize];
        let mut dst = vec![0u8; bytes as usize];
        g.bench_function(format!("memcpy/{name}"), |b| {
            b.iter(|| {
                dst.copy_from_slice(black_box(&src));
                black_box(dst[dst.len() - 1])
            })
        });
        g.finish();
        drop(link);
    }
}

fn config() -> Criterion {
    Criterion::default()
        .sample_size(50)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
}

criterion_group! { name = benches; config = config(); targets = frames_ipc }

fn main() {
    if let Ok(service) = std::env::var(ENV_SERVICE) {
        let view = std::env::var(ENV_VIEW).ok().and_then(|v| v.parse().ok()).unwrap_or(VIEW);
        let depth = std::env::var(ENV_DEPTH).map(|v| v == "1").unwrap_or(true);
        publisher(&service, FrameLayout::mosaic(view, depth).expect("layout"));
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
