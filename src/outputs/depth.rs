//! From disparity to metric depth and coloured point clouds.
//!
//! A [`Camera`] is the rectified left camera (focal lengths and principal point
//! in pixels) plus the stereo baseline in metres and `doffs`, the x-difference
//! of the two principal points (Middlebury; 0 for KITTI and plain files). Depth
//! is z = fx * B / (d + doffs); where d + doffs <= 0 (or d is not finite) the
//! point is at infinity and depth is +inf. Points use OpenCV's camera frame:
//! x right, y down, z forward, in metres.

use crate::io::{atomic::write_atomic, DisparityMap, RgbImage};
use anyhow::{bail, Context, Result};
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub baseline_m: f64,
    pub doffs: f64,
}

/// Numbers of a whitespace-, comma- or semicolon-separated list, brackets ignored.
fn numbers(s: &str) -> Result<Vec<f64>> {
    s.split(|c: char| c.is_whitespace() || matches!(c, ',' | ';' | '[' | ']'))
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .with_context(|| format!("{t:?} is not a number"))
        })
        .collect()
}

impl Camera {
    /// Reads a calibration file in any of the accepted layouts (see [`Camera::parse`]).
    pub fn read(path: &Path) -> Result<Camera> {
        let text = crate::io::limits::read_text(path, 1 << 20)
            .with_context(|| format!("{}: calibration", path.display()))?;
        Camera::parse(&text).with_context(|| format!("{}: calibration", path.display()))
    }

    /// Middlebury `calib.txt` (cam0/cam1 matrices, doffs, baseline in mm), KITTI
    /// 2015 `calib_cam_to_cam.txt` (P_rect_02 / P_rect_03), KITTI 2012 `calib/*.txt`
    /// (P2 / P3), or a plain file: the 3x3 K row-major on the first line and the
    /// baseline in metres on the second (FoundationStereo's demo format), optionally
    /// followed by doffs in pixels on the same line.
    pub fn parse(text: &str) -> Result<Camera> {
        let entry = |key: &str, sep: char| -> Option<&str> {
            text.lines().find_map(|l| {
                let (k, v) = l.split_once(sep)?;
                (k.trim().eq_ignore_ascii_case(key)).then_some(v.trim())
            })
        };
        let cam = if let Some(cam0) = entry("cam0", '=') {
            let k = numbers(cam0).context("cam0")?;
            if k.len() != 9 {
                bail!("cam0 has {} numbers, expected a 3x3 matrix", k.len());
            }
            let baseline_mm = numbers(entry("baseline", '=').context("no baseline entry")?)
                .context("baseline")?;
            let doffs = match entry("doffs", '=') {
                Some(v) => *numbers(v)
                    .context("doffs")?
                    .first()
                    .context("doffs is empty")?,
                None => 0.0,
            };
            Camera {
                fx: k[0],
                fy: k[4],
                cx: k[2],
                cy: k[5],
                baseline_m: baseline_mm.first().context("baseline is empty")? / 1000.0,
                doffs,
            }
        } else if let Some((l, r)) = entry("P_rect_02", ':')
            .zip(entry("P_rect_03", ':'))
            .or_else(|| entry("P2", ':').zip(entry("P3", ':')))
        {
            let (p2, p3) = (
                numbers(l).context("left projection")?,
                numbers(r).context("right projection")?,
            );
            if p2.len() != 12 || p3.len() != 12 {
                bail!(
                    "projection matrices need 12 numbers (3x4), found {} and {}",
                    p2.len(),
                    p3.len()
                );
            }
            // P = K [I | t]: P[0][3] = fx * tx, so the baseline is the difference over fx.
            Camera {
                fx: p2[0],
                fy: p2[5],
                cx: p2[2],
                cy: p2[6],
                baseline_m: (p2[3] - p3[3]) / p2[0],
                doffs: p3[2] - p2[2],
            }
        } else {
            let mut lines = text
                .lines()
                .map(str::trim)
                .filter(|l| !l.is_empty() && !l.starts_with('#'));
            let k = numbers(lines.next().context("empty file")?).context("line 1 (K)")?;
            let b = numbers(
                lines
                    .next()
                    .context("no second line (baseline in metres)")?,
            )
            .context("line 2 (baseline)")?;
            if k.len() != 9 || !(1..=2).contains(&b.len()) {
                bail!(
                    "not a Middlebury calib.txt (cam0=...), a KITTI calibration (P_rect_02:/P2:) or a plain file \
                     (9 numbers of K on line 1, the baseline in metres and optionally doffs on line 2)"
                );
            }
            Camera {
                fx: k[0],
                fy: k[4],
                cx: k[2],
                cy: k[5],
                baseline_m: b[0],
                doffs: b.get(1).copied().unwrap_or(0.0),
            }
        };
        cam.check()?;
        Ok(cam)
    }

    fn check(&self) -> Result<()> {
        let all = [
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.baseline_m,
            self.doffs,
        ];
        if all.iter().any(|v| !v.is_finite()) {
            bail!("a calibration value is not finite");
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            bail!(
                "focal lengths must be positive (fx {}, fy {})",
                self.fx,
                self.fy
            );
        }
        if self.baseline_m <= 0.0 {
            bail!(
                "the baseline must be positive ({} m): is the right camera to the right?",
                self.baseline_m
            );
        }
        Ok(())
    }

    /// Depth in metres of a disparity in pixels; +inf where d + doffs <= 0 or d is not finite.
    pub fn depth(&self, d: f32) -> f32 {
        let s = d as f64 + self.doffs;
        if d.is_finite() && s > 0.0 {
            (self.fx * self.baseline_m / s) as f32
        } else {
            f32::INFINITY
        }
    }
}

