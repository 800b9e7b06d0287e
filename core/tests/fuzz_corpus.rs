//! The committed fuzz corpora of core's parsers (`fuzz/corpus/`), replayed on
//! the stable toolchain through the very properties the fuzz targets check
//! (`fuzz/checks/`): every input found while fuzzing stays a regression test.

mod action_parse {
    include!("../../fuzz/checks/action_parse.rs");
}
mod gguf_header {
    include!("../../fuzz/checks/gguf_header.rs");
}
mod frame_view {
    include!("../../fuzz/checks/frame_view.rs");
}

include!("../../fuzz/checks/replay.rs");

#[test]
fn the_action_parser_corpus_replays() {
    replay("action_parse", action_parse::check);
}

#[test]
fn the_gguf_header_corpus_replays() {
    replay("gguf_header", gguf_header::check);
}

#[test]
fn the_frame_view_corpus_replays() {
    replay("frame_view", frame_view::check);
}
