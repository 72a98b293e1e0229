//! Pictures of an evaluation: the KITTI devkit's disparity error image, a colour
//! map of the prediction, and the small copies a report shows.
//!
//! The error image follows the devkit's `errorImage(D_noc, D_occ, log_colors=true)`
//! (devkit_scene_flow io_disp.h): each interior pixel with ground truth gets the
//! colour of its normalised error min(|e| / 3, 20 |e| / |gt|) (1.0 is exactly the
//! 3 px / 5 % rule) on a ten-step log scale from blue (< 1/16) to red (>= 16), at
//! half brightness where the pixel is occluded (outside the non-occluded ground
//! truth), painted over its 3x3 neighbourhood. Pixels without ground truth stay
//! black. Pixels without a valid prediction (possible only in protocols that do
//! not fill them) are grey.

use crate::io::{atomic::write_atomic, DisparityMap};
use crate::io::{colormap, ColorRange};
use anyhow::{Context, Result};
use image::ImageEncoder;
use std::path::Path;

/// The devkit's log colour scale: [lower, upper) of the normalised error, then RGB.
const LOG_COLORS: [(f32, f32, [u8; 3]); 10] = [
    (0.0, 0.0625, [49, 54, 149]),
    (0.0625, 0.125, [69, 117, 180]),
    (0.125, 0.25, [116, 173, 209]),
    (0.25, 0.5, [171, 217, 233]),
    (0.5, 1.0, [224, 243, 248]),
    (1.0, 2.0, [254, 224, 144]),
    (2.0, 4.0, [253, 174, 97]),
    (4.0, 8.0, [244, 109, 67]),
    (8.0, 16.0, [215, 48, 39]),
    (16.0, 1e9, [165, 0, 38]),
];

/// The colour of a pixel whose prediction is not valid.
const NO_PREDICTION: [u8; 3] = [128, 128, 128];

/// An RGB picture, row-major.
#[derive(Clone, Debug)]
pub struct Rgb {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

fn log_color(err: f32, gt: f32) -> [u8; 3] {
    // f32 like the devkit (its 3.0 and 20.0 are doubles, the result stored as float).
    let n_err = ((err as f64 / 3.0).min(20.0 * err as f64 / gt.abs() as f64)) as f32;
    // Like the devkit, a value in no bin (NaN) keeps the default, black.
    LOG_COLORS
        .iter()
        .rev()
        .find(|(lo, hi, _)| n_err >= *lo && n_err < *hi)
        .map_or([0, 0, 0], |c| c.2)
}

/// The error image of `pred` (valid where `valid`) against `gt` (all pixels with
/// ground truth) and `noc` (the non-occluded ground truth, if the dataset has one).
///
/// The devkit paints each centre's 3x3 block in scan order, so a pixel shows the last
/// centre (in scan order) within one pixel of it that has ground truth: this reads
/// that centre directly, row by row in parallel, instead of painting nine times.
pub fn error_image(
    gt: &DisparityMap,
    noc: Option<&DisparityMap>,
    pred: &DisparityMap,
    valid: &[bool],
) -> Rgb {
    use rayon::prelude::*;
    let (w, h) = gt.size();
    let mut data = vec![0u8; w * h * 3];
    let centre_colour = |u: usize, v: usize| -> Option<[u8; 3]> {
        if u == 0 || v == 0 || u + 1 >= w || v + 1 >= h {
            return None; // the devkit's loops skip the border as centres
        }
        let i = v * w + u;
        let g = gt.data[i];
        if !g.is_finite() {
            return None;
        }
        let c = if valid[i] {
            log_color((pred.data[i] - g).abs(), g)
        } else {
            NO_PREDICTION
        };
        Some(if noc.is_some_and(|n| !n.data[i].is_finite()) {
            c.map(|x| (x as f32 * 0.5) as u8)
        } else {
            c
        })
    };
    data.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
        for u in 0..w {
            // Later centres first: rows below, then this row, then above; right to left.
            let found = (0..3).find_map(|dv| {
                let cv = (v + 1).checked_sub(dv)?;
                (0..3).find_map(|du| centre_colour((u + 1).checked_sub(du)?, cv))
            });
            if let Some(c) = found {
                row[u * 3..u * 3 + 3].copy_from_slice(&c);
            }
        }
    });
    Rgb {
        width: w,
        height: h,
        data,
    }
}

