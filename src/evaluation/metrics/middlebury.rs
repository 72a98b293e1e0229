//! Middlebury SDK (`evaldisp`) rules for predictions at lower resolution.

use crate::io::DisparityMap;
use anyhow::{bail, Result};

/// The integer factor by which a prediction is smaller than the ground truth
/// (1, 2 or 4), as `evaldisp` accepts: the sizes must match exactly.
pub fn resolution_factor(pred: (usize, usize), gt: (usize, usize)) -> Result<usize> {
    let (pw, ph) = pred;
    let (gw, gh) = gt;
    if let Some(k) = gw.checked_div(pw) {
        if matches!(k, 1 | 2 | 4) && k * pw == gw && k * ph == gh {
            return Ok(k);
        }
    }
    bail!("size {pw}x{ph} is not the ground truth's {gw}x{gh}, nor exactly 1/2 or 1/4 of it");
}

/// Nearest (pixel-replicating) upsampling by `k`, multiplying values by `k`
/// so the disparities are in ground-truth pixels. Infinite values stay infinite.
pub fn upsample_nearest(map: &DisparityMap, k: usize) -> DisparityMap {
    if k == 1 {
        return map.clone();
    }
    let (w, h) = (map.width * k, map.height * k);
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        let src = map.row(y / k);
        out.extend((0..w).map(|x| src[x / k] * k as f32));
    }
    DisparityMap::new(w, h, out)
}
