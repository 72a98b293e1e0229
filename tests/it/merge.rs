//! `eval --merge`: the parts of a sharded run merge into exactly the unsharded
//! result (JSON field for field, CSV byte for byte), and parts that do not belong
//! together are refused. Also the error maps and the HTML report of a run.

use crate::common::*;
use serde_json::Value;
use std::path::{Path, PathBuf};
use stereoflow::io::DisparityMap;

/// A small deterministic generator (values in [0, 1)).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32) / (1u64 << 24) as f32
    }
}

/// 11 KITTI 2015 frames, 16x6: sparse ground truth, foreground objects, predictions
/// with errors of all sizes and holes; frame 4 lacks its prediction (skipped).
fn make_kitti(root: &Path, pred: &Path) {
    let mut rng = Lcg(7);
    for f in 0..11 {
        let name = format!("{f:06}_10.png");
        let gt = map_from_fn(16, 6, |_, _| 0.0);
        let gt = DisparityMap::new(
            16,
            6,
            gt.data
                .iter()
                .map(|_| {
                    if rng.next() < 0.2 {
                        f32::INFINITY
                    } else {
                        5.0 + 60.0 * rng.next()
                    }
                })
                .collect(),
        );
        write_kitti_frame(root, &name, &gt);
        let t = root.join("training");
        write_gray8(&t.join("obj_map").join(&name), 16, 6, |x, y| {
            if (x + y + f) % 3 == 0 {
                1
            } else {
                0
            }
        });
        let mut noc = gt.clone();
        noc.data
            .iter_mut()
            .step_by(5)
            .for_each(|v| *v = f32::INFINITY);
        write_kitti(&t.join("disp_noc_0").join(&name), &noc);
        if f == 4 {
            continue;
        }
        let p = DisparityMap::new(
            16,
            6,
            gt.data
                .iter()
                .map(|&g| {
                    let r = rng.next();
                    let base = if g.is_finite() { g } else { 30.0 };
                    if r < 0.1 {
                        f32::INFINITY
                    } else {
                        (base + (rng.next() - 0.5) * 12.0 * r).max(0.0)
                    }
                })
                .collect(),
        );
        write_kitti(&pred.join("training/image_2").join(&name), &p);
    }
}

