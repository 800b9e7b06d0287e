//! How a 1:2 mosaic (front view over down view) reaches the vision tower.
//!
//! llama.cpp's `mlp` projector uses the fixed-size preprocessor: the RGB image is
//! fitted into the `clip.vision.image_size` square keeping its aspect ratio
//! (`scale = min(S/w, S/h)`, new size rounded up) and centred on a canvas of
//! LLaVA grey `(122, 116, 104)`, then each channel becomes `(x/255 − mean)/std`
//! in f32, planar (CHW). For a `V × 2V` mosaic with `S = 2V` the scale is exactly 1,
//! so no pixel is resampled: the mosaic is copied into columns `V/2 .. 3V/2` and
//! the `V/2`-wide bands left and right are grey. The tiny model therefore sees
//! `(S/P)²` patches of which the outer `V/(2P)` patch columns on each side are grey.
//!
//! [`preprocess`] does exactly that (and refuses sizes that would need llama.cpp's
//! Pillow-style bicubic resampling, which the trainer does not reimplement).
//!
//! A model with `mosaic.fit = "stretch"` is given the mosaic stretched to the
//! square by repeating each column (`aerodpo_core::ImageFit`): the runtime does
//! that before llama.cpp sees the image, and a square is used as it is.

use crate::config::ModelConfig;
use aerodpo_core::FitError;

/// The pad colour of llama.cpp's LLaVA-style preprocessing.
pub const PAD_COLOR: [u8; 3] = [122, 116, 104];

/// Why a mosaic cannot be preprocessed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MosaicError {
    /// The byte count is not `width · height · 3`.
    #[error("mosaic RGB buffer has {got} bytes, {width}×{height}×3 = {want} expected")]
    BadLength {
        /// Width, px.
        width: usize,
        /// Height, px.
        height: usize,
        /// Bytes expected.
        want: usize,
        /// Bytes given.
        got: usize,
    },
    /// The size would need resampling to fit the square.
    #[error(
        "a {width}×{height} image would be resampled to fit the {size}×{size} vision input; \
         give an image whose longer side is {size} px"
    )]
    NeedsResampling {
        /// Width, px.
        width: usize,
        /// Height, px.
        height: usize,
        /// `clip.vision.image_size`.
        size: usize,
    },
}

/// The padded square RGB8 image (`S × S × 3`, row-major) llama.cpp builds from `rgb`.
pub fn pad_to_square(rgb: &[u8], width: usize, height: usize, size: usize) -> Result<Vec<u8>, MosaicError> {
    let want = width * height * 3;
    if rgb.len() != want || width == 0 || height == 0 {
        return Err(MosaicError::BadLength { width, height, want, got: rgb.len() });
    }
    if width == size && height == size {
        return Ok(rgb.to_vec());
    }
    // PAD_CEIL, computed in f32 as llama.cpp does.
    let scale = (size as f32 / width as f32).min(size as f32 / height as f32);
    let new_w = ((width as f32 * scale).ceil() as usize).min(size);
    let new_h = ((height as f32 * scale).ceil() as usize).min(size);
    if new_w != width || new_h != height {
        return Err(MosaicError::NeedsResampling { width, height, size });
    }
    let (ox, oy) = ((size - new_w) / 2, (size - new_h) / 2);
    let mut out = Vec::with_capacity(size * size * 3);
    for _ in 0..size * size {
        out.extend_from_slice(&PAD_COLOR);
    }
    for y in 0..height {
        let src = &rgb[y * width * 3..(y + 1) * width * 3];
        let d = ((y + oy) * size + ox) * 3;
        out[d..d + width * 3].copy_from_slice(src);
    }
    Ok(out)
}

