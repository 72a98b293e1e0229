//! Writes the image and disparity seeds of fuzz/seeds/ (not a fuzz target):
//! small crops of the shipped Middlebury Motorcycle pair and ground truth,
//! in every layout the readers accept, written by the tool's own writers.
//!
//! Usage: make_seeds REPO_ROOT (run by scripts/tools/fuzz.sh seeds).
use std::path::{Path, PathBuf};
use stereoflow::io::ColorRange;
use stereoflow::io::{read_disparity, read_rgb, write_disparity, DispFormat, DisparityMap};

fn main() {
    let root = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| ".".into()));
    let data = root.join("tests/data/motorcycle");
    let seeds = root.join("fuzz/seeds");
    let dir = |t: &str| {
        let d = seeds.join(t);
        std::fs::create_dir_all(&d).unwrap();
        d
    };

    // Input images: a 32x24 crop of im0 in the layouts the image entry accepts.
    let im = read_rgb(&data.join("im0.png")).unwrap();
    let (cw, ch, x0, y0) = (32u32, 24u32, 300usize, 200usize);
    let px = |x: u32, y: u32, c: usize| im.data[((y0 + y as usize) * im.width + x0 + x as usize) * 3 + c] as u8;
    let rgb = image::RgbImage::from_fn(cw, ch, |x, y| image::Rgb([px(x, y, 0), px(x, y, 1), px(x, y, 2)]));
    let gray = image::GrayImage::from_fn(cw, ch, |x, y| image::Luma([px(x, y, 1)]));
    let rgba = image::RgbaImage::from_fn(cw, ch, |x, y| image::Rgba([px(x, y, 0), px(x, y, 1), px(x, y, 2), 200]));
    let rgb16: image::ImageBuffer<image::Rgb<u16>, Vec<u16>> =
        image::ImageBuffer::from_fn(cw, ch, |x, y| image::Rgb([px(x, y, 0) as u16 * 257, px(x, y, 1) as u16 * 257, px(x, y, 2) as u16 * 257]));
    let img = dir("image");
    rgb.save(img.join("rgb8.png")).unwrap();
    gray.save(img.join("gray8.png")).unwrap();
    rgba.save(img.join("rgba8.png")).unwrap();
    rgb16.save(img.join("rgb16.png")).unwrap();
    rgb.save_with_format(img.join("rgb.jpg"), image::ImageFormat::Jpeg).unwrap();
    gray.save_with_format(img.join("gray.jpg"), image::ImageFormat::Jpeg).unwrap();

    // Disparity maps: a 32x24 crop of the ground truth (with its +inf unknowns).
    let gt = read_disparity(&data.join("disp0GT.pfm")).unwrap();
    let (gx, gy) = (gt.width / 2 - 16, gt.height / 2 - 12);
    let mut crop = Vec::new();
    for y in 0..24 {
        crop.extend_from_slice(&gt.row(gy + y)[gx..gx + 32]);
    }
    // A few unknown pixels for sure, so every format's invalid marker is seeded.
    crop[0] = f32::INFINITY;
    crop[33] = f32::INFINITY;
    let map = DisparityMap::new(32, 24, crop);
    let tiny = DisparityMap::new(3, 2, vec![0.0, 1.5, f32::INFINITY, 64.25, 200.0, 7.0]);
    let write = |t: &str, f: DispFormat, m: &DisparityMap, name: &str| {
        write_disparity(&dir(t).join(name), m, f, ColorRange::default()).unwrap();
    };
    for (t, f, ext) in [("pfm", DispFormat::Pfm, "pfm"), ("exr", DispFormat::Exr, "exr"), ("npy", DispFormat::Npy, "npy"), ("kitti_png", DispFormat::Png16, "png")] {
        write(t, f, &map, &format!("motorcycle-crop.{ext}"));
        write(t, f, &tiny, &format!("tiny.{ext}"));
    }
    report(&seeds);
}

fn report(seeds: &Path) {
    for e in std::fs::read_dir(seeds).unwrap().flatten() {
        let n = std::fs::read_dir(e.path()).map(|d| d.count()).unwrap_or(0);
        println!("{}: {n} file(s)", e.path().display());
    }
}
