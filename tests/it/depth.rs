//! Depth maps and point clouds: analytic planes give exact depth, the PLY reads
//! back with a parser written here from the PLY specification (not the writer's
//! code), and the formats refuse to run without a camera.

use crate::common::*;
use std::path::Path;
use stereoflow::io::{read_disparity, ColorRange, DispFormat, DisparityMap, RgbImage};
use stereoflow::outputs::depth::{Camera, CloudOptions};
use stereoflow::outputs::files::{write_outputs, Layer, Made, Scene, Target};

const CAM: Camera = Camera {
    fx: 500.0,
    fy: 480.0,
    cx: 15.5,
    cy: 9.5,
    baseline_m: 0.12,
    doffs: 4.0,
};

fn gray(w: usize, h: usize) -> RgbImage {
    RgbImage {
        width: w,
        height: h,
        data: (0..w * h * 3).map(|i| (i % 251) as f32).collect(),
    }
}

/// Vertices of a binary little-endian PLY with float x, y, z and uchar r, g, b.
fn parse_ply(bytes: &[u8]) -> Vec<([f32; 3], [u8; 3])> {
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .expect("no end_header")
        + 11;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    let lines: Vec<&str> = header.lines().collect();
    assert_eq!(lines[0], "ply");
    assert_eq!(lines[1], "format binary_little_endian 1.0");
    let n: usize = lines
        .iter()
        .find_map(|l| l.strip_prefix("element vertex "))
        .unwrap()
        .parse()
        .unwrap();
    let props: Vec<&str> = lines
        .iter()
        .filter_map(|l| l.strip_prefix("property "))
        .collect();
    assert_eq!(
        props,
        [
            "float x",
            "float y",
            "float z",
            "uchar red",
            "uchar green",
            "uchar blue"
        ]
    );
    let body = &bytes[end..];
    assert_eq!(body.len(), n * 15, "15 bytes per vertex, nothing after");
    body.chunks(15)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes(c[i * 4..i * 4 + 4].try_into().unwrap());
            ([f(0), f(1), f(2)], [c[12], c[13], c[14]])
        })
        .collect()
}

/// Points of a PLY file: position in metres and colour.
type Points = Vec<([f32; 3], [u8; 3])>;

fn write_all(dir: &Path, map: &DisparityMap, cloud: CloudOptions) -> (DisparityMap, Points) {
    let left = gray(map.width, map.height);
    let scene = Scene {
        camera: &CAM,
        left: &left,
        cloud: &cloud,
    };
    let target = |format, name: &str| Target {
        format,
        path: dir.join(name),
        layer: Layer::Disparity,
    };
    let targets = [
        target(DispFormat::DepthPfm, "d.depth.pfm"),
        target(DispFormat::Ply, "d.ply"),
        target(DispFormat::DepthNpy, "d.depth.npy"),
    ];
    let made = Made {
        disparity: map,
        std: None,
        confidence: None,
        model_s: 0.0,
    };
    write_outputs(&targets, &made, ColorRange::default(), Some(&scene)).unwrap();
    let depth = read_disparity(&dir.join("d.depth.pfm")).unwrap();
    assert_eq!(
        read_disparity(&dir.join("d.depth.npy")).unwrap().data,
        depth.data,
        "npy and pfm agree"
    );
    (depth, parse_ply(&std::fs::read(dir.join("d.ply")).unwrap()))
}

#[test]
fn fronto_parallel_plane_has_exact_depth() {
    let d = tempfile::tempdir().unwrap();
    // d + doffs = 26: z = 500 * 0.12 / 26.
    let map = map_from_fn(32, 20, |_, _| 22.0);
    let (depth, points) = write_all(d.path(), &map, CloudOptions::default());
    let z = (500.0f64 * 0.12 / 26.0) as f32;
    assert!(depth.data.iter().all(|&v| v == z), "every depth {z}");
    assert_eq!(points.len(), 32 * 20);
    let left = gray(32, 20);
    for (i, (p, rgb)) in points.iter().enumerate() {
        let (u, v) = ((i % 32) as f64, (i / 32) as f64);
        assert_eq!(p[2], z);
        assert!((p[0] as f64 - (u - 15.5) * z as f64 / 500.0).abs() < 1e-6);
        assert!((p[1] as f64 - (v - 9.5) * z as f64 / 480.0).abs() < 1e-6);
        assert_eq!(rgb[0] as f32, left.data[i * 3], "coloured by the left view");
    }
}

