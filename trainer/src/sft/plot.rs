//! The loss curve of a run as a PNG.

use super::error::*;
use std::path::Path;

/// Draws the loss curves (training loss, its moving average, validation points)
/// as a PNG, log-scaled in y.
pub fn plot_losses(path: &Path, losses: &[f32], val: &[(u64, f32)]) -> Result<(), SftError> {
    let (w, h) = (900u32, 450u32);
    let (ml, mr, mt, mb) = (50i64, 20i64, 20i64, 40i64);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let vals: Vec<f32> =
        losses.iter().chain(val.iter().map(|v| &v.1)).copied().filter(|v| v.is_finite() && *v > 0.0).collect();
    if vals.is_empty() {
        return Err(io(path, "no finite loss to plot"));
    }
    let lo = vals.iter().copied().fold(f32::INFINITY, f32::min).ln();
    let hi = vals.iter().copied().fold(f32::NEG_INFINITY, f32::max).ln().max(lo + 1e-3);
    let n = losses.len().max(1) as f64;
    let px = |i: f64| ml + ((i / n) * (w as i64 - ml - mr) as f64) as i64;
    let py = |v: f32| mt + (((hi - v.max(1e-12).ln()) / (hi - lo)) as f64 * (h as i64 - mt - mb) as f64) as i64;
    let mut put = |x: i64, y: i64, c: [u8; 3]| {
        if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
            img.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    };
    // Axes and decade grid lines (log scale).
    for x in ml..(w as i64 - mr) {
        put(x, h as i64 - mb, [0, 0, 0]);
    }
    for y in mt..=(h as i64 - mb) {
        put(ml, y, [0, 0, 0]);
    }
    let mut d = lo.exp().log10().floor() as i32;
    while (10f32.powi(d)).ln() <= hi {
        let y = py(10f32.powi(d));
        if y >= mt {
            for x in (ml..(w as i64 - mr)).step_by(4) {
                put(x, y, [200, 200, 200]);
            }
        }
        d += 1;
    }
    let mut line = |pts: &[(i64, i64)], c: [u8; 3]| {
        for p in pts.windows(2) {
            let (dx, dy) = (p[1].0 - p[0].0, p[1].1 - p[0].1);
            let k = dx.abs().max(dy.abs()).max(1);
            for t in 0..=k {
                put(p[0].0 + dx * t / k, p[0].1 + dy * t / k, c);
            }
        }
    };
    let raw: Vec<(i64, i64)> = losses.iter().enumerate().map(|(i, &l)| (px(i as f64), py(l))).collect();
    line(&raw, [170, 200, 255]);
    let mut ema = Vec::with_capacity(losses.len());
    let mut e = losses.first().copied().unwrap_or(0.0);
    for (i, &l) in losses.iter().enumerate() {
        e = 0.95 * e + 0.05 * l;
        ema.push((px(i as f64), py(e)));
    }
    line(&ema, [0, 60, 200]);
    let vpts: Vec<(i64, i64)> = val.iter().map(|&(s, l)| (px(s as f64), py(l))).collect();
    line(&vpts, [220, 80, 0]);
    for &(x, y) in &vpts {
        for dx in -3..=3 {
            for dy in -3..=3 {
                put(x + dx, y + dy, [220, 80, 0]);
            }
        }
    }
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png).map_err(|e| io(path, e))?;
    crate::fsutil::write_atomic(path, buf.get_ref()).map_err(|e| io(path, e))
}
