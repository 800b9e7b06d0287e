// A camera frame from shared memory: a header and its payload as a
// publisher could send them. Any header and bytes give a view or a named
// error; every accessor of an accepted view stays inside the payload.
//
// The property, shared by the fuzz target and the corpus replay test of its crate.

use aerodpo_core::frame::{FrameHeader, FrameView};

/// Panics when the property does not hold for `data`.
pub fn check(data: &[u8]) {
    if data.len() < 32 {
        return;
    }
    let word = |i: usize| u32::from_le_bytes([data[i], data[i + 1], data[i + 2], data[i + 3]]);
    // Small sizes are the interesting ones; wrap the width so views fit the input often.
    let header = FrameHeader {
        seq: u64::from(word(0)),
        stamp_ns: u64::from(word(4)),
        width: word(8) % 64,
        height: word(12) % 256,
        views: word(16) % 6,
        flags: word(20) % 4,
    };
    let payload = &data[32..];
    if let Ok(v) = FrameView::new(&header, payload) {
        let l = v.layout();
        assert!(v.rgb().len() <= payload.len());
        for i in 0..=l.views() {
            let _ = v.view_rgb(i);
        }
        if let Ok(d) = v.depth() {
            assert_eq!(d.len(), l.pixels());
        }
        let _ = v.depth_at(word(24) % 80, word(28) % 300);
    }
}