#[test]
fn slanted_plane_points_lie_on_the_plane() {
    // Plane n . P = c with n = (0.3, -0.2, 1), c = 3: its disparity is affine in (u, v).
    let (n, c) = ([0.3f64, -0.2, 1.0], 3.0f64);
    let disp = |u: usize, v: usize| {
        let ray = [
            (u as f64 - CAM.cx) / CAM.fx,
            (v as f64 - CAM.cy) / CAM.fy,
            1.0,
        ];
        let z = c / (n[0] * ray[0] + n[1] * ray[1] + n[2]);
        (CAM.fx * CAM.baseline_m / z - CAM.doffs) as f32
    };
    let map = map_from_fn(32, 20, disp);
    let d = tempfile::tempdir().unwrap();
    let (depth, points) = write_all(d.path(), &map, CloudOptions::default());
    assert_eq!(
        points.len(),
        32 * 20,
        "a smooth slant loses no point to the flying-pixel filter"
    );
    for (i, (p, _)) in points.iter().enumerate() {
        let on_plane = n[0] * p[0] as f64 + n[1] * p[1] as f64 + n[2] * p[2] as f64;
        assert!((on_plane - c).abs() < 1e-5, "point {i}: n.P = {on_plane}");
        assert_eq!(p[2], depth.data[i]);
    }
}

#[test]
fn invalid_far_and_flying_points_are_left_out() {
    // Left half at d = 40 (near), right half at d = 6 (far); one pixel at -4 - doffs (infinite).
    let mut map = map_from_fn(10, 3, |x, _| if x < 5 { 40.0 } else { 6.0 });
    map.set(0, 0, -8.0);
    let d = tempfile::tempdir().unwrap();
    let (depth, points) = write_all(
        d.path(),
        &map,
        CloudOptions {
            z_far: None,
            flying_px: 1.0,
        },
    );
    assert_eq!(
        depth.get(0, 0),
        f32::INFINITY,
        "d + doffs <= 0 is at infinity"
    );
    // Dropped: (0,0) itself, its neighbours (1,0) and (0,1), and columns 4 and 5 (the edge).
    assert_eq!(points.len(), 30 - 1 - 2 - 6);
    let (_, all) = write_all(
        d.path(),
        &map,
        CloudOptions {
            z_far: None,
            flying_px: 0.0,
        },
    );
    assert_eq!(all.len(), 29, "filter off: every finite point");
    let far = 500.0 * 0.12 / 10.0; // d = 6: z = 6 m
    let (_, near) = write_all(
        d.path(),
        &map,
        CloudOptions {
            z_far: Some(far as f32 - 0.01),
            flying_px: 0.0,
        },
    );
    assert_eq!(near.len(), 14, "--z-far drops the far half");
}