/// Normalised planar pixels (`3 × S × S`, f32) of a mosaic, exactly as the mmproj
/// graph receives them.
///
/// With `mosaic.fit = "stretch"` the mosaic is first stretched to the square
/// ([`aerodpo_core::ImageFit::apply`], as the runtime does before llama.cpp sees it).
pub fn preprocess(cfg: &ModelConfig, rgb: &[u8], width: usize, height: usize) -> Result<Vec<f32>, MosaicError> {
    let s = cfg.vision.image_size;
    let fitted = cfg.mosaic.fit.apply(rgb, width as u32, height as u32, s as u32).map_err(|e| match e {
        FitError::BadLength { want, got, .. } => MosaicError::BadLength { width, height, want, got },
        FitError::NotWhole { .. } => MosaicError::NeedsResampling { width, height, size: s },
    })?;
    let sq = pad_to_square(&fitted.rgb, fitted.width as usize, fitted.height as usize, s)?;
    let (mean, std) = (cfg.vision.image_mean, cfg.vision.image_std);
    let n = s * s;
    let mut out = vec![0f32; 3 * n];
    for i in 0..n {
        for c in 0..3 {
            let x = sq[i * 3 + c] as f32 / 255.0f32;
            out[c * n + i] = (x - mean[c]) / std[c];
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mosaic_is_centred_on_grey() {
        let (w, h) = (4usize, 8usize);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
        let sq = pad_to_square(&rgb, w, h, 8).unwrap();
        assert_eq!(sq.len(), 8 * 8 * 3);
        // Row 3: two grey pixels, the 4 source pixels, two grey pixels.
        let row = &sq[3 * 8 * 3..4 * 8 * 3];
        assert_eq!(&row[0..3], &PAD_COLOR);
        assert_eq!(&row[3..6], &PAD_COLOR);
        assert_eq!(&row[6..18], &rgb[3 * w * 3..4 * w * 3]);
        assert_eq!(&row[18..21], &PAD_COLOR);
        assert!(matches!(pad_to_square(&rgb, w, h, 16), Err(MosaicError::NeedsResampling { .. })));
        assert!(matches!(pad_to_square(&rgb[1..], w, h, 8), Err(MosaicError::BadLength { .. })));
        assert_eq!(pad_to_square(&rgb[..4 * 4 * 3], 4, 4, 4).unwrap(), rgb[..48].to_vec());
    }

    #[test]
    fn a_stretched_mosaic_fills_the_square_with_repeated_columns() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/fixture.toml");
        let mut cfg = ModelConfig::from_file(&path).unwrap();
        let (v, s) = (cfg.mosaic.view_size, cfg.vision.image_size);
        let rgb: Vec<u8> = (0..v * 2 * v * 3).map(|i| (i * 7 % 253) as u8).collect();
        let padded = preprocess(&cfg, &rgb, v, 2 * v).unwrap();
        cfg.mosaic.fit = aerodpo_core::ImageFit::Stretch;
        let stretched = preprocess(&cfg, &rgb, v, 2 * v).unwrap();
        let n = s * s;
        let at = |px: &[f32], c: usize, x: usize, y: usize| px[c * n + y * s + x];
        for c in 0..3 {
            for y in [0, 5, 2 * v - 1] {
                // Padded: the mosaic's column x is at v/2 + x; stretched: at 2x and 2x + 1.
                for x in [0, 3, v - 1] {
                    let p = at(&padded, c, v / 2 + x, y);
                    assert_eq!(at(&stretched, c, 2 * x, y), p);
                    assert_eq!(at(&stretched, c, 2 * x + 1, y), p);
                }
            }
        }
        // No grey band is left in the stretched square.
        let grey = (PAD_COLOR[0] as f32 / 255.0 - cfg.vision.image_mean[0]) / cfg.vision.image_std[0];
        assert_eq!(at(&padded, 0, 0, 0), grey);
        assert_ne!(at(&stretched, 0, 0, 0), grey);
        // The wrong size is still named.
        let e = preprocess(&cfg, &rgb[..80 * 160 * 3], 80, 160).unwrap_err();
        assert!(matches!(e, MosaicError::NeedsResampling { width: 80, height: 160, .. }), "{e}");
    }
}
