//! KITTI devkit rules: what a valid prediction is, and the background
//! interpolation that fills the pixels a method left empty.

use crate::io::DisparityMap;

/// The devkit marks invalid pixels with -1 and treats d >= 0 as valid.
pub const INVALID: f32 = -1.0;

/// The devkit's `d >= 0`; non-finite values (our readers' "invalid", e.g. a
/// KITTI PNG's 0 read as +inf) are invalid too.
pub fn is_valid(d: f32) -> bool {
    d.is_finite() && d >= 0.0
}

/// Fills invalid pixels as the devkit's `interpolateBackground` does: each
/// interior gap of a row takes the smaller of its two neighbours, the row
/// ends are extended from the first / last valid pixel, then each column is
/// extended above its first and below its last valid pixel (so empty rows at
/// the top or bottom are filled; an empty row between valid rows stays -1,
/// as in the devkit). A map without any valid pixel stays invalid (-1).
pub fn interpolate_background(map: &DisparityMap) -> DisparityMap {
    let (w, h) = map.size();
    let mut d: Vec<f32> = map
        .data
        .iter()
        .map(|&v| if is_valid(v) { v } else { INVALID })
        .collect();
    for y in 0..h {
        let row = &mut d[y * w..(y + 1) * w];
        let mut count = 0usize;
        for u in 0..w {
            if is_valid(row[u]) {
                if count >= 1 {
                    let u1 = u - count;
                    let u2 = u - 1;
                    // A gap touching the left edge is left to the extrapolation below.
                    if u1 > 0 && u2 < w - 1 {
                        let fill = row[u1 - 1].min(row[u2 + 1]);
                        row[u1..=u2].fill(fill);
                    }
                }
                count = 0;
            } else {
                count += 1;
            }
        }
        if let Some(first) = row.iter().position(|&v| is_valid(v)) {
            let v = row[first];
            row[..first].fill(v);
        }
        if let Some(last) = row.iter().rposition(|&v| is_valid(v)) {
            let v = row[last];
            row[last + 1..].fill(v);
        }
    }
    for x in 0..w {
        if let Some(first) = (0..h).find(|&y| is_valid(d[y * w + x])) {
            let v = d[first * w + x];
            for y in 0..first {
                d[y * w + x] = v;
            }
        }
        if let Some(last) = (0..h).rev().find(|&y| is_valid(d[y * w + x])) {
            let v = d[last * w + x];
            for y in last + 1..h {
                d[y * w + x] = v;
            }
        }
    }
    DisparityMap::new(w, h, d)
}
