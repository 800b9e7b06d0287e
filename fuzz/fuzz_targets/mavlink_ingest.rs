//! MAVLink from the vehicle: any bytes fed to the bridge's telemetry are
//! decoded or counted as errors, never a panic; the state stays readable.
#![no_main]

include!("../checks/mavlink_ingest.rs");

libfuzzer_sys::fuzz_target!(|data: &[u8]| check(data));
