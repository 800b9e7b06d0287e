//! The camera-frame layout carried over iceoryx2.
//!
//! One frame is one sample of a publish-subscribe service of `[u8]` (named
//! [`CAMERA_SERVICE`]) with a [`FrameHeader`] as its user header. The payload is
//!
//! ```text
//! [ mosaic RGB8: width × height × 3 bytes, row-major, front view over down view ]
//! [ zero padding up to a multiple of DEPTH_ALIGN bytes                          ]   (only with depth)
//! [ depth f32 (native endian), metres along the optical axis, width × height    ]   (only with depth)
//! ```
//!
//! with `height = views × width` (each view is square). [`FrameView`] validates a
//! header against its bytes; [`FrameViewMut`] splits a loaned buffer so a
//! renderer can write pixels and depth in place.

use serde::{Deserialize, Serialize};

/// The iceoryx2 service name of the camera mosaic.
pub const CAMERA_SERVICE: &str = "aerodpo/camera/mosaic";
/// The type name under which [`FrameHeader`] is registered with iceoryx2.
pub const FRAME_HEADER_TYPE_NAME: &str = "AeroDpoFrameHeader";
/// Depth starts at a multiple of this many bytes from the payload start.
pub const DEPTH_ALIGN: usize = 64;
/// The widest view accepted (pixels).
pub const MAX_VIEW_SIZE: u32 = 4096;
/// The most views stacked in one mosaic.
pub const MAX_VIEWS: u32 = 4;
/// `FrameHeader::flags` bit: depth follows the RGB section.
pub const FLAG_DEPTH: u32 = 1;

/// The user header of one camera frame (`#[repr(C)]`, 32 bytes, no padding).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[repr(C)]
pub struct FrameHeader {
    /// Frame sequence number, increasing by one per published frame.
    pub seq: u64,
    /// Capture time, nanoseconds on the publisher's clock (simulated time in HIL).
    pub stamp_ns: u64,
    /// Mosaic width = view size, pixels.
    pub width: u32,
    /// Mosaic height = `views × width`, pixels.
    pub height: u32,
    /// Number of square views stacked top to bottom (2: front over down).
    pub views: u32,
    /// Bit flags: [`FLAG_DEPTH`].
    pub flags: u32,
}

#[cfg(feature = "iceoryx2")]
// SAFETY: `FrameHeader` is `#[repr(C)]`, made only of integers (no pointers, no
// padding), so it has the same meaning in every process that maps it.
unsafe impl iceoryx2::prelude::ZeroCopySend for FrameHeader {
    unsafe fn type_name() -> &'static str {
        FRAME_HEADER_TYPE_NAME
    }
}

impl FrameHeader {
    /// True when depth follows the RGB section.
    pub fn has_depth(&self) -> bool {
        self.flags & FLAG_DEPTH != 0
    }

    /// The layout this header describes, validated.
    pub fn layout(&self) -> Result<FrameLayout, FrameError> {
        let known = FLAG_DEPTH;
        if self.flags & !known != 0 {
            return Err(FrameError::UnknownFlags(self.flags & !known));
        }
        let l = FrameLayout::new(self.width, self.views, self.has_depth())?;
        if self.height != l.height() {
            return Err(FrameError::HeightMismatch { width: self.width, views: self.views, height: self.height });
        }
        Ok(l)
    }
}

/// The geometry of a frame's payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameLayout {
    width: u32,
    views: u32,
    depth: bool,
}

impl FrameLayout {
    /// A layout of `views` square views of `view_size` pixels, with or without depth.
    pub fn new(view_size: u32, views: u32, depth: bool) -> Result<Self, FrameError> {
        if view_size == 0 || view_size > MAX_VIEW_SIZE {
            return Err(FrameError::BadViewSize(view_size));
        }
        if views == 0 || views > MAX_VIEWS {
            return Err(FrameError::BadViews(views));
        }
        Ok(FrameLayout { width: view_size, views, depth })
    }

    /// The contract mosaic: front over down, with or without depth.
    pub fn mosaic(view_size: u32, depth: bool) -> Result<Self, FrameError> {
        Self::new(view_size, 2, depth)
    }

