//! Round-trips and edge cases of every image and disparity format.

use crate::common::*;
use stereoflow::io::{self, kitti_png, npy, pfm, ColorRange, DispFormat, DisparityMap};

fn sample_map() -> DisparityMap {
    map_from_fn(7, 5, |x, y| {
        if (x, y) == (3, 2) {
            f32::INFINITY
        } else {
            x as f32 * 1.25 + y as f32 * 10.0 + 0.001
        }
    })
}

#[test]
fn pfm_roundtrip_and_row_order() {
    let dir = tempfile::tempdir().unwrap();
    let m = sample_map();
    let p = dir.path().join("a.pfm");
    pfm::write_pfm(&p, &m).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    assert!(bytes.starts_with(b"Pf\n7 5\n-1\n"));
    // First stored row is the bottom row (y = 4), little-endian.
    let first = f32::from_le_bytes(bytes[10..14].try_into().unwrap());
    assert_eq!(first, m.get(0, 4));
    assert_eq!(pfm::read_pfm(&p).unwrap(), m);
}

#[test]
fn pfm_big_endian_comments_and_three_channels() {
    // Big-endian (positive scale), a comment line, odd spacing.
    let mut b = b"Pf\n# made by hand\n2   2\n1.0\n".to_vec();
    for v in [1.0f32, 2.0, 3.0, 4.0] {
        b.extend_from_slice(&v.to_be_bytes());
    }
    let m = pfm::parse_pfm(&b).unwrap();
    // Stored bottom row first: [1, 2] is y = 1.
    assert_eq!(m.data, vec![3.0, 4.0, 1.0, 2.0]);
    // PF keeps the first channel.
    let mut c = b"PF\n1 1\n-1\n".to_vec();
    for v in [7.0f32, 8.0, 9.0] {
        c.extend_from_slice(&v.to_le_bytes());
    }
    assert_eq!(pfm::parse_pfm(&c).unwrap().data, vec![7.0]);
}

#[test]
fn pfm_truncated_and_bad_headers_are_errors() {
    let mut b = b"Pf\n3 3\n-1\n".to_vec();
    b.extend_from_slice(&[0u8; 20]);
    let e = pfm::parse_pfm(&b).unwrap_err().to_string();
    assert!(e.contains("truncated"), "{e}");
    assert!(pfm::parse_pfm(b"P6\n3 3\n255\n").is_err());
    assert!(pfm::parse_pfm(b"Pf\n3").is_err());
    assert!(pfm::parse_pfm(b"Pf\n3 3\n0\n").is_err());
}

#[test]
fn kitti_png_truncates_like_the_devkit() {
    // 1.999 * 256 = 511.744 -> 511 (truncation; rounding would give 512).
    assert_eq!(kitti_png::encode_value(1.999), 511);
    // A valid zero disparity is stored as 1, never as the invalid 0.
    assert_eq!(kitti_png::encode_value(0.0), 1);
    assert_eq!(kitti_png::encode_value(0.001), 1);
    assert_eq!(kitti_png::encode_value(-0.5), 0);
    assert_eq!(kitti_png::encode_value(f32::NAN), 0);
    assert_eq!(kitti_png::encode_value(f32::INFINITY), 0);
    assert_eq!(kitti_png::encode_value(1000.0), 65535);
    assert_eq!(kitti_png::decode_value(0), f32::INFINITY);
    assert_eq!(kitti_png::decode_value(512), 2.0);

    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.png");
    let m = map_from_fn(4, 3, |x, y| match (x, y) {
        (0, 0) => f32::INFINITY,
        (1, 0) => -1.0,
        _ => x as f32 * 10.5 + y as f32 * 0.25,
    });
    kitti_png::write_kitti_png(&p, &m).unwrap();
    let back = kitti_png::read_kitti_png(&p).unwrap();
    assert_eq!(back.size(), (4, 3));
    assert_eq!(back.get(0, 0), f32::INFINITY);
    assert_eq!(back.get(1, 0), f32::INFINITY);
    // 10.5 and 0.25 are multiples of 1/256: exact.
    assert_eq!(back.get(1, 2), 10.5 + 0.5);
    assert_eq!(back.get(0, 1), 0.25);
    // An 8-bit PNG is not a KITTI disparity.
    let g8 = dir.path().join("g8.png");
    write_gray8(&g8, 2, 2, |_, _| 9);
    assert!(kitti_png::read_kitti_png(&g8)
        .unwrap_err()
        .to_string()
        .contains("16-bit"));
}

