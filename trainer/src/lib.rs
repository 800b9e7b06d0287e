//! `aerodpo-trainer`: see the crate description in Cargo.toml. Work in progress.
