//! How a mosaic is fitted into the vision encoder's square input.
//!
//! The mosaic is `V × 2V` (front view over down view); the LLaVA-style encoder
//! takes an `S × S` square. Two fits are part of the model contract:
//!
//! * [`ImageFit::Pad`] — the mosaic is handed over as it is and llama.cpp pads
//!   it to the square with grey bands left and right (with `S = 2V`, half of the
//!   image tokens then see only padding).
//! * [`ImageFit::Stretch`] — every pixel is repeated a whole number of times
//!   across and down so that the mosaic fills the square exactly (with `S = 2V`,
//!   each column twice). No value is interpolated, so the trainer and the runtime
//!   produce the same bytes; every image token then sees the mosaic, and each one
//!   covers half as many of its columns.
//!
//! A projector GGUF made for the stretch says so under [`FIT_KEY`]; one without
//! the key takes the padded mosaic.
//!
//! ```
//! use aerodpo_core::ImageFit;
//! // A 2 × 4 mosaic (one red column over one blue column per view) into a 4 × 4 square.
//! let rgb: Vec<u8> = (0..8).flat_map(|i| [i as u8, 0, 0]).collect();
//! let sq = ImageFit::Stretch.apply(&rgb, 2, 4, 4).unwrap().rgb;
//! assert_eq!(sq.len(), 4 * 4 * 3);
//! assert_eq!(&sq[..12], &[0, 0, 0, 0, 0, 0, 1, 0, 0, 1, 0, 0]);
//! // The padded fit leaves the bytes to llama.cpp.
//! assert_eq!(ImageFit::Pad.apply(&rgb, 2, 4, 4).unwrap().rgb.len(), rgb.len());
//! ```

use std::borrow::Cow;

/// The projector GGUF key naming the fit (absent: [`ImageFit::Pad`]).
pub const FIT_KEY: &str = "aerodpo.image_fit";

/// How the mosaic reaches the square vision input.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFit {
    /// As it is; llama.cpp pads it to the square.
    #[default]
    Pad,
    /// Each pixel repeated a whole number of times across and down to fill the square.
    Stretch,
}

/// Why a mosaic cannot be fitted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FitError {
    /// The byte count is not `width · height · 3`.
    #[error("{got} bytes for a {width}×{height} RGB8 image ({want} expected)")]
    BadLength {
        /// Width, px.
        width: u32,
        /// Height, px.
        height: u32,
        /// Bytes expected.
        want: usize,
        /// Bytes given.
        got: usize,
    },
    /// The square is not a whole multiple of the image in both directions.
    #[error(
        "a {width}×{height} image cannot be stretched to the {size}×{size} vision input by repeating pixels: \
         {size} must be a whole multiple of both sides"
    )]
    NotWhole {
        /// Width, px.
        width: u32,
        /// Height, px.
        height: u32,
        /// The square's side.
        size: u32,
    },
}

/// A fit name that is neither `pad` nor `stretch`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown image fit {0:?} (expected \"pad\" or \"stretch\")")]
pub struct UnknownFit(pub String);

impl ImageFit {
    /// The name used in configs and GGUF metadata.
    pub const fn name(self) -> &'static str {
        match self {
            ImageFit::Pad => "pad",
            ImageFit::Stretch => "stretch",
        }
    }

    /// The image to hand to the vision preprocessor: `rgb` itself for
    /// [`ImageFit::Pad`], the `size × size` stretched square for
    /// [`ImageFit::Stretch`] (an image already that square is borrowed).
    pub fn apply(self, rgb: &[u8], width: u32, height: u32, size: u32) -> Result<Fitted<'_>, FitError> {
        let want = width as usize * height as usize * 3;
        if rgb.len() != want {
            return Err(FitError::BadLength { width, height, want, got: rgb.len() });
        }
        if self == ImageFit::Pad || (width == size && height == size) {
            return Ok(Fitted { rgb: Cow::Borrowed(rgb), width, height });
        }
        if width == 0 || height == 0 || size == 0 || !size.is_multiple_of(width) || !size.is_multiple_of(height) {
            return Err(FitError::NotWhole { width, height, size });
        }
        let (kx, ky, w, s) = ((size / width) as usize, (size / height) as usize, width as usize, size as usize);
        let mut out = Vec::with_capacity(s * s * 3);
        for row in rgb.chunks_exact(w * 3) {
            let start = out.len();
            for px in row.chunks_exact(3) {
                for _ in 0..kx {
                    out.extend_from_slice(px);
                }
            }
            for _ in 1..ky {
                out.extend_from_within(start..start + s * 3);
            }
        }
        Ok(Fitted { rgb: Cow::Owned(out), width: size, height: size })
    }
}