#[test]
fn exr_roundtrip() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.exr");
    let m = sample_map();
    io::exr_file::write_exr(&p, &m).unwrap();
    assert_eq!(io::exr_file::read_exr(&p).unwrap(), m);
}

#[test]
fn npy_roundtrip_and_variants() {
    let m = sample_map();
    let bytes = npy::encode_npy(&m);
    assert_eq!(&bytes[..6], b"\x93NUMPY");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    assert_eq!(
        (10 + header_len) % 64,
        0,
        "data must start on a 64-byte boundary"
    );
    assert_eq!(npy::parse_npy(&bytes).unwrap(), m);
    // Big-endian f8 in Fortran order, shape (2, 3).
    let header = "{'descr': '>f8', 'fortran_order': True, 'shape': (2, 3), }";
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend_from_slice(&(header.len() as u16 + 1).to_le_bytes());
    b.extend_from_slice(header.as_bytes());
    b.push(b'\n');
    // Column-major values of [[1,2,3],[4,5,6]].
    for v in [1.0f64, 4.0, 2.0, 5.0, 3.0, 6.0] {
        b.extend_from_slice(&v.to_be_bytes());
    }
    let f = npy::parse_npy(&b).unwrap();
    assert_eq!((f.width, f.height), (3, 2));
    assert_eq!(f.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    // int arrays, truncated data and hostile shapes are refused (headers built by hand,
    // byte for byte, so each case fails for its own reason).
    let with_header = |dict: &str, data: &[u8]| -> Vec<u8> {
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend_from_slice(&(dict.len() as u16 + 1).to_le_bytes());
        b.extend_from_slice(dict.as_bytes());
        b.push(b'\n');
        b.extend_from_slice(data);
        b
    };
    let ints = with_header(
        "{'descr': '<i4', 'fortran_order': False, 'shape': (1, 2), }",
        &[0u8; 8],
    );
    let e = npy::parse_npy(&ints).unwrap_err().to_string();
    assert!(e.contains("not float32"), "{e}");
    assert!(npy::parse_npy(&bytes[..bytes.len() - 3])
        .unwrap_err()
        .to_string()
        .contains("truncated"));
    let huge = with_header(
        "{'descr': '<f4', 'fortran_order': False, 'shape': (18446744073709551615, 7), }",
        &[0u8; 8],
    );
    let e = npy::parse_npy(&huge).unwrap_err().to_string();
    assert!(e.contains("overflow"), "{e}");
}

#[test]
fn every_format_writes_and_reads_back_through_dispatch() {
    let dir = tempfile::tempdir().unwrap();
    // Multiples of 1/256 and no valid zero, so KITTI PNG is lossless too.
    let m = map_from_fn(9, 4, |x, y| (x + y + 1) as f32 * 0.5);
    // A point cloud is no map: depth::write_ply writes it (tests/depth.rs).
    let maps: Vec<DispFormat> = DispFormat::ALL
        .into_iter()
        .filter(|&f| f != DispFormat::Ply)
        .collect();
    assert!(io::write_disparity(
        &dir.path().join("x.ply"),
        &m,
        DispFormat::Ply,
        ColorRange::default()
    )
    .is_err());
    for &f in &maps {
        let p = dir.path().join(format!("out{}", f.suffix()));
        io::write_disparity(&p, &m, f, ColorRange::default()).unwrap();
        if f == DispFormat::Color {
            let img = image::open(&p).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), (9, 4));
            // Lowest and highest values map to turbo's two ends.
            assert_ne!(img.get_pixel(0, 0), img.get_pixel(8, 3));
        } else {
            assert_eq!(io::read_disparity(&p).unwrap(), m, "{}", f.name());
        }
    }
    // Nothing but the outputs is left in the folder (no temporary files).
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), maps.len(), "{names:?}");
}

