//! Frames cross processes through iceoryx2 shared memory: this test re-runs its
//! own executable as the camera publisher (`publisher_process`, run only when
//! spawned) and subscribes from the parent.

use aerodpo_core::{FrameHeader, FrameLayout};
use aerodpo_runtime::frames::{
    FrameSource, FrameSourceError, IceoryxFramePublisher, IceoryxFrameSource, PngFrameSource,
};
use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::Duration;

const ENV_SERVICE: &str = "AERODPO_TEST_PUBLISH_SERVICE";
const VIEW: u32 = 16;

fn unique_service(tag: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    format!("aerodpo/test/{tag}/{}/{nanos}", std::process::id())
}

fn pixel(seq: u64, i: usize) -> u8 {
    (seq as usize * 31 + i * 7) as u8
}

/// The publisher side. Protocol on stdin/stdout, one line per phase:
/// 1. publish frames 0..5 as a burst, print "burst";
/// 2. on "next": publish a frame whose header lies about its size, print "bad";
/// 3. on "next": publish frame 6 (valid), print "good"; then wait for "quit".
#[test]
#[ignore = "run as a child process by cross_process_frames"]
fn publisher_process() {
    let service = std::env::var(ENV_SERVICE).expect("spawned by cross_process_frames");
    let layout = FrameLayout::mosaic(VIEW, false).unwrap();
    let mut p = IceoryxFramePublisher::open(&service, layout).unwrap();
    let stdin = std::io::stdin();
    let mut lines = stdin.lock().lines();
    let mut out = std::io::stdout();
    for k in 0..6u64 {
        let seq = p.publish(1000 + k, None, None, |i| pixel(k, i)).unwrap();
        assert_eq!(seq, k);
    }
    writeln!(out, "burst").unwrap();
    out.flush().unwrap();
    let _ = lines.next();
    // Header claims 16×32 RGB, payload is 100 bytes short.
    let lie = FrameHeader { seq: 6, ..layout.header(6, 2000) };
    p.publish(2000, Some(layout.payload_len() - 100), Some(lie), |_| 0).unwrap();
    writeln!(out, "bad").unwrap();
    out.flush().unwrap();
    let _ = lines.next();
    p.publish(3000, None, Some(layout.header(7, 3000)), |i| pixel(7, i)).unwrap();
    writeln!(out, "good").unwrap();
    out.flush().unwrap();
    let _ = lines.next();
}

#[test]
fn cross_process_frames() {
    let service = unique_service("ipc");
    let layout = FrameLayout::mosaic(VIEW, false).unwrap();
    // Subscribe first: the service keeps no history.
    let mut sub = IceoryxFrameSource::open(&service, Some(layout)).unwrap();
    let exe = std::env::current_exe().unwrap();
    let mut child = Command::new(exe)
        .args(["--exact", "publisher_process", "--ignored", "--nocapture", "--test-threads=1"])
        .env(ENV_SERVICE, &service)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut to_child = child.stdin.take().unwrap();
    let mut from_child = BufReader::new(child.stdout.take().unwrap());
    let mut wait_for = |word: &str| {
        let mut line = String::new();
        loop {
            line.clear();
            assert!(from_child.read_line(&mut line).unwrap() > 0, "publisher ended before {word:?}");
            if line.trim_end().ends_with(word) {
                return;
            }
        }
    };
    wait_for("burst");
    // Six frames were published; the queue holds the last two: frame 5 is
    // delivered, frame 4 is dropped as stale, frames 1..=3 were overwritten.
    let (seq, ok) = sub
        .latest(Duration::from_secs(5), |v| {
            let rgb = v.rgb();
            (v.header().seq, rgb.iter().enumerate().all(|(i, &p)| p == pixel(v.header().seq, i)))
        })
        .unwrap()
        .expect("a frame");
    assert_eq!(seq, 5);
    assert!(ok, "pixels crossed the process boundary intact");
    let s = sub.stats();
    assert_eq!(s.delivered, 1);
    assert_eq!(s.stale_dropped, 1);
    assert_eq!(s.last_seq, Some(5));
    // Nothing newer: times out with Ok(None).
    assert!(sub.latest(Duration::from_millis(50), |_| ()).unwrap().is_none());

    writeln!(to_child, "next").unwrap();
    wait_for("bad");
    match sub.latest(Duration::from_secs(5), |_| ()) {
        Err(FrameSourceError::Invalid { seq: 6, source }) => {
            assert!(source.to_string().contains("needs"), "{source}");
        }
        other => panic!("expected the lying frame to be rejected, got {other:?}"),
    }
    assert_eq!(sub.stats().invalid, 1);

    writeln!(to_child, "next").unwrap();
    wait_for("good");
    // The event wakes the subscriber; the valid frame after the bad one is delivered.
    let seq = sub.latest(Duration::from_secs(5), |v| v.header().seq).unwrap();
    assert_eq!(seq, Some(7));
    writeln!(to_child, "quit").unwrap();
    assert!(child.wait().unwrap().success());
}

#[test]
fn unexpected_layout_is_rejected_in_process() {
    let service = unique_service("layout");
    let want = FrameLayout::mosaic(VIEW, false).unwrap();
    let mut sub = IceoryxFrameSource::open(&service, Some(want)).unwrap();
    let other = FrameLayout::mosaic(8, false).unwrap();
    let mut p = IceoryxFramePublisher::open(&service, other).unwrap();
    p.publish(0, None, None, |_| 1).unwrap();
    match sub.latest(Duration::from_secs(2), |_| ()) {
        Err(e @ FrameSourceError::Layout { .. }) => assert!(e.to_string().contains("8×16"), "{e}"),
        other => panic!("expected a layout error, got {other:?}"),
    }
}

#[test]
fn png_source_reads_mosaics_and_rejects_non_mosaics() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("m.png");
    let img = image::RgbImage::from_fn(12, 24, |x, y| image::Rgb([x as u8, y as u8, 7]));
    img.save(&good).unwrap();
    let mut src = PngFrameSource::open(&good).unwrap();
    let (w, h, px) = src
        .latest(Duration::ZERO, |v| (v.layout().width(), v.layout().height(), v.rgb()[3..6].to_vec()))
        .unwrap()
        .unwrap();
    assert_eq!((w, h), (12, 24));
    assert_eq!(px, vec![1, 0, 7]);
    assert!(src.latest(Duration::ZERO, |_| ()).unwrap().is_none());

    let bad = dir.path().join("wide.png");
    image::RgbImage::new(20, 10).save(&bad).unwrap();
    let e = PngFrameSource::open(&bad).unwrap_err();
    assert!(e.to_string().contains("not a stack of square views"), "{e}");
    let junk = dir.path().join("junk.png");
    std::fs::write(&junk, b"not a png").unwrap();
    assert!(matches!(PngFrameSource::open(&junk), Err(FrameSourceError::Image { .. })));
}