/// The Turbo colour map sampled at 4096 points: a picture needs no more, and a
/// lookup is much cheaper per pixel than evaluating the polynomial.
fn turbo_table() -> &'static [[u8; 3]; 4096] {
    static TABLE: std::sync::OnceLock<[[u8; 3]; 4096]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = [[0u8; 3]; 4096];
        for (i, e) in t.iter_mut().enumerate() {
            let c = colorous::TURBO.eval_continuous(i as f64 / 4095.0);
            *e = [c.r, c.g, c.b];
        }
        t
    })
}

/// The prediction in the Turbo colour map over the ground truth's robust range
/// (2nd-98th percentile), so its colours read like the ground truth's would;
/// invalid pixels black.
pub fn prediction_image(pred: &DisparityMap, valid: &[bool], gt: &DisparityMap) -> Rgb {
    use rayon::prelude::*;
    let (lo, hi) = colormap::resolve_range(gt, ColorRange::default());
    let table = turbo_table();
    let mut data = vec![0u8; pred.data.len() * 3];
    data.par_chunks_mut(3)
        .zip(pred.data.par_iter().zip(valid.par_iter()))
        .for_each(|(px, (&d, &ok))| {
            if ok && d.is_finite() {
                let t = ((d - lo) / (hi - lo)).clamp(0.0, 1.0);
                px.copy_from_slice(&table[(t * 4095.0).round() as usize]);
            }
        });
    Rgb {
        width: pred.width,
        height: pred.height,
        data,
    }
}