#[test]
fn color_range_fixed_and_robust() {
    let m = map_from_fn(100, 1, |x, _| if x == 99 { 1e6 } else { x as f32 });
    let (lo, hi) = io::colormap::resolve_range(&m, ColorRange::default());
    assert!(
        lo <= 2.0 && hi < 100.0,
        "a single outlier must not set the range: {lo} {hi}"
    );
    let (lo, hi) = io::colormap::resolve_range(
        &m,
        ColorRange {
            vmin: Some(5.0),
            vmax: Some(6.0),
        },
    );
    assert_eq!((lo, hi), (5.0, 6.0));
}

#[test]
fn failed_write_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.pfm");
    let r = io::atomic::write_atomic(&p, |w| {
        w.write_all(b"partial")?;
        anyhow::bail!("disk full (simulated)")
    });
    assert!(r.is_err());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn images_gray_rgba_16bit_jpeg() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let gray: image::GrayImage =
        image::ImageBuffer::from_fn(3, 2, |x, _| image::Luma([x as u8 * 100]));
    gray.save(d.join("g.png")).unwrap();
    let g = io::read_rgb(&d.join("g.png")).unwrap();
    assert_eq!(
        &g.data[3..6],
        &[100.0, 100.0, 100.0],
        "gray replicated to 3 channels"
    );
    let rgba: image::RgbaImage =
        image::ImageBuffer::from_fn(3, 2, |_, _| image::Rgba([10, 20, 30, 0]));
    rgba.save(d.join("a.png")).unwrap();
    let a = io::read_rgb(&d.join("a.png")).unwrap();
    assert_eq!(&a.data[..3], &[10.0, 20.0, 30.0], "alpha dropped");
    let g16: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
        image::ImageBuffer::from_fn(3, 2, |_, _| image::Luma([257 * 200]));
    g16.save(d.join("g16.png")).unwrap();
    let r = io::read_rgb(&d.join("g16.png")).unwrap();
    assert!(
        (r.data[0] - 200.0).abs() < 1e-3,
        "16-bit scaled to 0..255: {}",
        r.data[0]
    );
    let rgb16: image::ImageBuffer<image::Rgb<u16>, Vec<u16>> =
        image::ImageBuffer::from_fn(3, 2, |_, _| image::Rgb([65535, 0, 257]));
    rgb16.save(d.join("c16.png")).unwrap();
    let c = io::read_rgb(&d.join("c16.png")).unwrap();
    assert!((c.data[0] - 255.0).abs() < 1e-3 && c.data[1] == 0.0 && (c.data[2] - 1.0).abs() < 1e-3);
    let jpg: image::RgbImage =
        image::ImageBuffer::from_fn(16, 8, |_, _| image::Rgb([128, 128, 128]));
    jpg.save(d.join("j.jpg")).unwrap();
    let j = io::read_rgb(&d.join("j.jpg")).unwrap();
    assert_eq!((j.width, j.height), (16, 8));
    assert!((j.data[0] - 128.0).abs() <= 2.0);
    // Pair size check.
    let small: image::RgbImage = image::ImageBuffer::new(2, 2);
    small.save(d.join("s.png")).unwrap();
    let e = io::read_pair(&d.join("a.png"), &d.join("s.png"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("s.png") && e.contains("does not match"), "{e}");
    // Corrupt and missing files name themselves.
    std::fs::write(d.join("bad.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let e = format!("{:#}", io::read_rgb(&d.join("bad.png")).unwrap_err());
    assert!(e.contains("bad.png"), "{e}");
    let e = io::read_rgb(&d.join("nope.png")).unwrap_err().to_string();
    assert!(e.contains("nope.png") && e.contains("not found"), "{e}");
}
