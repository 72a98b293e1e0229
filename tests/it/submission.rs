//! `infer --submission`: each benchmark's test-split layout, built from a small
//! fake test split and checked for names, formats and values.

use crate::common::*;
use std::path::Path;
use stereoflow::io::{self, kitti_png};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The same pair through a plain run, to compare values with.
fn plain(left: &Path, right: &Path, dir: &Path) -> io::DisparityMap {
    stereoflow_ok(&[
        "--quiet",
        "infer",
        s(left),
        s(right),
        "-o",
        s(dir),
        "--format",
        "pfm",
    ]);
    io::read_disparity(&dir.join(format!(
        "{}.pfm",
        left.file_stem().unwrap().to_string_lossy()
    )))
    .unwrap()
}

#[test]
fn kitti2015_testing_to_disp_0_and_a_zip() {
    let d = tempfile::tempdir().unwrap();
    let t = d.path().join("kitti/testing");
    for f in ["000000_10.png", "000001_10.png"] {
        write_rgb(&t.join("image_2").join(f), 40, 24);
        write_rgb(&t.join("image_3").join(f), 40, 24);
    }
    // The _11 frames of the flow benchmark are not stereo pairs to submit.
    write_rgb(&t.join("image_2/000000_11.png"), 40, 24);
    let out = d.path().join("sub");
    let kitti = d.path().join("kitti");
    let base = [
        "--quiet",
        "infer",
        "--dataset",
        "kitti2015",
        "--root",
        s(&kitti),
        "--split",
        "testing",
        "--submission",
        "kitti2015",
        "-o",
        s(&out),
    ];
    // A shard writes its pairs but no archive (it would look complete); the last run packs.
    let mut shard = base.to_vec();
    shard.extend(["--shard", "0/2"]);
    stereoflow_ok(&shard);
    assert!(out.join("disp_0/000000_10.png").is_file() && !out.join("submission.zip").exists());
    let mut rest = base.to_vec();
    rest.push("--skip-existing");
    stereoflow_ok(&rest);
    let png = out.join("disp_0/000001_10.png");
    let got = io::read_disparity(&png).unwrap();
    let want = plain(
        &t.join("image_2/000001_10.png"),
        &t.join("image_3/000001_10.png"),
        &d.path().join("plain"),
    );
    for (g, w) in got.data.iter().zip(&want.data) {
        // The devkit's writer: max(d * 256, 1) truncated to uint16, read back / 256.
        assert_eq!(
            *g,
            kitti_png::decode_value(kitti_png::encode_value(*w)),
            "KITTI uint16 encoding"
        );
    }
    let mut names: Vec<String> = std::fs::read_dir(out.join("disp_0"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into())
        .collect();
    names.sort();
    assert_eq!(names, ["000000_10.png", "000001_10.png"]);
    let zip =
        zip::ZipArchive::new(std::fs::File::open(out.join("submission.zip")).unwrap()).unwrap();
    let mut entries: Vec<String> = zip.file_names().map(|n| n.unwrap().into_owned()).collect();
    entries.sort();
    assert_eq!(entries, ["disp_0/000000_10.png", "disp_0/000001_10.png"]);
    let mut zip = zip;
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(
        &mut zip.by_name("disp_0/000001_10.png").unwrap(),
        &mut bytes,
    )
    .unwrap();
    assert_eq!(
        bytes,
        std::fs::read(&png).unwrap(),
        "the archive holds the files as written"
    );
}

#[test]
fn middlebury_test_split_with_method_and_time() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("MiddEval3");
    for scene in ["Australia", "Bicycle2"] {
        let sd = root.join("testQ").join(scene);
        write_rgb(&sd.join("im0.png"), 32, 24);
        write_rgb(&sd.join("im1.png"), 32, 24);
        std::fs::write(sd.join("calib.txt"), "ndisp=16\n").unwrap();
    }
    let out = d.path().join("sub");
    let base = [
        "--quiet",
        "infer",
        "--dataset",
        "middlebury",
        "--root",
        s(&root),
        "--split",
        "testQ",
        "--submission",
        "middlebury",
        "-o",
        s(&out),
    ];
    let o = stereoflow(&base);
    assert!(
        !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--method"),
        "a method name is required"
    );
    let mut args = base.to_vec();
    args.extend(["--method", "SFlow"]);
    stereoflow_ok(&args);
    let disp = io::read_disparity(&out.join("testQ/Bicycle2/disp0SFlow.pfm")).unwrap();
    let want = plain(
        &root.join("testQ/Bicycle2/im0.png"),
        &root.join("testQ/Bicycle2/im1.png"),
        &d.path().join("plain"),
    );
    let worst = max_abs_diff(&disp.data, &want.data);
    assert!(
        worst <= 1e-4,
        "submitted disparity differs from a plain run by {worst}"
    );
    let time: f64 = std::fs::read_to_string(out.join("testQ/Australia/timeSFlow.txt"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert!(time > 0.0 && time < 600.0, "time {time}");
    // A bad method name would be part of the file names.
    let mut args = base.to_vec();
    args.extend(["--method", "../x"]);
    assert!(!stereoflow(&args).status.success());
}

#[test]
fn eth3d_two_view_test_layout() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("eth3d");
    for scene in ["lakeside_1l", "sand_box_1l"] {
        write_rgb(
            &root.join("two_view_test").join(scene).join("im0.png"),
            24,
            16,
        );
        write_rgb(
            &root.join("two_view_test").join(scene).join("im1.png"),
            24,
            16,
        );
    }
    let out = d.path().join("sub");
    stereoflow_ok(&[
        "--quiet",
        "infer",
        "--dataset",
        "eth3d",
        "--root",
        s(&root),
        "--split",
        "test",
        "--submission",
        "eth3d",
        "-o",
        s(&out),
    ]);
    let dir = out.join("low_res_two_view");
    assert_eq!(
        io::read_disparity(&dir.join("sand_box_1l.pfm"))
            .unwrap()
            .size(),
        (24, 16)
    );
    let text = std::fs::read_to_string(dir.join("lakeside_1l.txt")).unwrap();
    let secs: f64 = text
        .strip_prefix("runtime ")
        .expect("`runtime <seconds>`")
        .trim()
        .parse()
        .unwrap();
    assert!(secs > 0.0);
    // Evaluating a test split is refused clearly: it has no ground truth.
    let o = stereoflow(&[
        "eval",
        "--dataset",
        "eth3d",
        "--root",
        s(&root),
        "--split",
        "test",
        "--pred-dir",
        s(&out),
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("no ground truth"));
    // A submission takes its own dataset's pairs, and fixes the formats.
    let o = stereoflow(&[
        "infer",
        "--dataset",
        "eth3d",
        "--root",
        s(&root),
        "--split",
        "test",
        "--submission",
        "kitti2015",
        "-o",
        s(&out),
    ]);
    assert!(!o.status.success());
    let o = stereoflow(&[
        "infer",
        "--dataset",
        "eth3d",
        "--root",
        s(&root),
        "--split",
        "test",
        "--submission",
        "eth3d",
        "--format",
        "exr",
        "-o",
        s(&out),
    ]);
    assert!(!o.status.success());
}
