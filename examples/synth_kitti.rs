//! Writes a synthetic KITTI 2015 training folder of N frames at the KITTI
//! size (1242x375) and a matching prediction folder, for benchmarking
//! `stereoflow eval`. Deterministic: frame i always has the same content.
//!
//! cargo run --release --example synth_kitti -- OUT_DIR [N]
//! -> OUT_DIR/kitti/training/{image_2,image_3,disp_occ_0,disp_noc_0,obj_map}/
//!    OUT_DIR/pred/training/image_2/  (KITTI uint16 PNGs, ~5% left empty)

use image::{ImageBuffer, Luma, Rgb};
use rayon::prelude::*;
use std::path::PathBuf;
use stereoflow::io::{kitti_png::write_kitti_png, DisparityMap};

const W: usize = 1242;
const H: usize = 375;

/// A small xorshift generator, so the example needs no extra crate.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = PathBuf::from(args.get(1).expect("usage: synth_kitti OUT_DIR [N]"));
    let n: usize = args
        .get(2)
        .map(|s| s.parse().expect("N must be a number"))
        .unwrap_or(200);
    let t = out.join("kitti/training");
    let pred = out.join("pred/training/image_2");
    for d in ["image_2", "image_3", "disp_occ_0", "disp_noc_0", "obj_map"] {
        std::fs::create_dir_all(t.join(d)).unwrap();
    }
    std::fs::create_dir_all(&pred).unwrap();
    (0..n).into_par_iter().for_each(|i| {
        let mut rng =
            Rng(0x9e37_79b9_7f4a_7c15 ^ (i as u64 + 1).wrapping_mul(0x2545_f491_4f6c_dd1d));
        let name = format!("{i:06}_10.png");
        // Ground truth: a slanted road plane plus one box-shaped "car".
        let (cx, cy) = (200.0 + rng.next() * 800.0, 150.0 + rng.next() * 150.0);
        let mut occ = vec![0f32; W * H];
        let mut noc = vec![0f32; W * H];
        let mut obj = vec![0u8; W * H];
        let mut est = vec![0f32; W * H];
        for y in 0..H {
            for x in 0..W {
                let k = y * W + x;
                let car = (x as f32 - cx).abs() < 90.0 && (y as f32 - cy).abs() < 50.0;
                let d = if car { 60.0 } else { 5.0 + 0.25 * y as f32 };
                // KITTI ground truth is sparse: about 30% of the pixels have none.
                let has_gt = y > 120 && rng.next() > 0.3;
                if has_gt {
                    occ[k] = d;
                    noc[k] = if x > 40 { d } else { 0.0 };
                }
                obj[k] = car as u8;
                est[k] = if rng.next() < 0.05 {
                    f32::INFINITY
                } else {
                    d + (rng.next() - 0.5) * 4.0
                };
            }
        }
        let img: ImageBuffer<Rgb<u8>, _> = ImageBuffer::from_fn(W as u32, H as u32, |x, y| {
            let v = ((x as usize * 31 + y as usize * 17 + i * 7) % 251) as u8;
            Rgb([v, v / 2, 255 - v])
        });
        img.save(t.join("image_2").join(&name)).unwrap();
        img.save(t.join("image_3").join(&name)).unwrap();
        let as_map = |v: &[f32]| {
            DisparityMap::new(
                W,
                H,
                v.iter()
                    .map(|&d| if d > 0.0 { d } else { f32::INFINITY })
                    .collect(),
            )
        };
        write_kitti_png(&t.join("disp_occ_0").join(&name), &as_map(&occ)).unwrap();
        write_kitti_png(&t.join("disp_noc_0").join(&name), &as_map(&noc)).unwrap();
        ImageBuffer::<Luma<u8>, _>::from_raw(W as u32, H as u32, obj)
            .unwrap()
            .save(t.join("obj_map").join(&name))
            .unwrap();
        write_kitti_png(&pred.join(&name), &DisparityMap::new(W, H, est)).unwrap();
    });
    println!("wrote {n} frames under {}", out.display());
}
