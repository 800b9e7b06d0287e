//! `aerodpo-quantize`: see the crate description in Cargo.toml. Work in progress.