/// The depth map of a disparity map.
pub fn depth_map(disp: &DisparityMap, cam: &Camera) -> DisparityMap {
    DisparityMap::new(
        disp.width,
        disp.height,
        disp.data.iter().map(|&d| cam.depth(d)).collect(),
    )
}

/// Which points a cloud keeps.
#[derive(Clone, Copy, Debug)]
pub struct CloudOptions {
    /// Points farther than this (metres) are dropped.
    pub z_far: Option<f32>,
    /// A point is dropped when one of its 4 neighbours' disparity differs from its
    /// own by more than this many pixels: such "flying pixels" lie between a
    /// foreground edge and the background. 0 keeps every point.
    pub flying_px: f32,
}

impl Default for CloudOptions {
    fn default() -> Self {
        CloudOptions {
            z_far: None,
            flying_px: 1.0,
        }
    }
}

/// One coloured point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    pub xyz: [f32; 3],
    pub rgb: [u8; 3],
}

/// The point of every pixel with a finite depth (coloured by the left image),
/// minus those `opts` drops.
pub fn point_cloud(
    disp: &DisparityMap,
    cam: &Camera,
    left: &RgbImage,
    opts: &CloudOptions,
) -> Vec<Point> {
    let (w, h) = disp.size();
    let mut points = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let d = disp.get(u, v);
            let z = cam.depth(d);
            if !z.is_finite() || opts.z_far.is_some_and(|far| z > far) {
                continue;
            }
            if opts.flying_px > 0.0 {
                let neighbours = [
                    (u.wrapping_sub(1), v),
                    (u + 1, v),
                    (u, v.wrapping_sub(1)),
                    (u, v + 1),
                ];
                let jump = neighbours
                    .iter()
                    .filter(|&&(x, y)| x < w && y < h)
                    .any(|&(x, y)| {
                        let n = disp.get(x, y);
                        !n.is_finite() || (n - d).abs() > opts.flying_px
                    });
                if jump {
                    continue;
                }
            }
            let zf = z as f64;
            let x = (u as f64 - cam.cx) * zf / cam.fx;
            let y = (v as f64 - cam.cy) * zf / cam.fy;
            let i = (v * w + u) * 3;
            let px = |c: usize| {
                left.data
                    .get(i + c)
                    .map_or(0, |&x| x.round().clamp(0.0, 255.0) as u8)
            };
            points.push(Point {
                xyz: [x as f32, y as f32, z],
                rgb: [px(0), px(1), px(2)],
            });
        }
    }
    points
}

/// A binary little-endian PLY: float x, y, z and uchar red, green, blue per vertex.
pub fn encode_ply(points: &[Point]) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by stereoflow: metres, OpenCV camera frame (x right, y down, z forward)\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    );
    let mut out = Vec::with_capacity(header.len() + points.len() * 15);
    out.extend_from_slice(header.as_bytes());
    for p in points {
        for c in p.xyz {
            out.extend_from_slice(&c.to_le_bytes());
        }
        out.extend_from_slice(&p.rgb);
    }
    out
}

pub fn write_ply(path: &Path, points: &[Point]) -> Result<()> {
    let bytes = encode_ply(points);
    write_atomic(path, |w| Ok(w.write_all(&bytes)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn middlebury_kitti_and_plain_calibrations() {
        let m = Camera::parse("cam0=[994.978 0 311.193; 0 994.978 254.877; 0 0 1]\ncam1=[994.978 0 342.279; 0 994.978 254.877; 0 0 1]\ndoffs=31.086\nbaseline=193.001\nwidth=741\n").unwrap();
        assert_eq!(
            (m.fx, m.cx, m.cy, m.doffs),
            (994.978, 311.193, 254.877, 31.086)
        );
        assert!((m.baseline_m - 0.193001).abs() < 1e-12);
        let k15 = "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\n\
                   P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03\n";
        let k = Camera::parse(k15).unwrap();
        assert!(
            (k.baseline_m - (44.85728 + 339.5242) / 721.5377).abs() < 1e-9,
            "{}",
            k.baseline_m
        );
        assert_eq!(k.doffs, 0.0);
        let k12 = k15.replace("P_rect_02", "P2").replace("P_rect_03", "P3");
        assert_eq!(Camera::parse(&k12).unwrap(), k);
        let plain = Camera::parse("700 0 320 0 710 240 0 0 1\n0.12\n").unwrap();
        assert_eq!(
            (plain.fx, plain.fy, plain.cx, plain.cy, plain.baseline_m),
            (700.0, 710.0, 320.0, 240.0, 0.12)
        );
        for bad in [
            "",
            "1 2 3\n0.1\n",
            "700 0 320 0 710 240 0 0 1\n-0.1\n",
            "cam0=[0 0 1; 0 1 1; 0 0 1]\nbaseline=10\n",
            "cam0=[1 0 1; 0 1 1; 0 0 1]\n",
        ] {
            assert!(Camera::parse(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn depth_is_focal_times_baseline_over_disparity() {
        let c = Camera {
            fx: 500.0,
            fy: 500.0,
            cx: 2.0,
            cy: 1.0,
            baseline_m: 0.1,
            doffs: 10.0,
        };
        assert_eq!(c.depth(40.0), 1.0); // 500 * 0.1 / (40 + 10)
        assert_eq!(c.depth(-10.0), f32::INFINITY);
        assert_eq!(c.depth(f32::NAN), f32::INFINITY);
    }
}
