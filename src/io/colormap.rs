//! Turbo colour-mapped 8-bit PNG of a disparity map, for looking at.

use super::atomic::write_atomic;
use super::map::{ColorRange, DisparityMap};
use anyhow::Result;
use image::ImageEncoder;
use std::path::Path;

/// Robust default range: the 2nd and 98th percentiles of the finite values,
/// so a few outliers do not wash out the map.
pub fn resolve_range(map: &DisparityMap, range: ColorRange) -> (f32, f32) {
    let (lo, hi) = match (range.vmin, range.vmax) {
        (Some(a), Some(b)) => (a, b),
        _ => {
            let mut finite: Vec<f32> = map.data.iter().copied().filter(|v| v.is_finite()).collect();
            if finite.is_empty() {
                (0.0, 1.0)
            } else {
                finite.sort_by(|a, b| a.total_cmp(b));
                let pick = |q: f64| finite[((finite.len() - 1) as f64 * q).round() as usize];
                (
                    range.vmin.unwrap_or(pick(0.02)),
                    range.vmax.unwrap_or(pick(0.98)),
                )
            }
        }
    };
    if hi > lo {
        (lo, hi)
    } else {
        (lo, lo + 1.0)
    }
}

/// RGB bytes; non-finite pixels are black.
pub fn colorize(map: &DisparityMap, range: ColorRange) -> Vec<u8> {
    let (lo, hi) = resolve_range(map, range);
    let mut out = Vec::with_capacity(map.data.len() * 3);
    for &v in &map.data {
        if v.is_finite() {
            let t = ((v - lo) / (hi - lo)).clamp(0.0, 1.0) as f64;
            let c = colorous::TURBO.eval_continuous(t);
            out.extend_from_slice(&[c.r, c.g, c.b]);
        } else {
            out.extend_from_slice(&[0, 0, 0]);
        }
    }
    out
}

pub fn write_color_png(path: &Path, map: &DisparityMap, range: ColorRange) -> Result<()> {
    let rgb = colorize(map, range);
    write_atomic(path, |w| {
        image::codecs::png::PngEncoder::new(w).write_image(
            &rgb,
            map.width as u32,
            map.height as u32,
            image::ExtendedColorType::Rgb8,
        )?;
        Ok(())
    })
}
