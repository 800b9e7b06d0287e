//! The committed fuzz corpus of `fly.toml` (`fuzz/corpus/fly_toml`), replayed on
//! the stable toolchain through the property the fuzz target checks
//! (`fuzz/checks/fly_toml.rs`).

mod fly_toml {
    include!("../../fuzz/checks/fly_toml.rs");
}

include!("../../fuzz/checks/replay.rs");

#[test]
fn the_fly_toml_corpus_replays() {
    replay("fly_toml", fly_toml::check);
}
