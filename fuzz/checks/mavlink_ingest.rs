// MAVLink from the vehicle: any bytes fed to the bridge's telemetry are
// decoded or counted as errors, never a panic; the state stays readable.
//
// The property, shared by the fuzz target and the corpus replay test of its crate.

use aerodpo_bridge::telemetry::Telemetry;
use std::time::Duration;

/// Panics when the property does not hold for `data`.
pub fn check(data: &[u8]) {
    let mut t = Telemetry::new(None, None, None);
    let mut events = Vec::new();
    let r = t.ingest_bytes(data, Duration::from_millis(20), None, &mut events);
    assert!(r.frames + r.errors <= data.len() as u64 + 1);
    let s = t.state();
    let _ = (s.pose(), s.height_m(), s.ekf_has_position());
    for c in t.counts().values() {
        let _ = c.rate_hz();
    }
}
