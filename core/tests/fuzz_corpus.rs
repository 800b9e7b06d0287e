//! The committed fuzz corpora of core's parsers (`fuzz/corpus/`), replayed on
//! the stable toolchain through the very properties the fuzz targets check
//! (`fuzz/checks/`): every input found while fuzzing stays a regression test.

use std::path::Path;

mod action_parse {
    include!("../../fuzz/checks/action_parse.rs");
}
mod gguf_header {
    include!("../../fuzz/checks/gguf_header.rs");
}
mod frame_view {
    include!("../../fuzz/checks/frame_view.rs");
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
