//! The GGUF header checks the runtime runs before llama.cpp sees a file:
//! any bytes give a header or a named error, never a panic, and an accepted
//! header's tensors fit in the bytes.
#![no_main]

include!("../checks/gguf_header.rs");

libfuzzer_sys::fuzz_target!(|data: &[u8]| check(data));