#[test]
fn depth_formats_need_a_camera() {
    let d = tempfile::tempdir().unwrap();
    let (l, r, out) = (
        d.path().join("l.png"),
        d.path().join("r.png"),
        d.path().join("out"),
    );
    write_rgb(&l, 32, 32);
    write_rgb(&r, 32, 32);
    let (ls, rs, os) = (
        l.to_str().unwrap(),
        r.to_str().unwrap(),
        out.to_str().unwrap(),
    );
    let o = stereoflow(&["infer", ls, rs, "-o", os, "--format", "pfm,ply"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("l.png") && err.contains("--calib"),
        "{err}"
    );
    assert!(!out.exists(), "nothing written");
    let calib = d.path().join("calib.txt");
    std::fs::write(&calib, "cam0=[500 0 16; 0 500 16; 0 0 1]\nbaseline=-120\n").unwrap();
    let o = stereoflow(&[
        "infer",
        ls,
        rs,
        "-o",
        os,
        "--format",
        "depth-pfm",
        "--calib",
        calib.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("calib.txt") && err.contains("baseline"),
        "{err}"
    );
    assert!(!out.exists(), "refused before the model ran");
    std::fs::write(&calib, "500 0 16 0 500 16 0 0 1\n0.12\n").unwrap();
    let o = stereoflow(&[
        "--quiet",
        "infer",
        ls,
        rs,
        "-o",
        os,
        "--format",
        "pfm,depth-exr,ply",
        "--calib",
        calib.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let disp = read_disparity(&out.join("l.pfm")).unwrap();
    let depth = read_disparity(&out.join("l.depth.exr")).unwrap();
    for (d, z) in disp.data.iter().zip(&depth.data) {
        let want = if *d > 0.0 {
            500.0 * 0.12 / *d as f64
        } else {
            f64::INFINITY
        };
        assert!(
            *z as f64 == want || ((*z as f64 - want) / want).abs() < 1e-6,
            "depth {z} for disparity {d}"
        );
    }
    assert!(!parse_ply(&std::fs::read(out.join("l.ply")).unwrap()).is_empty());
}

#[test]
fn middlebury_datasets_bring_their_calibration() {
    let d = tempfile::tempdir().unwrap();
    let s = d.path().join("MiddEval3/trainingQ/Toy");
    write_rgb(&s.join("im0.png"), 32, 24);
    write_rgb(&s.join("im1.png"), 32, 24);
    std::fs::write(s.join("calib.txt"), "cam0=[400 0 16; 0 400 12; 0 0 1]\ncam1=[400 0 18; 0 400 12; 0 0 1]\ndoffs=2\nbaseline=100\nndisp=16\n").unwrap();
    let out = d.path().join("out");
    let root = d.path().join("MiddEval3");
    let o = stereoflow(&[
        "--quiet",
        "infer",
        "--dataset",
        "middlebury",
        "--root",
        root.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--format",
        "pfm,depth-pfm",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let disp = read_disparity(&out.join("trainingQ/Toy/im0.pfm")).unwrap();
    let depth = read_disparity(&out.join("trainingQ/Toy/im0.depth.pfm")).unwrap();
    for (&d, &z) in disp.data.iter().zip(&depth.data) {
        let s = d as f64 + 2.0; // doffs from calib.txt, baseline 100 mm
        if s > 0.0 {
            assert!(
                ((z as f64) - 40.0 / s).abs() < 1e-5 * (40.0 / s),
                "z {z} for d {d}"
            );
        } else {
            assert_eq!(z, f32::INFINITY);
        }
    }
}

#[test]
fn kitti_frames_find_the_calibration_archive() {
    let d = tempfile::tempdir().unwrap();
    let gt = map_from_fn(6, 3, |_, _| 10.0);
    write_kitti_frame(d.path(), "000000_10.png", &gt);
    write_kitti_frame(d.path(), "000001_10.png", &gt);
    let calib = d.path().join("training/calib_cam_to_cam/000001.txt");
    std::fs::create_dir_all(calib.parent().unwrap()).unwrap();
    std::fs::write(
        &calib,
        "P_rect_02: 700 0 3 35 0 700 1.5 0 0 0 1 0\nP_rect_03: 700 0 3 -350 0 700 1.5 0 0 0 1 0\n",
    )
    .unwrap();
    let spec = stereoflow::datasets::DatasetSpec {
        root: d.path().to_path_buf(),
        ..Default::default()
    };
    let pairs = stereoflow::datasets::pairs::pairs_from_dataset(
        stereoflow::datasets::DatasetKind::Kitti2015,
        &spec,
    )
    .unwrap();
    assert_eq!(pairs[0].calib, None, "frame 0 has no calibration file");
    assert_eq!(pairs[1].calib.as_deref(), Some(calib.as_path()));
    let cam = Camera::read(&calib).unwrap();
    assert!((cam.baseline_m - 0.55).abs() < 1e-12);
}

/// The plain calibration format takes doffs after the baseline; `info` reads what infer
/// writes (PLY, depth maps) and a Middlebury-named pair without doffs gets a warning.
#[test]
fn plain_calibration_carries_doffs_and_info_reads_every_output() {
    assert_eq!(
        Camera::parse("500 0 15.5 0 480 9.5 0 0 1\n0.12 4\n").unwrap(),
        CAM
    );
    assert_eq!(
        Camera::parse("500 0 15.5 0 480 9.5 0 0 1\n0.12\n")
            .unwrap()
            .doffs,
        0.0
    );
    let d = tempfile::tempdir().unwrap();
    let (l, r) = (d.path().join("im0.png"), d.path().join("im1.png"));
    write_rgb(&l, 64, 48);
    write_rgb(&r, 64, 48);
    let calib = d.path().join("k.txt");
    std::fs::write(&calib, "500 0 31.5 0 500 23.5 0 0 1\n0.1\n").unwrap();
    let out = d.path().join("out");
    let w = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/stereoflow-tiny.weights.safetensors");
    let o = stereoflow(&[
        "infer",
        "--weights",
        w.to_str().unwrap(),
        "--iters",
        "1,1",
        "--steps",
        "1",
        l.to_str().unwrap(),
        r.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--calib",
        calib.to_str().unwrap(),
        "--format",
        "pfm,depth-pfm,ply",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no doffs"),
        "warning expected"
    );
    let info = |p: &Path| {
        String::from_utf8_lossy(&stereoflow(&["info", p.to_str().unwrap()]).stdout).into_owned()
    };
    assert!(info(&out.join("im0.pfm")).contains("disparity map 64x48"));
    let depth = info(&out.join("im0.depth.pfm"));
    assert!(
        depth.contains("depth map 64x48") && depth.contains(" m, mean"),
        "{depth}"
    );
    let ply = info(&out.join("im0.ply"));
    assert!(
        ply.contains("point cloud (PLY") && ply.contains("vertices:") && ply.contains("depth (z)"),
        "{ply}"
    );
}
