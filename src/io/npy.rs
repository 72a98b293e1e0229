//! NumPy `.npy` files holding one 2-D float map.

use super::atomic::write_atomic;
use super::map::DisparityMap;
use anyhow::{bail, Context, Result};
use std::path::Path;

const MAGIC: &[u8] = b"\x93NUMPY";

/// Writes a version 1.0 file with descr `<f4` and shape (H, W); the header is
/// padded so the data starts on a 64-byte boundary, as NumPy writes it.
pub fn encode_npy(map: &DisparityMap) -> Vec<u8> {
    let dict = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}",
        map.height, map.width
    );
    let unpadded = MAGIC.len() + 2 + 2 + dict.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    let header_len = dict.len() + pad + 1;
    let mut out = Vec::with_capacity(unpadded + pad + map.data.len() * 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header_len as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.extend(std::iter::repeat_n(b' ', pad));
    out.push(b'\n');
    for v in &map.data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

pub fn write_npy(path: &Path, map: &DisparityMap) -> Result<()> {
    let bytes = encode_npy(map);
    write_atomic(path, |w| {
        w.write_all(&bytes)?;
        Ok(())
    })
}

pub fn read_npy(path: &Path) -> Result<DisparityMap> {
    // Up to a float64 map of the largest size accepted, plus header.
    let max = super::limits::MAX_PIXELS * 8 + (1 << 16);
    let bytes = super::limits::read_file(path, max)?;
    parse_npy(&bytes).with_context(|| format!("{}: not a usable .npy disparity", path.display()))
}

/// Parses versions 1 to 3, little- or big-endian f4 or f8, C or Fortran
/// order, of shape (H, W), (1, H, W) or (H, W, 1).
pub fn parse_npy(bytes: &[u8]) -> Result<DisparityMap> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        bail!("missing the NumPy magic bytes");
    }
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                bail!("truncated header");
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => bail!("unsupported .npy version {v}"),
    };
    let header = bytes
        .get(start..start + header_len)
        .context("truncated header")?;
    let header = std::str::from_utf8(header).context("header is not text")?;
    let descr = dict_value(header, "descr").context("header has no 'descr'")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let fortran = dict_value(header, "fortran_order").context("header has no 'fortran_order'")?;
    let fortran = match fortran.trim() {
        "True" => true,
        "False" => false,
        other => bail!("bad fortran_order {other:?}"),
    };
    let shape_text = dict_value(header, "shape").context("header has no 'shape'")?;
    let dims: Vec<usize> = shape_text
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .with_context(|| format!("bad shape entry {s:?}"))
        })
        .collect::<Result<_>>()?;
    let (h, w) = match dims.as_slice() {
        [h, w] => (*h, *w),
        [1, h, w] => (*h, *w),
        [h, w, 1] => (*h, *w),
        _ => bail!("shape {dims:?} is not a single-channel 2-D map"),
    };
    let (size, little, is_f64) = match descr {
        "<f4" | "|f4" | "=f4" => (4, true, false),
        ">f4" => (4, false, false),
        "<f8" | "=f8" => (8, true, true),
        ">f8" => (8, false, true),
        other => bail!("dtype {other:?} is not float32 or float64"),
    };
    let data = &bytes[start + header_len..];
    let needed = h
        .checked_mul(w)
        .and_then(|n| n.checked_mul(size))
        .context("shape overflows")?;
    super::limits::check_pixels(w as u64, h as u64, "shape")?;
    if data.len() < needed {
        bail!(
            "truncated: shape ({h}, {w}) needs {needed} bytes of data, found {}",
            data.len()
        );
    }
    let values: Vec<f32> = data[..needed]
        .chunks_exact(size)
        .map(|c| match (is_f64, little) {
            (false, true) => f32::from_le_bytes(c.try_into().unwrap()),
            (false, false) => f32::from_be_bytes(c.try_into().unwrap()),
            (true, true) => f64::from_le_bytes(c.try_into().unwrap()) as f32,
            (true, false) => f64::from_be_bytes(c.try_into().unwrap()) as f32,
        })
        .collect();
    let values = if fortran {
        // Column-major: element (y, x) is at x * h + y.
        let mut out = vec![0f32; h * w];
        for y in 0..h {
            for x in 0..w {
                out[y * w + x] = values[x * h + y];
            }
        }
        out
    } else {
        values
    };
    Ok(DisparityMap::new(w, h, values))
}

/// The text after `'key':` up to the next top-level comma of the header dict.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let needle_single = format!("'{key}'");
    let needle_double = format!("\"{key}\"");
    let at = header
        .find(&needle_single)
        .or_else(|| header.find(&needle_double))?;
    let rest = &header[at + key.len() + 2..];
    let rest = rest.trim_start().strip_prefix(':')?.trim_start();
    let mut depth = 0i32;
    for (i, ch) in rest.char_indices() {
        match ch {
            '(' => depth += 1,
            ')' => {
                depth -= 1;
                if depth == 0 {
                    return Some(&rest[..=i]);
                }
            }
            ',' | '}' if depth == 0 => return Some(rest[..i].trim()),
            _ => {}
        }
    }
    None
}
