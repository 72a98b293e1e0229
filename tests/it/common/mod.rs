//! Helpers shared by the integration tests: tiny synthetic files.

pub mod parity;

use image::{ImageBuffer, Luma, Rgb};
use std::path::Path;
use std::process::{Command, Output};
use stereoflow::io::{pfm, DisparityMap};

/// Runs the built binary with `args`.
pub fn stereoflow(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_stereoflow"))
        .args(args)
        .output()
        .unwrap()
}

/// Runs the built binary and asserts it succeeded (its stderr in the message).
pub fn stereoflow_ok(args: &[&str]) -> Output {
    let out = stereoflow(args);
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

pub fn write_rgb(path: &Path, w: u32, h: u32) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let img: ImageBuffer<Rgb<u8>, _> = ImageBuffer::from_fn(w, h, |x, y| {
        Rgb([(x * 7 % 256) as u8, (y * 5 % 256) as u8, 128])
    });
    img.save(path).unwrap();
}

pub fn write_gray8(path: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> u8) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let img: ImageBuffer<Luma<u8>, _> = ImageBuffer::from_fn(w, h, |x, y| Luma([f(x, y)]));
    img.save(path).unwrap();
}

pub fn write_kitti(path: &Path, map: &DisparityMap) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    stereoflow::io::kitti_png::write_kitti_png(path, map).unwrap();
}

pub fn write_pfm(path: &Path, map: &DisparityMap) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    pfm::write_pfm(path, map).unwrap();
}

pub fn map_from_fn(w: usize, h: usize, f: impl Fn(usize, usize) -> f32) -> DisparityMap {
    let mut data = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            data.push(f(x, y));
        }
    }
    DisparityMap::new(w, h, data)
}

/// Largest |a - b| over two slices, pairwise.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max)
}

pub fn assert_close(a: f64, b: f64, tol: f64, what: &str) {
    assert!(
        (a - b).abs() <= tol,
        "{what}: got {a}, expected {b} (tolerance {tol})"
    );
}

pub fn metric(set: &[(String, f64)], key: &str) -> f64 {
    set.iter()
        .find(|(k, _)| k == key)
        .unwrap_or_else(|| panic!("no metric {key} in {set:?}"))
        .1
}

/// A KITTI training frame `name` under `root`/training in the folders `[left, right,
/// occ, noc]` of an edition: both views at `gt`'s size, `gt` as both ground truths.
pub fn write_kitti_views_and_gt(root: &Path, folders: [&str; 4], name: &str, gt: &DisparityMap) {
    let t = root.join("training");
    let (w, h) = (gt.width as u32, gt.height as u32);
    write_rgb(&t.join(folders[0]).join(name), w, h);
    write_rgb(&t.join(folders[1]).join(name), w, h);
    write_kitti(&t.join(folders[2]).join(name), gt);
    write_kitti(&t.join(folders[3]).join(name), gt);
}

/// One KITTI 2015 training frame `name` (e.g. 000000_10.png) under `root`: both views,
/// `gt` as disp_occ_0 and disp_noc_0, and an all-background obj_map.
pub fn write_kitti_frame(root: &Path, name: &str, gt: &DisparityMap) {
    write_kitti_views_and_gt(
        root,
        ["image_2", "image_3", "disp_occ_0", "disp_noc_0"],
        name,
        gt,
    );
    let obj = root.join("training/obj_map").join(name);
    write_gray8(&obj, gt.width as u32, gt.height as u32, |_, _| 0);
}