/// An image as [`ImageFit::apply`] hands it on: its pixels and size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fitted<'a> {
    /// RGB8, row-major.
    pub rgb: Cow<'a, [u8]>,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
}

impl std::fmt::Display for ImageFit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ImageFit {
    type Err = UnknownFit;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "pad" => Ok(ImageFit::Pad),
            "stretch" => Ok(ImageFit::Stretch),
            other => Err(UnknownFit(other.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mosaic(w: u32, h: u32) -> Vec<u8> {
        (0..w * h).flat_map(|i| [(i % 251) as u8, (i / 251) as u8, 7]).collect()
    }

    #[test]
    fn stretch_repeats_every_pixel_and_nothing_else() {
        let (w, h, s) = (6u32, 12u32, 12u32);
        let rgb = mosaic(w, h);
        let sq = ImageFit::Stretch.apply(&rgb, w, h, s).unwrap().rgb;
        assert_eq!(sq.len(), (s * s * 3) as usize);
        for y in 0..s as usize {
            for x in 0..s as usize {
                let src = (y * w as usize + x / 2) * 3;
                assert_eq!(&sq[(y * s as usize + x) * 3..][..3], &rgb[src..src + 3], "({x}, {y})");
            }
        }
        // Down as well as across.
        let sq = ImageFit::Stretch.apply(&rgb, w, h, 24).unwrap().rgb;
        let at = |x: usize, y: usize| &sq[(y * 24 + x) * 3..][..3];
        assert_eq!(at(23, 23), &rgb[((11 * w + 5) * 3) as usize..][..3]);
        assert_eq!(at(5, 3), at(4, 2));
        assert_ne!(at(4, 2), at(0, 0));
    }

    #[test]
    fn pad_and_a_square_are_borrowed() {
        let rgb = mosaic(4, 8);
        assert!(matches!(ImageFit::Pad.apply(&rgb, 4, 8, 8).unwrap().rgb, Cow::Borrowed(_)));
        let sq = mosaic(8, 8);
        assert!(matches!(ImageFit::Stretch.apply(&sq, 8, 8, 8).unwrap().rgb, Cow::Borrowed(_)));
    }

    #[test]
    fn bad_sizes_are_named() {
        let rgb = mosaic(5, 10);
        let e = ImageFit::Stretch.apply(&rgb, 5, 10, 16).unwrap_err();
        assert_eq!(e, FitError::NotWhole { width: 5, height: 10, size: 16 });
        assert!(e.to_string().contains("5×10") && e.to_string().contains("16×16"), "{e}");
        let e = ImageFit::Pad.apply(&rgb[1..], 5, 10, 16).unwrap_err();
        assert!(matches!(e, FitError::BadLength { want: 150, got: 149, .. }), "{e}");
        assert!(ImageFit::Stretch.apply(&[], 0, 0, 8).is_err());
        assert_eq!("stretch".parse::<ImageFit>().unwrap(), ImageFit::Stretch);
        assert_eq!("pad".parse::<ImageFit>().unwrap().to_string(), "pad");
        assert!("fill".parse::<ImageFit>().unwrap_err().to_string().contains("\"fill\""));
    }
}