/// 9 ETH3D scenes, 10x4, with not-estimated pixels, occlusion masks and errors
/// spread so that the quantiles differ per image.
fn make_eth3d(root: &Path, pred: &Path) {
    let mut rng = Lcg(11);
    for s in 0..9 {
        let scene = format!("scene_{s}");
        let img = root.join("two_view_training").join(&scene);
        let gtd = root.join("two_view_training_gt").join(&scene);
        write_rgb(&img.join("im0.png"), 10, 4);
        write_rgb(&img.join("im1.png"), 10, 4);
        let gt = map_from_fn(10, 4, |_, _| 0.0);
        let gt = DisparityMap::new(
            10,
            4,
            gt.data
                .iter()
                .map(|_| {
                    if rng.next() < 0.15 {
                        f32::INFINITY
                    } else {
                        1.0 + 8.0 * rng.next()
                    }
                })
                .collect(),
        );
        write_pfm(&gtd.join("disp0GT.pfm"), &gt);
        write_gray8(&gtd.join("mask0nocc.png"), 10, 4, |x, y| {
            if (x * 3 + y + s) % 4 == 0 {
                128
            } else {
                255
            }
        });
        let p = DisparityMap::new(
            10,
            4,
            gt.data
                .iter()
                .map(|&g| {
                    if rng.next() < 0.1 {
                        f32::NAN
                    } else {
                        (if g.is_finite() { g } else { 4.0 }) + (rng.next() - 0.5) * 4.0
                    }
                })
                .collect(),
        );
        write_pfm(
            &pred.join("two_view_training").join(&scene).join("im0.pfm"),
            &p,
        );
    }
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// Runs the whole evaluation and every split into `n` parts, merges each split,
/// and compares with the whole run.
fn merged_equals_whole(dataset: &str, root: &Path, pred: &Path, out: &Path, extra: &[&str]) {
    let (root, pred) = (root.to_str().unwrap(), pred.to_str().unwrap());
    let whole_json = out.join("whole.json");
    let whole_csv = out.join("whole.csv");
    let base = [
        "--quiet",
        "eval",
        "--dataset",
        dataset,
        "--root",
        root,
        "--pred-dir",
        pred,
    ];
    let mut args: Vec<&str> = base.to_vec();
    args.extend(extra);
    args.extend([
        "--json",
        whole_json.to_str().unwrap(),
        "--csv",
        whole_csv.to_str().unwrap(),
    ]);
    let whole_table = stereoflow_ok(&args).stdout;
    let whole = read_json(&whole_json);
    assert!(whole["count"].as_u64().unwrap() > 3);
    for n in [1usize, 2, 3, 7] {
        let mut parts: Vec<PathBuf> = Vec::new();
        for k in 0..n {
            let part = out.join(format!("part{k}of{n}.json"));
            let shard = format!("{k}/{n}");
            let mut args: Vec<&str> = base.to_vec();
            args.extend(extra);
            args.extend(["--shard", &shard, "--json", part.to_str().unwrap()]);
            stereoflow_ok(&args);
            parts.push(part);
        }
        // Parts in any order.
        parts.reverse();
        let (mj, mc) = (
            out.join(format!("merged{n}.json")),
            out.join(format!("merged{n}.csv")),
        );
        let mut args = vec![
            "--quiet",
            "eval",
            "--json",
            mj.to_str().unwrap(),
            "--csv",
            mc.to_str().unwrap(),
            "--merge",
        ];
        args.extend(parts.iter().map(|p| p.to_str().unwrap()));
        let table = stereoflow_ok(&args).stdout;
        let merged = read_json(&mj);
        for key in whole.as_object().unwrap().keys() {
            assert_eq!(
                merged[key], whole[key],
                "{dataset}, {n} parts: field {key} differs"
            );
        }
        assert_eq!(merged, whole, "{dataset}, {n} parts");
        assert_eq!(
            std::fs::read(&mc).unwrap(),
            std::fs::read(&whole_csv).unwrap(),
            "{dataset}, {n} parts: CSV"
        );
        assert_eq!(table, whole_table, "{dataset}, {n} parts: table");
    }
}

#[test]
fn kitti2015_parts_merge_exactly() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("kitti"), d.path().join("pred"));
    make_kitti(&root, &pred);
    merged_equals_whole("kitti2015", &root, &pred, d.path(), &["--skip-missing"]);
    let whole = read_json(&d.path().join("whole.json"));
    assert_eq!(whole["skipped"].as_array().unwrap().len(), 1);
    // A paper's protocol pools D1 over pixels and EPE per image: both kinds of summary.
    merged_equals_whole(
        "kitti2015",
        &root,
        &pred,
        d.path(),
        &["--skip-missing", "--protocol", "igev"],
    );
}

#[test]
fn eth3d_parts_merge_exactly() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("eth3d"), d.path().join("pred"));
    make_eth3d(&root, &pred);
    merged_equals_whole("eth3d", &root, &pred, d.path(), &[]);
    let whole = read_json(&d.path().join("whole.json"));
    assert!(
        whole["summary"]["noc"]["a90"].as_f64().is_some(),
        "quantiles in the summary"
    );
    assert!(whole["notes"]
        .as_array()
        .unwrap()
        .iter()
        .any(|n| n.as_str().unwrap().contains("no valid prediction")));
}