    /// Mosaic width (= view size), px.
    pub fn width(&self) -> u32 {
        self.width
    }
    /// Mosaic height, px.
    pub fn height(&self) -> u32 {
        self.width * self.views
    }
    /// Number of views.
    pub fn views(&self) -> u32 {
        self.views
    }
    /// Whether depth follows.
    pub fn has_depth(&self) -> bool {
        self.depth
    }
    /// Pixels in the mosaic.
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height() as usize
    }
    /// Bytes of the RGB8 section.
    pub fn rgb_len(&self) -> usize {
        self.pixels() * 3
    }
    /// Byte offset of the depth section (meaningful only with depth).
    pub fn depth_offset(&self) -> usize {
        self.rgb_len().div_ceil(DEPTH_ALIGN) * DEPTH_ALIGN
    }
    /// Total payload bytes.
    pub fn payload_len(&self) -> usize {
        if self.depth {
            self.depth_offset() + self.pixels() * 4
        } else {
            self.rgb_len()
        }
    }

    /// A header for this layout.
    pub fn header(&self, seq: u64, stamp_ns: u64) -> FrameHeader {
        FrameHeader {
            seq,
            stamp_ns,
            width: self.width,
            height: self.height(),
            views: self.views,
            flags: if self.depth { FLAG_DEPTH } else { 0 },
        }
    }
}

/// Why a frame was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// View size 0 or above [`MAX_VIEW_SIZE`].
    #[error("frame view size {0} px is outside 1..={MAX_VIEW_SIZE}")]
    BadViewSize(u32),
    /// Views 0 or above [`MAX_VIEWS`].
    #[error("frame has {0} views; expected 1..={MAX_VIEWS}")]
    BadViews(u32),
    /// `height != views × width`.
    #[error("frame height {height} px does not equal views ({views}) × width ({width})")]
    HeightMismatch {
        /// Header width.
        width: u32,
        /// Header views.
        views: u32,
        /// Header height.
        height: u32,
    },
    /// Flag bits this version does not know.
    #[error("frame header has unknown flag bits {0:#x}")]
    UnknownFlags(u32),
    /// Payload size disagrees with the header.
    #[error("frame payload is {got} bytes but its header ({width}×{height}, depth: {depth}) needs {want}")]
    SizeMismatch {
        /// Bytes present.
        got: usize,
        /// Bytes the header implies.
        want: usize,
        /// Header width.
        width: u32,
        /// Header height.
        height: u32,
        /// Whether depth was announced.
        depth: bool,
    },
    /// The depth section is not 4-byte aligned in memory.
    #[error("frame depth section is not aligned for f32 access")]
    DepthMisaligned,
    /// The frame has no depth section.
    #[error("frame carries no depth")]
    NoDepth,
    /// A view index past the last view.
    #[error("view {index} requested from a frame of {views} views")]
    NoSuchView {
        /// Requested view.
        index: u32,
        /// Views present.
        views: u32,
    },
}

/// A validated, read-only view of one frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    header: FrameHeader,
    layout: FrameLayout,
    bytes: &'a [u8],
}

impl<'a> FrameView<'a> {
    /// Validates `bytes` against `header`.
    pub fn new(header: &FrameHeader, bytes: &'a [u8]) -> Result<Self, FrameError> {
        let layout = header.layout()?;
        if bytes.len() != layout.payload_len() {
            return Err(FrameError::SizeMismatch {
                got: bytes.len(),
                want: layout.payload_len(),
                width: header.width,
                height: header.height,
                depth: header.has_depth(),
            });
        }
        Ok(FrameView { header: *header, layout, bytes })
    }

    /// The header.
    pub fn header(&self) -> &FrameHeader {
        &self.header
    }
    /// The layout.
    pub fn layout(&self) -> FrameLayout {
        self.layout
    }
    /// The RGB8 mosaic, row-major.
    pub fn rgb(&self) -> &'a [u8] {
        &self.bytes[..self.layout.rgb_len()]
    }
    /// The RGB8 bytes of one view (0 = front, 1 = down).
    pub fn view_rgb(&self, index: u32) -> Result<&'a [u8], FrameError> {
        if index >= self.layout.views {
            return Err(FrameError::NoSuchView { index, views: self.layout.views });
        }
        let n = self.layout.width as usize * self.layout.width as usize * 3;
        Ok(&self.rgb()[index as usize * n..(index as usize + 1) * n])
    }
    /// The depth section as f32 metres, when present and aligned.
    pub fn depth(&self) -> Result<&'a [f32], FrameError> {
        if !self.layout.depth {
            return Err(FrameError::NoDepth);
        }
        let d = &self.bytes[self.layout.depth_offset()..];
        bytemuck::try_cast_slice(d).map_err(|_| FrameError::DepthMisaligned)
    }
    /// One depth value (m) at pixel `(x, y)` of the mosaic, whatever the alignment.
    pub fn depth_at(&self, x: u32, y: u32) -> Option<f32> {
        if !self.layout.depth || x >= self.layout.width || y >= self.layout.height() {
            return None;
        }
        let i = self.layout.depth_offset() + (y as usize * self.layout.width as usize + x as usize) * 4;
        let b: [u8; 4] = self.bytes[i..i + 4].try_into().ok()?;
        Some(f32::from_ne_bytes(b))
    }
}

