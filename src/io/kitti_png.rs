//! KITTI disparity PNG: one-channel uint16, disparity = value / 256, 0 = invalid.

use super::atomic::write_atomic;
use super::map::DisparityMap;
use anyhow::{bail, Result};
use image::{DynamicImage, ImageEncoder};
use std::path::Path;

/// Reads a KITTI-style 16-bit disparity PNG; invalid pixels become +inf.
pub fn read_kitti_png(path: &Path) -> Result<DisparityMap> {
    let img = super::image_file::decode_image(path)?;
    let gray = match img {
        DynamicImage::ImageLuma16(g) => g,
        other => bail!(
            "{}: expected a 1-channel 16-bit disparity PNG (KITTI format), found {:?}",
            path.display(),
            other.color()
        ),
    };
    let (w, h) = gray.dimensions();
    let data = gray.into_raw().into_iter().map(decode_value).collect();
    Ok(DisparityMap::new(w as usize, h as usize, data))
}

/// One stored value to a disparity: 0 is invalid (+inf here).
pub fn decode_value(v: u16) -> f32 {
    if v == 0 {
        f32::INFINITY
    } else {
        v as f32 / 256.0
    }
}

/// The devkit's writer: valid (finite, >= 0) pixels store max(d*256, 1)
/// truncated toward zero, so a valid pixel never reads back as invalid;
/// values past the uint16 range saturate.
pub fn encode_value(d: f32) -> u16 {
    if !d.is_finite() || d < 0.0 {
        return 0;
    }
    let v = (d as f64 * 256.0).max(1.0);
    if v >= 65535.0 {
        65535
    } else {
        v as u16 // `as` truncates
    }
}

pub fn write_kitti_png(path: &Path, map: &DisparityMap) -> Result<()> {
    let raw: Vec<u16> = map.data.iter().map(|&d| encode_value(d)).collect();
    let bytes: Vec<u8> = raw.iter().flat_map(|v| v.to_ne_bytes()).collect();
    write_atomic(path, |w| {
        image::codecs::png::PngEncoder::new(w).write_image(
            &bytes,
            map.width as u32,
            map.height as u32,
            image::ExtendedColorType::L16,
        )?;
        Ok(())
    })
}