#[test]
fn parts_that_do_not_belong_together_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let (kroot, kpred) = (d.path().join("kitti"), d.path().join("kpred"));
    let (eroot, epred) = (d.path().join("eth3d"), d.path().join("epred"));
    make_kitti(&kroot, &kpred);
    make_eth3d(&eroot, &epred);
    let part = |name: &str,
                dataset: &str,
                root: &Path,
                pred: &Path,
                shard: &str,
                extra: &[&str]|
     -> String {
        let p = d.path().join(name);
        let mut args = vec![
            "--quiet",
            "eval",
            "--dataset",
            dataset,
            "--root",
            root.to_str().unwrap(),
            "--pred-dir",
            pred.to_str().unwrap(),
        ];
        args.extend([
            "--skip-missing",
            "--shard",
            shard,
            "--json",
            p.to_str().unwrap(),
        ]);
        args.extend(extra);
        stereoflow_ok(&args);
        p.to_str().unwrap().to_string()
    };
    let k0 = part("k0.json", "kitti2015", &kroot, &kpred, "0/2", &[]);
    let k1 = part("k1.json", "kitti2015", &kroot, &kpred, "1/2", &[]);
    let e1 = part("e1.json", "eth3d", &eroot, &epred, "1/2", &[]);
    let k1_igev = part(
        "k1i.json",
        "kitti2015",
        &kroot,
        &kpred,
        "1/2",
        &["--protocol", "igev"],
    );
    let k1_thr = part(
        "k1t.json",
        "kitti2015",
        &kroot,
        &kpred,
        "1/2",
        &["--thresholds", "1,3"],
    );
    let k1_of3 = part("k1of3.json", "kitti2015", &kroot, &kpred, "1/3", &[]);
    let merged = d.path().join("m.json");
    let refuse = |parts: &[&str], expect: &str| {
        let mut args = vec!["eval", "--json", merged.to_str().unwrap(), "--merge"];
        args.extend(parts);
        let out = stereoflow(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(expect),
            "{parts:?}: expected {expect:?}, got {err}"
        );
        assert!(!merged.exists(), "nothing written on refusal");
    };
    refuse(&[&k0, &e1], "different datasets");
    refuse(&[&k0, &k1_igev], "protocol");
    refuse(&[&k0, &k1_thr], "thresholds");
    refuse(&[&k0, &k1_of3], "split differently");
    refuse(&[&k0, &k1, &k1], "overlapping");
    refuse(&[&k0], "1/2 missing");
    let not_json = d.path().join("x.json");
    std::fs::write(&not_json, "{}").unwrap();
    refuse(&[&k0, not_json.to_str().unwrap()], "no \"merge\" data");
    // Crafted parts: one clear error each, never a panic or a huge allocation.
    let text = std::fs::read_to_string(&k0).unwrap();
    let crafted = d.path().join("crafted.json");
    for (from, to) in [
        ("\"bad\": [", "\"bad\": [99999999, "),
        (
            "\"shard\": [\n      0,\n      2\n    ]",
            "\"shard\": [0, 1000000000000000000]",
        ),
    ] {
        assert!(text.contains(from), "{from:?} not in the part");
        std::fs::write(&crafted, text.replacen(from, to, 1)).unwrap();
        let out = stereoflow(&["eval", "--merge", crafted.to_str().unwrap(), &k1]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{to}: {err}");
        assert!(
            err.contains("crafted.json") || err.contains("missing"),
            "{err}"
        );
    }
    let mut doc: Value = serde_json::from_str(&text).unwrap();
    doc["merge"]["images"][0]["regions"]["all"]["counts"]["valid"] = serde_json::json!(1u64 << 60);
    std::fs::write(&crafted, doc.to_string()).unwrap();
    let out = stereoflow(&["eval", "--merge", crafted.to_str().unwrap(), &k1]);
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("inconsistent counts"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The merge never writes over one of its parts.
    let out = stereoflow(&["eval", "--json", &k0, "--merge", &k0, &k1]);
    assert!(
        !out.status.success()
            && String::from_utf8_lossy(&out.stderr).contains("would replace the input")
    );
    // And the parts do merge.
    stereoflow_ok(&[
        "--quiet",
        "eval",
        "--json",
        merged.to_str().unwrap(),
        "--merge",
        &k1,
        &k0,
    ]);
}

#[test]
fn error_maps_and_report() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("kitti"), d.path().join("pred"));
    // Frame 0 exact, frame 1 off by 10 px: the report lists frame 1 first.
    let gt = map_from_fn(8, 5, |x, _| if x >= 6 { f32::INFINITY } else { 40.0 });
    for (f, off) in [(0, 0.0), (1, 10.0)] {
        let name = format!("{f:06}_10.png");
        write_kitti_frame(&root, &name, &gt);
        write_kitti(
            &pred.join("training/image_2").join(&name),
            &map_from_fn(8, 5, |_, _| 40.0 + off),
        );
    }
    let (maps, report) = (d.path().join("maps"), d.path().join("report"));
    let (r, p) = (root.to_str().unwrap(), pred.to_str().unwrap());
    stereoflow_ok(&[
        "--quiet",
        "eval",
        "--dataset",
        "kitti2015",
        "--root",
        r,
        "--pred-dir",
        p,
        "--error-maps",
        maps.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
    ]);
    let px = |path: &Path, x: u32, y: u32| image::open(path).unwrap().to_rgb8().get_pixel(x, y).0;
    let exact = maps.join("training/image_2/000000_10.error.png");
    let off = maps.join("training/image_2/000001_10.error.png");
    // Error 0: the scale's lowest bin; 10 px at 40 px: min(10/3, 20*10/40) = 3.33 -> [2, 4).
    assert_eq!(px(&exact, 3, 2), [49, 54, 149]);
    assert_eq!(px(&off, 3, 2), [253, 174, 97]);
    // Columns 6 and 7 have no ground truth: 7 is not next to a pixel that has (the devkit paints 3x3).
    assert_eq!(px(&off, 7, 2), [0, 0, 0]);
    assert!(maps.join("training/image_2/000001_10.color.png").is_file());
    let html = std::fs::read_to_string(report.join("index.html")).unwrap();
    let (first, second) = (
        html.find("000001_10").unwrap(),
        html.find("000000_10").unwrap(),
    );
    assert!(first < second, "worst first");
    assert!(
        html.contains("KITTI 2015 devkit") && !html.contains("http"),
        "self-contained, with the protocol"
    );
    for kind in ["left", "color", "error"] {
        let thumb = report.join(format!("thumbs/training/image_2/000001_10.{kind}.png"));
        assert!(thumb.is_file(), "{}", thumb.display());
        assert!(html.contains(&format!("thumbs/training/image_2/000001_10.{kind}.png")));
    }
    assert!(
        html.contains("../maps/training/image_2/000001_10.error.png"),
        "links to the full-size map"
    );
}

