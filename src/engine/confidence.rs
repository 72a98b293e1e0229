//! A per-pixel confidence from left-right consistency: the model also runs on the mirrored
//! pair (the right view, mirrored, as the left), which gives the right view's disparity; a
//! left pixel whose match in the right view points back to it is trusted, one whose match
//! disagrees (occlusions, mismatches, thin structures lost) or falls outside the right view
//! is not.
//!
//! The discrepancy `e(x, y) = |d_L(x, y) - d_R(x - d_L(x, y), y)|` (d_R sampled linearly,
//! capped at [`MAX_DISCREPANCY`], and set to the cap where the match leaves the right view)
//! is averaged over a [`WINDOW`] x [`WINDOW`] window, because errors come in regions that the
//! check marks only in part, and half the magnitude of the disparity's own gradient is added,
//! because depth edges are where a disparity is most often off by a pixel or more. The
//! confidence is `1 / (1 + u)` of that sum `u` (in pixels): 1 where both views agree on a
//! smooth surface, 0.5 for about one pixel of disagreement.
//!
//! Measured on Middlebury Motorcycle (quarter size) with the built-in model: ranking pixels
//! by it gives an AUSE of 0.18x a random ranking's and an AUROC of 0.90 for "error > 2 px",
//! against 0.44x / 0.77 for the gradient alone and 0.72x / 0.62 for the spread of 8 samples
//! (scripts/bench/bench_confidence.sh, docs/uncertainty.md).

use crate::io::{DisparityMap, RgbImage};

/// Discrepancies above this many pixels count as this much: a wrong match is wrong by
/// however much, and one outlier must not swamp its window's mean.
pub const MAX_DISCREPANCY: f32 = 50.0;

/// Side of the averaging window, in pixels.
pub const WINDOW: usize = 5;

/// Weight of the disparity gradient's magnitude (pixels per pixel) in the uncertainty.
pub const GRADIENT_WEIGHT: f32 = 0.5;

/// The image mirrored left to right, in place.
pub fn mirror_image(mut img: RgbImage) -> RgbImage {
    for row in img.data.chunks_exact_mut((img.width * 3).max(1)) {
        // Reversing the row's values reverses its pixels and each pixel's channels; the
        // second pass puts every pixel's channels back in order.
        row.reverse();
        for px in row.chunks_exact_mut(3) {
            px.reverse();
        }
    }
    img
}

/// The map mirrored left to right.
pub fn mirror_map(map: &DisparityMap) -> DisparityMap {
    let (w, h) = map.size();
    let mut data = Vec::with_capacity(map.data.len());
    for row in map.data.chunks_exact(w.max(1)) {
        data.extend(row.iter().rev());
    }
    DisparityMap::new(w, h, data)
}

/// The left-right discrepancy of every left pixel, capped at [`MAX_DISCREPANCY`].
/// `right` is the right view's disparity (a right pixel `x` matches left pixel `x + d`).
pub fn discrepancy(left: &DisparityMap, right: &DisparityMap) -> Vec<f32> {
    let (w, h) = left.size();
    let mut out = vec![MAX_DISCREPANCY; w * h];
    for y in 0..h {
        let (l, r) = (&left.data[y * w..][..w], &right.data[y * w..][..w]);
        for (x, o) in out[y * w..][..w].iter_mut().enumerate() {
            let d = l[x];
            let xr = x as f32 - d;
            if !d.is_finite() || xr < 0.0 || xr > (w - 1) as f32 {
                continue; // no match inside the right view
            }
            let x0 = (xr.floor() as usize).min(w.saturating_sub(2));
            let f = xr - x0 as f32;
            // A whole-pixel match reads one value, so an unknown neighbour cannot spoil it.
            let back = if w == 1 || f == 0.0 {
                r[x0]
            } else {
                r[x0] * (1.0 - f) + r[x0 + 1] * f
            };
            let e = (d - back).abs();
            if e.is_finite() {
                *o = e.min(MAX_DISCREPANCY);
            }
        }
    }
    out
}

