//! Bilinear resizing of interleaved f32 images, with half-pixel centres (as
//! OpenCV's INTER_LINEAR and PyTorch's align_corners=False): used by
//! `infer --scale` to run the model on a smaller pair and bring the
//! disparity back to the input's size.

/// Resizes `data` (`w x h`, `c` interleaved channels, rows top to bottom) to `nw x nh`.
pub fn bilinear(data: &[f32], w: usize, h: usize, c: usize, nw: usize, nh: usize) -> Vec<f32> {
    // Source coordinate and weights of each output column / row.
    let taps = |n: usize, src: usize| -> Vec<(usize, usize, f32)> {
        let s = src as f32 / n as f32;
        (0..n)
            .map(|i| {
                let x = ((i as f32 + 0.5) * s - 0.5).max(0.0);
                let x0 = (x.floor() as usize).min(src - 1);
                let x1 = (x0 + 1).min(src - 1);
                (x0, x1, x - x0 as f32)
            })
            .collect()
    };
    let (xs, ys) = (taps(nw, w), taps(nh, h));
    let mut out = vec![0f32; nw * nh * c];
    for (oy, &(y0, y1, fy)) in ys.iter().enumerate() {
        for (ox, &(x0, x1, fx)) in xs.iter().enumerate() {
            for ch in 0..c {
                let at = |x: usize, y: usize| data[(y * w + x) * c + ch];
                let top = at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx;
                let bottom = at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx;
                out[(oy * nw + ox) * c + ch] = top * (1.0 - fy) + bottom * fy;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_identity_and_constants_stay_constant() {
        let data: Vec<f32> = (0..12).map(|v| v as f32).collect();
        assert_eq!(bilinear(&data, 4, 3, 1, 4, 3), data);
        let flat = vec![7.0f32; 5 * 4 * 3];
        assert!(bilinear(&flat, 5, 4, 3, 13, 9)
            .iter()
            .all(|&v| (v - 7.0).abs() < 1e-6));
    }

    #[test]
    fn halving_averages_pixel_pairs() {
        // Half-pixel centres: output pixel i samples source x = 2i + 0.5.
        let data = vec![0.0f32, 2.0, 4.0, 6.0];
        assert_eq!(bilinear(&data, 4, 1, 1, 2, 1), vec![1.0, 5.0]);
    }
}
