//! The committed fuzz corpora of the bridge's parsers (`fuzz/corpus/`):
//! MAVLink ingest and the TOML config, replayed on the stable toolchain
//! through the very properties the fuzz targets check (`fuzz/checks/`).

use std::path::Path;

mod mavlink_ingest {
    include!("../../fuzz/checks/mavlink_ingest.rs");
}
mod bridge_config {
    include!("../../fuzz/checks/bridge_config.rs");
}

fn replay(target: &str, check: fn(&[u8])) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus").join(target);
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let p = e.unwrap().path();
        check(&std::fs::read(&p).unwrap());
        n += 1;
    }
    assert!(n > 0, "{} is empty", dir.display());
}

#[test]
fn the_mavlink_ingest_corpus_replays() {
    replay("mavlink_ingest", mavlink_ingest::check);
}

#[test]
fn the_bridge_config_corpus_replays() {
    replay("bridge_config", bridge_config::check);
}
