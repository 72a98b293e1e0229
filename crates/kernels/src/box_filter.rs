//! Box means over k x k windows (in-bounds pixels only), streamed a band of rows at a time:
//! separable running sums in f64, O(1) per pixel at any k, holding 2r + 2 rows of window sums
//! instead of whole planes. The LK features' planes are full-resolution f64 maps (49 MB each
//! at 2964x2000); made and filtered whole they were 0.2-0.3 GB of each sampler step's peak.

use std::ops::Range;

/// Output rows per band. Each band restarts its running column sums from its own halo rows,
/// so bands run in parallel and the values do not depend on the thread count; the halo's
/// 2r rows are made twice, 9 % more rows for the 7x7 LK window.
pub(crate) const BAND_ROWS: usize = 64;

/// The band `index` of a plane of `h` rows: its output rows.
pub(crate) fn band_rows(index: usize, h: usize) -> Range<usize> {
    let start = index * BAND_ROWS;
    start..(start + BAND_ROWS).min(h)
}

/// Sums of the 2r + 1 wide windows along a row (in-bounds values only), left to right.
fn window_sums(line: &[f64], r: usize, sums: &mut [f64]) {
    let w = line.len();
    let mut acc: f64 = line[..r.min(w)].iter().sum();
    for x in 0..w {
        if x + r < w {
            acc += line[x + r];
        }
        if x > r {
            acc -= line[x - r - 1];
        }
        sums[x] = acc;
    }
}

/// The box means of output rows `rows` of `n` planes of h x w (window radius r).
/// `make_row(y, row)` writes input row y of every plane into `row` (n * w, plane after
/// plane), and is called once per input row the band reads, in order; `emit(y, means)` then
/// receives output row y's means in the same layout, rows in order.
pub(crate) fn box_mean_band(
    (h, w, r, n): (usize, usize, usize, usize),
    rows: Range<usize>,
    mut make_row: impl FnMut(usize, &mut [f64]),
    mut emit: impl FnMut(usize, &[f64]),
) {
    if rows.is_empty() || w == 0 || n == 0 {
        return;
    }
    let len = n * w;
    let slots = 2 * r + 2;
    let mut ring = vec![0.0f64; slots * len];
    let (mut raw, mut col, mut means) = (vec![0.0f64; len], vec![0.0f64; len], vec![0.0f64; len]);
    // Input row y's window sums, kept in its ring slot and added to the column sums.
    let mut add = |y: usize, ring: &mut [f64], col: &mut [f64]| {
        make_row(y, &mut raw);
        let sums = &mut ring[(y % slots) * len..][..len];
        for p in 0..n {
            window_sums(&raw[p * w..][..w], r, &mut sums[p * w..][..w]);
        }
        col.iter_mut().zip(sums.iter()).for_each(|(c, &v)| *c += v);
    };
    // The first input row this band adds; rows before it never enter its sums.
    let first = rows.start.saturating_sub(r);
    for y in first..(rows.start + r).min(h) {
        add(y, &mut ring, &mut col);
    }
    // The in-bounds length of the window centred on i along an axis of length m.
    let count = |i: usize, m: usize| (i + r).min(m - 1) + 1 - i.saturating_sub(r);
    for y in rows {
        if y + r < h {
            add(y + r, &mut ring, &mut col);
        }
        if y > first + r {
            let gone = &ring[((y - r - 1) % slots) * len..][..len];
            col.iter_mut().zip(gone).for_each(|(c, &v)| *c -= v);
        }
        let cy = count(y, h);
        for p in 0..n {
            for x in 0..w {
                means[p * w + x] = col[p * w + x] / (cy * count(x, w)) as f64;
            }
        }
        emit(y, &means);
    }
}

/// Runs `f(rows, out)` in parallel over the bands of an h x w plane `dst`, `out` being the
/// band's rows of it.
pub(crate) fn par_bands<T: Send>(
    dst: &mut [T],
    h: usize,
    w: usize,
    f: impl Fn(Range<usize>, &mut [T]) + Sync,
) {
    use rayon::prelude::*;
    if h == 0 || w == 0 {
        return;
    }
    dst.par_chunks_mut(BAND_ROWS * w)
        .enumerate()
        .for_each(|(band, out)| f(band_rows(band, h), out));
}

/// One h x w plane's box means (radius r) into `dst`, band by band.
pub(crate) fn box_mean_plane(img: &[f64], h: usize, w: usize, r: usize, dst: &mut [f64]) {
    par_bands(dst, h, w, |rows, out| {
        let y0 = rows.start;
        box_mean_band(
            (h, w, r, 1),
            rows,
            |y, row| row.copy_from_slice(&img[y * w..(y + 1) * w]),
            |y, means| out[(y - y0) * w..(y - y0 + 1) * w].copy_from_slice(means),
        );
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Band by band against a direct mean over each window's in-bounds pixels, on planes
    /// taller than a band (seams inside windows) and windows larger than the plane.
    #[test]
    fn banded_means_match_direct_window_means() {
        for (seed, &(h, w, r)) in [
            (BAND_ROWS * 2 + 5, 7, 3),
            (BAND_ROWS + 1, 3, 1),
            (5, 4, 6),
            (1, 1, 2),
            (BAND_ROWS * 3, 2, 0),
        ]
        .iter()
        .enumerate()
        {
            let img: Vec<f64> = crate::testing::values(h * w, 90 + seed as u64)
                .iter()
                .map(|&v| v as f64)
                .collect();
            let mut got = vec![f64::NAN; h * w];
            box_mean_plane(&img, h, w, r, &mut got);
            for y in 0..h {
                for x in 0..w {
                    let (ys, xs) = (
                        y.saturating_sub(r)..(y + r + 1).min(h),
                        x.saturating_sub(r)..(x + r + 1).min(w),
                    );
                    let n = (ys.len() * xs.len()) as f64;
                    let want: f64 = ys
                        .flat_map(|yy| xs.clone().map(move |xx| (yy, xx)))
                        .map(|(yy, xx)| img[yy * w + xx])
                        .sum::<f64>()
                        / n;
                    assert!(
                        (got[y * w + x] - want).abs() <= 1e-12,
                        "{h}x{w} r {r} at ({y}, {x})"
                    );
                }
            }
        }
    }
}
