//! Input images: PNG or JPEG, 8 or 16 bit, gray or RGB(A), as RGB f32 in 0..255.

use super::limits::{check_pixels, MAX_SIDE};
use anyhow::{bail, Context, Result};
use std::path::Path;

/// Interleaved RGB, rows top to bottom, values 0..255 (16-bit input is scaled by 1/257).
#[derive(Clone, Debug)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// Opens an image file with the tool's size limits set, the format guessed from its bytes.
fn open_limited(path: &Path) -> Result<image::ImageReader<std::io::BufReader<std::fs::File>>> {
    crate::io::limits::regular_file(path)?;
    let mut reader = image::ImageReader::open(path)
        .with_context(|| format!("{}: cannot open", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("{}: cannot read", path.display()))?;
    if reader.format().is_none() {
        bail!(
            "{}: unreadable image format (expected PNG or JPEG)",
            path.display()
        );
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_SIDE as u32);
    limits.max_image_height = Some(MAX_SIDE as u32);
    limits.max_alloc = Some(MAX_DECODED_BYTES);
    reader.limits(limits);
    Ok(reader)
}

/// Largest decoded image buffer (a 16-bit RGBA image of 2^27 pixels).
const MAX_DECODED_BYTES: u64 = 1 << 30;

/// Decodes an image after checking the size its header claims: PNG, JPEG,
/// any bit depth; a truncated or corrupt file is an error naming it.
pub fn decode_image(path: &Path) -> Result<image::DynamicImage> {
    image_size(path)?;
    let reader = open_limited(path)?;
    super::panic_guard::catch(|| reader.decode())
        .with_context(|| {
            format!(
                "{}: corrupt image (the decoder failed on it)",
                path.display()
            )
        })?
        .with_context(|| format!("{}: corrupt or unsupported image", path.display()))
}

/// Most pixels one stored byte can stand for. Deflate expands at most about
/// 1032x (8 pixels a byte for 1-bit PNGs); a JPEG block needs a few bits. A
/// larger claim is a decompression bomb (fuzzing found a 369-byte JPEG that
/// claims 14649 x 14649 and made the decoder take 3 GB).
const MAX_PIXELS_PER_BYTE: u64 = 16384;

/// Reads an image; gray is replicated to three channels and alpha dropped.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    let img = decode_image(path)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    // Exact integer conversions: 8-bit values as they are, deeper ones / 257.
    let data = if img.color().bytes_per_pixel() / img.color().channel_count() == 1 {
        img.to_rgb8()
            .into_raw()
            .into_iter()
            .map(|v| v as f32)
            .collect()
    } else {
        img.to_rgb16()
            .into_raw()
            .into_iter()
            .map(|v| v as f32 / 257.0)
            .collect()
    };
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

/// Image size from the file header only (cheap: no pixel decoding).
pub fn image_size(path: &Path) -> Result<(usize, usize)> {
    let reader = open_limited(path)?;
    let (w, h) = super::panic_guard::catch(|| reader.into_dimensions())
        .with_context(|| {
            format!(
                "{}: corrupt image header (the decoder failed on it)",
                path.display()
            )
        })?
        .with_context(|| format!("{}: unreadable image header", path.display()))?;
    let shown = path.display().to_string();
    check_pixels(w as u64, h as u64, &shown)?;
    let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    if (w as u64) * (h as u64) > bytes.saturating_mul(MAX_PIXELS_PER_BYTE) {
        bail!("{shown}: claims {w}x{h} pixels, more than a {bytes}-byte image file can hold");
    }
    Ok((w as usize, h as usize))
}

/// Reads a rectified pair, refusing views of different sizes.
pub fn read_pair(left: &Path, right: &Path) -> Result<(RgbImage, RgbImage)> {
    let l = read_rgb(left)?;
    let r = read_rgb(right)?;
    if (l.width, l.height) != (r.width, r.height) {
        bail!(
            "{}: size {}x{} does not match the left view {} ({}x{})",
            right.display(),
            r.width,
            r.height,
            left.display(),
            l.width,
            l.height
        );
    }
    Ok((l, r))
}
