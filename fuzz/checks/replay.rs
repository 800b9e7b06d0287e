// Replays the committed corpus of one fuzz target (`fuzz/corpus/<target>`)
// through its property; included by each crate's corpus test.

/// Runs `check` on every file of `fuzz/corpus/<target>` (which must not be empty).
pub fn replay(target: &str, check: fn(&[u8])) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus").join(target);
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        check(&std::fs::read(e.unwrap().path()).unwrap());
        n += 1;
    }
    assert!(n > 0, "{} is empty", dir.display());
}