/// Magnitude of the gradient (central differences, one-sided at the borders); 0 where a
/// neighbour is not finite.
fn gradient_magnitude(map: &DisparityMap) -> Vec<f32> {
    let (w, h) = map.size();
    let at = |x: usize, y: usize| map.data[y * w + x];
    let diff = |a: f32, b: f32, span: f32| {
        let g = (b - a) / span;
        if g.is_finite() {
            g
        } else {
            0.0
        }
    };
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let gx = match (x.checked_sub(1), (x + 1 < w).then_some(x + 1)) {
                (Some(a), Some(b)) => diff(at(a, y), at(b, y), 2.0),
                (None, Some(b)) => diff(at(x, y), at(b, y), 1.0),
                (Some(a), None) => diff(at(a, y), at(x, y), 1.0),
                (None, None) => 0.0,
            };
            let gy = match (y.checked_sub(1), (y + 1 < h).then_some(y + 1)) {
                (Some(a), Some(b)) => diff(at(x, a), at(x, b), 2.0),
                (None, Some(b)) => diff(at(x, y), at(x, b), 1.0),
                (Some(a), None) => diff(at(x, a), at(x, y), 1.0),
                (None, None) => 0.0,
            };
            out[y * w + x] = gx.hypot(gy);
        }
    }
    out
}

/// Mean of `v` (w x h) over the window around each pixel, clipped at the borders
/// (summed-area table, so the cost does not grow with the window).
fn box_mean(v: &[f32], w: usize, h: usize, window: usize) -> Vec<f32> {
    let r = window / 2;
    let mut sat = vec![0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0f64;
        for x in 0..w {
            row += v[y * w + x] as f64;
            sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + row;
        }
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let s = sat[y1 * (w + 1) + x1] - sat[y0 * (w + 1) + x1] - sat[y1 * (w + 1) + x0]
                + sat[y0 * (w + 1) + x0];
            out[y * w + x] = (s / ((y1 - y0) * (x1 - x0)) as f64) as f32;
        }
    }
    out
}

/// The confidence (0..1) of each pixel of `left` (the left view's disparity) given `right`
/// (the right view's, same size); 0 where the left disparity is not finite (such a pixel
/// counts as a full discrepancy in its neighbours' windows too).
pub fn left_right(left: &DisparityMap, right: &DisparityMap) -> DisparityMap {
    let (w, h) = left.size();
    let e = box_mean(&discrepancy(left, right), w, h, WINDOW);
    let g = gradient_magnitude(left);
    let data = left
        .data
        .iter()
        .zip(e.iter().zip(&g))
        .map(|(d, (e, g))| {
            if d.is_finite() {
                1.0 / (1.0 + e + GRADIENT_WEIGHT * g)
            } else {
                0.0
            }
        })
        .collect();
    DisparityMap::new(w, h, data)
}

