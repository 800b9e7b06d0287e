//! A camera frame from shared memory: a header and its payload as a
//! publisher could send them. Any header and bytes give a view or a named
//! error; every accessor of an accepted view stays inside the payload.
#![no_main]

include!("../checks/frame_view.rs");

libfuzzer_sys::fuzz_target!(|data: &[u8]| check(data));