/// A copy at most `max_width` wide (area averaging), for thumbnails.
pub fn shrink(img: &Rgb, max_width: usize) -> Rgb {
    if img.width <= max_width || img.width == 0 {
        return img.clone();
    }
    let nw = max_width;
    let nh = ((img.height * nw) as f64 / img.width as f64)
        .round()
        .max(1.0) as usize;
    let mut data = Vec::with_capacity(nw * nh * 3);
    for y in 0..nh {
        let (y0, y1) = (
            y * img.height / nh,
            ((y + 1) * img.height / nh).max(y * img.height / nh + 1),
        );
        for x in 0..nw {
            let (x0, x1) = (
                x * img.width / nw,
                ((x + 1) * img.width / nw).max(x * img.width / nw + 1),
            );
            let mut sum = [0u32; 3];
            for yy in y0..y1 {
                for xx in x0..x1 {
                    let j = (yy * img.width + xx) * 3;
                    for c in 0..3 {
                        sum[c] += img.data[j + c] as u32;
                    }
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as u32;
            data.extend(sum.iter().map(|s| ((s + n / 2) / n) as u8));
        }
    }
    Rgb {
        width: nw,
        height: nh,
        data,
    }
}

/// Writes `img` as an 8-bit RGB PNG (atomically), with fast compression: these
/// pictures are for looking at, and encoding dominates the time of `--error-maps`.
pub fn write_png(path: &Path, img: &Rgb) -> Result<()> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    write_atomic(path, |w| {
        PngEncoder::new_with_quality(w, CompressionType::Fast, FilterType::Adaptive).write_image(
            &img.data,
            img.width as u32,
            img.height as u32,
            image::ExtendedColorType::Rgb8,
        )?;
        Ok(())
    })
}

/// Reads any image the tool reads as RGB.
pub fn read_png(path: &Path) -> Result<Rgb> {
    let img = crate::io::image_file::decode_image(path)
        .with_context(|| format!("{}: cannot read picture", path.display()))?
        .to_rgb8();
    Ok(Rgb {
        width: img.width() as usize,
        height: img.height() as usize,
        data: img.into_raw(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_scale_bins_follow_the_devkit() {
        // n_err = min(e/3, 20 e/|gt|): with gt = 40 (5 % = 2 px) the 3 px term decides.
        assert_eq!(log_color(0.0, 40.0), [49, 54, 149]);
        assert_eq!(log_color(2.99, 40.0), [224, 243, 248]);
        assert_eq!(log_color(3.0, 40.0), [254, 224, 144]); // exactly the rule: bin [1, 2)
        assert_eq!(log_color(48.0, 40.0), [165, 0, 38]);
        // With gt = 100 (5 % = 5 px) 3 px is not yet an outlier: n = 3/5.
        assert_eq!(log_color(3.0, 100.0), [224, 243, 248]);
        // With gt = 10 the 5 % term decides: e = 1 -> n = min(0.33, 2) = 0.33.
        assert_eq!(log_color(1.0, 10.0), [171, 217, 233]);
        assert_eq!(log_color(f32::NAN, 10.0), [0, 0, 0]);
    }

    #[test]
    fn occluded_pixels_are_dimmed_and_missing_ground_truth_is_black() {
        let gt = DisparityMap::new(5, 3, vec![10.0; 15]);
        let mut noc = gt.clone();
        noc.data[2 * 5 + 3] = f32::INFINITY; // bottom row: never a centre, painted by row 1
        noc.data[5 + 3] = f32::INFINITY; // (3, 1) occluded
        let pred = DisparityMap::new(5, 3, vec![10.0; 15]);
        let img = error_image(&gt, Some(&noc), &pred, &[true; 15]);
        let px = |x: usize, y: usize| &img.data[(y * 5 + x) * 3..(y * 5 + x) * 3 + 3];
        // Centres (1,1), (2,1), (3,1) each paint a 3x3 block; the last one wins.
        assert_eq!(px(1, 1), [49, 54, 149]);
        assert_eq!(px(3, 1), [24, 27, 74]);
        assert_eq!(px(4, 0), [24, 27, 74]);
        let mut sparse = gt.clone();
        sparse.data.iter_mut().for_each(|g| *g = f32::INFINITY);
        let img = error_image(&sparse, None, &pred, &[true; 15]);
        assert!(img.data.iter().all(|&b| b == 0));
    }

    /// The devkit's loop as written: paint every centre's 3x3 block in scan order.
    fn painted(
        gt: &DisparityMap,
        noc: Option<&DisparityMap>,
        pred: &DisparityMap,
        valid: &[bool],
    ) -> Vec<u8> {
        let (w, h) = gt.size();
        let mut data = vec![0u8; w * h * 3];
        for v in 1..h.saturating_sub(1) {
            for u in 1..w.saturating_sub(1) {
                let i = v * w + u;
                let g = gt.data[i];
                if !g.is_finite() {
                    continue;
                }
                let mut c = if valid[i] {
                    log_color((pred.data[i] - g).abs(), g)
                } else {
                    NO_PREDICTION
                };
                if noc.is_some_and(|n| !n.data[i].is_finite()) {
                    c = c.map(|x| (x as f32 * 0.5) as u8);
                }
                for v2 in v - 1..=v + 1 {
                    for u2 in u - 1..=u + 1 {
                        data[(v2 * w + u2) * 3..(v2 * w + u2) * 3 + 3].copy_from_slice(&c);
                    }
                }
            }
        }
        data
    }

    #[test]
    fn reading_the_last_centre_equals_painting_in_scan_order() {
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        for (w, h) in [(17, 9), (3, 3), (2, 5), (40, 1), (31, 23)] {
            let n = w * h;
            let gt = DisparityMap::new(
                w,
                h,
                (0..n)
                    .map(|_| {
                        if next() < 0.4 {
                            f32::INFINITY
                        } else {
                            5.0 + 50.0 * next()
                        }
                    })
                    .collect(),
            );
            let noc = DisparityMap::new(
                w,
                h,
                gt.data
                    .iter()
                    .map(|&g| if next() < 0.3 { f32::INFINITY } else { g })
                    .collect(),
            );
            let pred = DisparityMap::new(
                w,
                h,
                gt.data
                    .iter()
                    .map(|&g| {
                        if next() < 0.05 {
                            f32::NAN
                        } else {
                            g.min(60.0) + (next() - 0.5) * 20.0
                        }
                    })
                    .collect(),
            );
            let valid: Vec<bool> = (0..n).map(|_| next() > 0.1).collect();
            for noc in [None, Some(&noc)] {
                assert_eq!(
                    error_image(&gt, noc, &pred, &valid).data,
                    painted(&gt, noc, &pred, &valid),
                    "{w}x{h}"
                );
            }
        }
    }

    #[test]
    fn shrink_averages_blocks() {
        let img = Rgb {
            width: 4,
            height: 2,
            data: [[0u8, 0, 0], [255, 255, 255]].repeat(4).concat(),
        };
        let small = shrink(&img, 2);
        assert_eq!((small.width, small.height), (2, 1));
        assert_eq!(small.data, vec![128, 128, 128, 128, 128, 128]);
    }
}