/// `map` with the pixels whose confidence is below `min` made unknown (+inf, the
/// convention of PFM ground truth; PNG16 writes it as 0, the point cloud leaves it out).
pub fn drop_below(map: &DisparityMap, confidence: &DisparityMap, min: f32) -> DisparityMap {
    let (w, h) = map.size();
    let data = map
        .data
        .iter()
        .zip(&confidence.data)
        .map(|(&d, &c)| if c >= min { d } else { f32::INFINITY })
        .collect();
    DisparityMap::new(w, h, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(w: usize, h: usize, f: impl Fn(usize, usize) -> f32) -> DisparityMap {
        DisparityMap::new(
            w,
            h,
            (0..h)
                .flat_map(|y| (0..w).map(move |x| (x, y)))
                .map(|(x, y)| f(x, y))
                .collect(),
        )
    }

    #[test]
    fn mirroring_twice_is_the_identity() {
        let img = RgbImage {
            width: 3,
            height: 2,
            data: (0..18).map(|v| v as f32).collect(),
        };
        let m = mirror_image(img.clone());
        assert_eq!(
            m.data,
            [6., 7., 8., 3., 4., 5., 0., 1., 2., 15., 16., 17., 12., 13., 14., 9., 10., 11.]
        );
        assert_eq!(mirror_image(m).data, img.data);
        let d = map(3, 2, |x, y| (x + 10 * y) as f32);
        assert_eq!(mirror_map(&d).data, vec![2., 1., 0., 12., 11., 10.]);
        assert_eq!(mirror_map(&mirror_map(&d)).data, d.data);
    }

    #[test]
    fn consistent_views_of_a_plane_agree_and_a_wrong_match_does_not() {
        // A fronto-parallel plane at disparity 4: the right view's disparity is 4 too.
        let (w, h) = (32, 8);
        let left = map(w, h, |_, _| 4.0);
        let right = map(w, h, |_, _| 4.0);
        let e = discrepancy(&left, &right);
        for y in 0..h {
            for x in 0..w {
                let want = if x < 4 { MAX_DISCREPANCY } else { 0.0 }; // x - 4 < 0: out of view
                assert_eq!(e[y * w + x], want, "({x}, {y})");
            }
        }
        // A slanted plane d = 2 + x / 8: its right view at x_r holds d with x_r = x - d, so
        // d_R(x_r) = (2 + x_r / 8) / (1 - 1/8); the check reads it back linearly.
        let slanted = map(w, h, |x, _| 2.0 + x as f32 / 8.0);
        let right_of = map(w, h, |x, _| (2.0 + x as f32 / 8.0) / (1.0 - 1.0 / 8.0));
        let e = discrepancy(&slanted, &right_of);
        assert!(e[3 * w + 20] < 1e-4, "{}", e[3 * w + 20]);
        // One left pixel off by 3: it disagrees by 3 px.
        let mut wrong = left.clone();
        wrong.data[3 * w + 20] = 7.0;
        let e = discrepancy(&wrong, &right);
        assert!((e[3 * w + 20] - 3.0).abs() < 1e-6);
        let c = left_right(&wrong, &right);
        let c_ok = left_right(&left, &right);
        assert_eq!(
            c_ok.data[3 * w + 20],
            1.0,
            "agreement on a flat plane is full confidence"
        );
        // One pixel's 3 px spread over its window (3/25) and its neighbours' gradients.
        assert!(c.data[3 * w + 20] < 0.9, "{}", c.data[3 * w + 20]);
        assert_eq!(
            c.data[3 * w + 28],
            1.0,
            "outside the window nothing changes"
        );
        // A 5 x 5 region off by 3 px: its centre's window is all wrong, u = 3.
        for y in 1..=5 {
            for x in 18..=22 {
                wrong.data[y * w + x] = 7.0;
            }
        }
        let c = left_right(&wrong, &right);
        assert!(
            (c.data[3 * w + 20] - 0.25).abs() < 1e-6,
            "{}",
            c.data[3 * w + 20]
        );
        assert!(
            c_ok.data[3 * w + 1] < 0.1,
            "a match out of the right view is not trusted"
        );
    }

    #[test]
    fn non_finite_disparities_get_no_confidence_and_no_nan() {
        let (w, h) = (16, 4);
        let mut left = map(w, h, |_, _| 2.0);
        left.data[w + 8] = f32::NAN;
        let mut right = map(w, h, |_, _| 2.0);
        right.data[2 * w + 4] = f32::INFINITY;
        let c = left_right(&left, &right);
        assert_eq!(c.data[w + 8], 0.0);
        assert!(c.data.iter().all(|v| (0.0..=1.0).contains(v)));
        // A not-finite right value reads as the cap, never as NaN.
        assert!(discrepancy(&left, &right).iter().all(|e| e.is_finite()));
    }

    #[test]
    fn box_mean_matches_a_direct_sum_over_random_sizes() {
        let mut seed = 7u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as f32 / (1u64 << 31) as f32
        };
        for (w, h, win) in [(1, 1, 5), (7, 3, 5), (13, 9, 3), (4, 11, 7), (20, 2, 5)] {
            let v: Vec<f32> = (0..w * h).map(|_| next()).collect();
            let got = box_mean(&v, w, h, win);
            let r = win / 2;
            for y in 0..h {
                for x in 0..w {
                    let (mut s, mut n) = (0f64, 0usize);
                    for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                        for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                            s += v[yy * w + xx] as f64;
                            n += 1;
                        }
                    }
                    let want = (s / n as f64) as f32;
                    assert!(
                        (got[y * w + x] - want).abs() < 1e-5,
                        "{w}x{h} w{win} ({x},{y})"
                    );
                }
            }
        }
    }

    #[test]
    fn dropping_below_a_confidence_makes_pixels_unknown() {
        let d = map(3, 1, |x, _| x as f32);
        let c = DisparityMap::new(3, 1, vec![0.2, 0.5, 0.9]);
        let out = drop_below(&d, &c, 0.5);
        assert_eq!(out.data[0], f32::INFINITY);
        assert_eq!(&out.data[1..], &[1.0, 2.0]);
    }
}