/// A mutable split of a payload buffer, for writing a frame in place.
#[derive(Debug)]
pub struct FrameViewMut<'a> {
    /// The RGB8 section.
    pub rgb: &'a mut [u8],
    /// The depth section (f32 metres), when the layout has one.
    pub depth: Option<&'a mut [f32]>,
}

impl<'a> FrameViewMut<'a> {
    /// Splits `bytes` (exactly `layout.payload_len()` long) into RGB and depth,
    /// zeroing the padding between them.
    pub fn new(layout: FrameLayout, bytes: &'a mut [u8]) -> Result<Self, FrameError> {
        if bytes.len() != layout.payload_len() {
            return Err(FrameError::SizeMismatch {
                got: bytes.len(),
                want: layout.payload_len(),
                width: layout.width,
                height: layout.height(),
                depth: layout.depth,
            });
        }
        let (rgb, rest) = bytes.split_at_mut(layout.rgb_len());
        let depth = if layout.depth {
            let (pad, d) = rest.split_at_mut(layout.depth_offset() - layout.rgb_len());
            pad.fill(0);
            Some(bytemuck::try_cast_slice_mut(d).map_err(|_| FrameError::DepthMisaligned)?)
        } else {
            None
        };
        Ok(FrameViewMut { rgb, depth })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_32_bytes_without_padding() {
        assert_eq!(std::mem::size_of::<FrameHeader>(), 32);
        assert_eq!(std::mem::align_of::<FrameHeader>(), 8);
    }

    #[test]
    fn layout_sizes() {
        let l = FrameLayout::mosaic(384, false).unwrap();
        assert_eq!((l.width(), l.height()), (384, 768));
        assert_eq!(l.payload_len(), 384 * 768 * 3); // 884,736 B
        let l = FrameLayout::mosaic(96, true).unwrap();
        assert_eq!(l.depth_offset() % DEPTH_ALIGN, 0);
        assert_eq!(l.payload_len(), l.depth_offset() + 96 * 192 * 4);
        let odd = FrameLayout::new(5, 1, true).unwrap();
        assert_eq!(odd.rgb_len(), 75);
        assert_eq!(odd.depth_offset(), 128);
        assert_eq!(FrameLayout::mosaic(0, false), Err(FrameError::BadViewSize(0)));
        assert_eq!(FrameLayout::new(64, 0, false), Err(FrameError::BadViews(0)));
        assert_eq!(FrameLayout::new(5000, 2, false), Err(FrameError::BadViewSize(5000)));
    }

    #[test]
    fn view_roundtrip_with_depth() {
        let l = FrameLayout::mosaic(8, true).unwrap();
        // u32 storage keeps the buffer 4-byte aligned for the f32 section.
        let mut store = vec![0u32; l.payload_len() / 4];
        let buf: &mut [u8] = bytemuck::cast_slice_mut(&mut store);
        {
            let w = FrameViewMut::new(l, buf).unwrap();
            w.rgb.iter_mut().enumerate().for_each(|(i, p)| *p = i as u8);
            let d = w.depth.unwrap();
            d.iter_mut().enumerate().for_each(|(i, v)| *v = i as f32 * 0.5);
        }
        let h = l.header(7, 123);
        let v = FrameView::new(&h, buf).unwrap();
        assert_eq!(v.header().seq, 7);
        assert_eq!(v.rgb()[5], 5);
        assert_eq!(v.view_rgb(1).unwrap()[0], (8 * 8 * 3) as u8);
        assert_eq!(v.depth().unwrap()[3], 1.5);
        assert_eq!(v.depth_at(1, 1), Some(4.5));
        assert_eq!(v.depth_at(8, 0), None);
        assert!(matches!(v.view_rgb(2), Err(FrameError::NoSuchView { .. })));
    }

    #[test]
    fn wrong_sizes_are_errors() {
        let l = FrameLayout::mosaic(8, false).unwrap();
        let h = l.header(0, 0);
        let buf = vec![0u8; l.payload_len() - 1];
        let e = FrameView::new(&h, &buf).unwrap_err();
        assert!(matches!(e, FrameError::SizeMismatch { got: 383, want: 384, .. }), "{e}");
        assert!(e.to_string().contains("383"));
        let mut bad = h;
        bad.height = 15;
        assert!(matches!(FrameView::new(&bad, &buf), Err(FrameError::HeightMismatch { .. })));
        let mut bad = h;
        bad.flags = 0x10;
        assert_eq!(bad.layout(), Err(FrameError::UnknownFlags(0x10)));
        let mut bad = h;
        bad.width = 0;
        assert_eq!(bad.layout(), Err(FrameError::BadViewSize(0)));
        let full = vec![0u8; l.payload_len()];
        assert_eq!(FrameView::new(&h, &full).unwrap().depth(), Err(FrameError::NoDepth));
        let mut small = vec![0u8; 10];
        assert!(FrameViewMut::new(l, &mut small).is_err());
    }
}
