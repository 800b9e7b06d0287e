//! The committed fuzz corpora of the bridge's parsers (`fuzz/corpus/`):
//! MAVLink ingest and the TOML config, replayed on the stable toolchain
//! through the very properties the fuzz targets check (`fuzz/checks/`).

mod mavlink_ingest {
    include!("../../fuzz/checks/mavlink_ingest.rs");
}
mod bridge_config {
    include!("../../fuzz/checks/bridge_config.rs");
}

include!("../../fuzz/checks/replay.rs");

#[test]
fn the_mavlink_ingest_corpus_replays() {
    replay("mavlink_ingest", mavlink_ingest::check);
}

#[test]
fn the_bridge_config_corpus_replays() {
    replay("bridge_config", bridge_config::check);
}
