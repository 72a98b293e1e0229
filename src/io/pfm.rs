//! Portable Float Map: `Pf` (one channel) or `PF` (three), rows bottom to top,
//! byte order given by the sign of the scale (negative = little-endian).

use super::atomic::write_atomic;
use super::map::DisparityMap;
use anyhow::{bail, Context, Result};
use std::path::Path;

/// Largest PFM file read: a three-channel map of the largest size accepted, plus header.
const PFM_MAX_BYTES: u64 = super::limits::MAX_PIXELS * 12 + 4096;

/// Reads a PFM file. For a three-channel `PF` file the first channel is kept.
pub fn read_pfm(path: &Path) -> Result<DisparityMap> {
    let bytes = super::limits::read_file(path, PFM_MAX_BYTES)?;
    parse_pfm(&bytes).with_context(|| format!("{}: not a valid PFM file", path.display()))
}

/// Parses PFM bytes. Header tokens may be separated by any whitespace and
/// `#` comment lines; exactly one whitespace byte separates the scale from the data.
pub fn parse_pfm(bytes: &[u8]) -> Result<DisparityMap> {
    let mut pos = 0usize;
    let mut tokens: Vec<String> = Vec::with_capacity(4);
    while tokens.len() < 4 {
        // Skip whitespace and comments between tokens.
        loop {
            match bytes.get(pos) {
                Some(b) if b.is_ascii_whitespace() => pos += 1,
                Some(b'#') => {
                    while let Some(&b) = bytes.get(pos) {
                        pos += 1;
                        if b == b'\n' {
                            break;
                        }
                    }
                }
                Some(_) => break,
                None => bail!("header ends early (found {} of 4 fields)", tokens.len()),
            }
        }
        let start = pos;
        while let Some(b) = bytes.get(pos) {
            if b.is_ascii_whitespace() || (tokens.is_empty() && pos - start == 2) {
                break;
            }
            pos += 1;
        }
        let token = std::str::from_utf8(&bytes[start..pos]).context("header is not text")?;
        tokens.push(token.to_string());
    }
    let channels = match tokens[0].as_str() {
        "Pf" => 1usize,
        "PF" => 3usize,
        other => bail!("unknown PFM type {other:?} (expected Pf or PF)"),
    };
    let width: usize = tokens[1]
        .parse()
        .with_context(|| format!("bad width {:?}", tokens[1]))?;
    let height: usize = tokens[2]
        .parse()
        .with_context(|| format!("bad height {:?}", tokens[2]))?;
    let scale: f64 = tokens[3]
        .parse()
        .with_context(|| format!("bad scale {:?}", tokens[3]))?;
    super::limits::check_pixels(width as u64, height as u64, "header")?;
    if scale == 0.0 || !scale.is_finite() {
        bail!("scale must be non-zero, found {scale}");
    }
    // The single whitespace byte that ends the header.
    match bytes.get(pos) {
        Some(b) if b.is_ascii_whitespace() => pos += 1,
        _ => bail!("header is not followed by data"),
    }
    let little_endian = scale < 0.0;
    let needed = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels * 4))
        .context("image dimensions overflow")?;
    let data = &bytes[pos..];
    if data.len() < needed {
        bail!(
            "truncated: {width}x{height}x{channels} needs {needed} bytes of pixel data, found {}",
            data.len()
        );
    }
    let mut out = vec![0f32; width * height];
    for (file_row, chunk) in data[..needed]
        .chunks_exact(width * channels * 4)
        .enumerate()
    {
        let y = height - 1 - file_row; // stored bottom to top
        for x in 0..width {
            let o = x * channels * 4;
            let b = [chunk[o], chunk[o + 1], chunk[o + 2], chunk[o + 3]];
            out[y * width + x] = if little_endian {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            };
        }
    }
    Ok(DisparityMap::new(width, height, out))
}

/// Serialises a map as little-endian `Pf` with scale -1.
pub fn encode_pfm(map: &DisparityMap) -> Vec<u8> {
    let header = format!("Pf\n{} {}\n-1\n", map.width, map.height);
    let mut out = Vec::with_capacity(header.len() + map.data.len() * 4);
    out.extend_from_slice(header.as_bytes());
    for y in (0..map.height).rev() {
        for v in map.row(y) {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

pub fn write_pfm(path: &Path, map: &DisparityMap) -> Result<()> {
    let bytes = encode_pfm(map);
    write_atomic(path, |w| {
        w.write_all(&bytes)?;
        Ok(())
    })
}