#[test]
fn forged_and_mixed_parts_are_refused_with_the_part_and_field_named() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("kitti"), d.path().join("pred"));
    make_kitti(&root, &pred);
    let part = |name: &str, root: &Path, shard: &str| -> String {
        let p = d.path().join(name);
        stereoflow_ok(&[
            "--quiet",
            "eval",
            "--dataset",
            "kitti2015",
            "--root",
            root.to_str().unwrap(),
            "--pred-dir",
            pred.to_str().unwrap(),
            "--skip-missing",
            "--shard",
            shard,
            "--json",
            p.to_str().unwrap(),
        ]);
        p.to_str().unwrap().to_string()
    };
    let (k0, k1) = (part("k0.json", &root, "0/2"), part("k1.json", &root, "1/2"));
    // Another listing of the same size: one frame's ground truth regenerated.
    let other = d.path().join("kitti-other");
    assert!(std::process::Command::new("cp")
        .args(["-r", root.to_str().unwrap(), other.to_str().unwrap()])
        .status()
        .unwrap()
        .success());
    let flat = map_from_fn(16, 6, |_, _| 20.0);
    write_kitti(&other.join("training/disp_occ_0/000003_10.png"), &flat);
    let k1_other = part("k1o.json", &other, "1/2");
    let refuse = |parts: &[&str], expect: &[&str]| {
        let mut args = vec!["eval", "--merge"];
        args.extend(parts);
        let out = stereoflow(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{expect:?}: {err}");
        for e in expect {
            assert!(err.contains(e), "expected {e:?} in: {err}");
        }
        assert!(!err.contains("panicked"), "{err}");
    };
    refuse(&[&k0, &k1_other], &["different listings"]);
    // Hand-edited records of one part.
    let doc: Value = read_json(Path::new(&k0));
    let forged = d.path().join("forged.json");
    let forged_s = forged.to_str().unwrap();
    let edit = |f: &dyn Fn(&mut Value), expect: &[&str]| {
        let mut doc = doc.clone();
        f(&mut doc);
        std::fs::write(&forged, doc.to_string()).unwrap();
        let mut all = vec!["forged.json"];
        all.extend_from_slice(expect);
        refuse(&[forged_s, &k1], &all);
    };
    fn counts(doc: &mut Value) -> &mut Value {
        &mut doc["merge"]["images"][0]["regions"]["all"]["counts"]
    }
    edit(
        &|doc| doc["images"][0]["all"]["epe"] = 999.0.into(),
        &["epe = 999", "does not follow"],
    );
    edit(
        &|doc| counts(doc)["sum_abs"] = (-1.0).into(),
        &["inconsistent counts"],
    );
    edit(
        &|doc| counts(doc)["sum_sq"] = 0.0.into(),
        &["inconsistent counts"],
    );
    let id0 = doc["images"][0]["id"].clone();
    edit(
        &|doc| doc["images"][1]["id"] = id0.clone(),
        &["appears twice"],
    );
    let scored_at = doc["merge"]["images"][0]["index"].clone();
    assert_eq!(
        doc["merge"]["skipped"].as_array().unwrap().len(),
        1,
        "frame 4 is skipped"
    );
    edit(
        &|doc| doc["merge"]["skipped"][0] = scored_at.clone(),
        &["share listing position"],
    );
    edit(
        &|doc| doc["merge"]["skipped"][0] = 100.into(),
        &["not in shard"],
    );
    edit(
        &|doc| doc["merge"]["split_factor"] = ((1u64 << 32) + 1).into(),
        &["split_factor"],
    );
    edit(
        &|doc| doc["merge"]["listing_fingerprint"] = "0".into(),
        &["different listings"],
    );
    // Untouched, the parts merge.
    stereoflow_ok(&["--quiet", "eval", "--merge", &k0, &k1]);
}
