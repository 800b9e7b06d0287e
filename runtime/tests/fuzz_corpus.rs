//! The committed fuzz corpus of `fly.toml` (`fuzz/corpus/fly_toml`), replayed on
//! the stable toolchain through the property the fuzz target checks
//! (`fuzz/checks/fly_toml.rs`).

use std::path::Path;

mod fly_toml {
    include!("../../fuzz/checks/fly_toml.rs");
}

#[test]
fn the_fly_toml_corpus_replays() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/fly_toml");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        fly_toml::check(&std::fs::read(e.unwrap().path()).unwrap());
        n += 1;
    }
    assert!(n > 0, "{} is empty", dir.display());
}
