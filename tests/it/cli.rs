//! Command-line behaviour on bad input: a one-line error naming the file, a
//! non-zero exit, and no partial output.

use crate::common::*;
use std::path::Path;

/// A valid 2-image KITTI 2015 folder with exact predictions.
fn kitti(root: &Path, pred: &Path) {
    let gt = map_from_fn(6, 3, |x, _| 10.0 + x as f32);
    for name in ["000000_10.png", "000001_10.png"] {
        write_kitti_frame(root, name, &gt);
        write_pfm(
            &pred
                .join("training/image_2")
                .join(name)
                .with_extension("pfm"),
            &gt,
        );
    }
}

fn eval_args<'a>(root: &'a str, pred: &'a str, json: &'a str) -> Vec<&'a str> {
    vec![
        "--quiet",
        "eval",
        "--dataset",
        "kitti2015",
        "--root",
        root,
        "--pred-dir",
        pred,
        "--json",
        json,
    ]
}

/// Runs eval, expects failure with one line naming `file`, and no JSON.
fn expect_failure(root: &Path, pred: &Path, file: &str) -> String {
    let json = root.parent().unwrap().join("out").join("result.json");
    let out = stereoflow(&eval_args(
        root.to_str().unwrap(),
        pred.to_str().unwrap(),
        json.to_str().unwrap(),
    ));
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line expected: {stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    assert!(
        lines[0].contains(file),
        "error should name {file}: {stderr}"
    );
    assert!(!json.exists(), "no output may be written on failure");
    if let Ok(entries) = std::fs::read_dir(json.parent().unwrap()) {
        assert_eq!(entries.count(), 0, "no temporary file may be left");
    }
    stderr
}

#[test]
fn good_run_writes_json_and_csv() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("k"), d.path().join("p"));
    kitti(&root, &pred);
    let json = d.path().join("r.json");
    let csv = d.path().join("r.csv");
    let mut args = eval_args(
        root.to_str().unwrap(),
        pred.to_str().unwrap(),
        json.to_str().unwrap(),
    );
    args.extend(["--csv", csv.to_str().unwrap()]);
    let out = stereoflow(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        table.contains("kitti2015") && table.contains("d1"),
        "{table}"
    );
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    for key in ["dataset", "protocol", "count", "summary", "images"] {
        assert!(v.get(key).is_some(), "JSON lacks {key}");
    }
    for key in [
        "masks",
        "disparity_filter",
        "pooling",
        "thresholds",
        "resolution_rule",
    ] {
        assert!(v["protocol"].get(key).is_some(), "protocol lacks {key}");
    }
    assert_eq!(v["count"], 2);
    assert_eq!(v["summary"]["all"]["d1"], 0.0);
    assert_eq!(v["summary"]["noc"]["epe"], 0.0);
    assert_eq!(v["images"][1]["id"], "training/image_2/000001_10");
    let csv = std::fs::read_to_string(&csv).unwrap();
    assert!(csv.starts_with("id,mask,epe,"), "{csv}");
    assert_eq!(csv.lines().count(), 1 + 2 * 2);
}

#[test]
fn missing_file() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("k"), d.path().join("p"));
    kitti(&root, &pred);
    std::fs::remove_file(root.join("training/image_3/000001_10.png")).unwrap();
    expect_failure(&root, &pred, "image_3/000001_10.png");
    // --skip-missing turns it into a counted warning.
    let json = d.path().join("r.json");
    let mut args = eval_args(
        root.to_str().unwrap(),
        pred.to_str().unwrap(),
        json.to_str().unwrap(),
    );
    args.retain(|a| *a != "--quiet");
    args.push("--skip-missing");
    let out = stereoflow(&args);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr)
        .contains("warning: skipped training/image_2/000001_10"));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["count"], 1);
    assert_eq!(v["skipped"].as_array().unwrap().len(), 1);
}

#[test]
fn missing_prediction() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("k"), d.path().join("p"));
    kitti(&root, &pred);
    std::fs::remove_file(pred.join("training/image_2/000000_10.pfm")).unwrap();
    expect_failure(&root, &pred, "000000_10");
}

#[test]
fn left_right_size_mismatch() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("k"), d.path().join("p"));
    kitti(&root, &pred);
    write_rgb(&root.join("training/image_3/000000_10.png"), 5, 3);
    let e = expect_failure(&root, &pred, "image_3/000000_10.png");
    assert!(e.contains("does not match"), "{e}");
}

#[test]
fn corrupt_png() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("k"), d.path().join("p"));
    kitti(&root, &pred);
    let p = root.join("training/disp_occ_0/000001_10.png");
    let mut bytes = std::fs::read(&p).unwrap();
    bytes.truncate(bytes.len() / 2);
    std::fs::write(&p, bytes).unwrap();
    expect_failure(&root, &pred, "disp_occ_0/000001_10.png");
}

#[test]
fn truncated_pfm() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("k"), d.path().join("p"));
    kitti(&root, &pred);
    let p = pred.join("training/image_2/000000_10.pfm");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 7]).unwrap();
    let e = expect_failure(&root, &pred, "000000_10.pfm");
    assert!(e.contains("truncated"), "{e}");
}

#[test]
fn wrong_dataset_root() {
    let d = tempfile::tempdir().unwrap();
    let pred = d.path().join("p");
    std::fs::create_dir_all(&pred).unwrap();
    expect_failure(&d.path().join("no-such-root"), &pred, "no-such-root");
    // A folder that exists but is not KITTI.
    let other = d.path().join("elsewhere");
    std::fs::create_dir_all(&other).unwrap();
    let e = expect_failure(&other, &pred, "elsewhere");
    assert!(e.contains("image_2"), "should say what it expected: {e}");
}

#[test]
fn prediction_of_wrong_size() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("k"), d.path().join("p"));
    kitti(&root, &pred);
    write_pfm(
        &pred.join("training/image_2/000001_10.pfm"),
        &map_from_fn(3, 3, |_, _| 1.0),
    );
    let e = expect_failure(&root, &pred, "000001_10.pfm");
    assert!(e.contains("3x3") && e.contains("6x3"), "{e}");
}

#[test]
fn bad_arguments() {
    // Names are clap value enums: a usage error (exit 2) that lists the accepted values.
    let out = stereoflow(&[
        "eval",
        "--dataset",
        "nope",
        "--root",
        ".",
        "--pred-dir",
        ".",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("invalid value 'nope'")
            && err.contains("kitti2015")
            && err.contains("sceneflow"),
        "{err}"
    );
    let out = stereoflow(&[
        "eval",
        "--dataset",
        "kitti2015",
        "--root",
        ".",
        "--pred-dir",
        ".",
        "--protocol",
        "xyz",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("igev"));
    let out = stereoflow(&["infer", "a.png", "b.png", "--format", "pfm,tiff"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("depth-pfm"));
    // Aliases still work.
    let out = stereoflow(&["info", ".", "--dataset", "kitti"]);
    assert!(!String::from_utf8_lossy(&out.stderr).contains("invalid value"));
    let out = stereoflow(&[
        "eval",
        "--dataset",
        "kitti2015",
        "--root",
        ".",
        "--pred-dir",
        ".",
        "--shard",
        "3/2",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--shard"));
    // clap's own usage errors exit with 2.
    assert_eq!(stereoflow(&["eval", "--bogus"]).status.code(), Some(2));
}

#[test]
fn help_has_examples_for_every_subcommand() {
    for sub in [
        &["--help"][..],
        &["eval", "--help"],
        &["info", "--help"],
        &["infer", "--help"],
        &["convert", "--help"],
    ] {
        let out = stereoflow(sub);
        assert!(out.status.success());
        assert!(
            String::from_utf8_lossy(&out.stdout).contains("Examples:"),
            "{sub:?}"
        );
    }
    // infer with nothing to do says so.
    let out = stereoflow(&["infer"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nothing to do"));
}

#[test]
fn info_on_files_and_folders() {
    let d = tempfile::tempdir().unwrap();
    let (root, pred) = (d.path().join("k"), d.path().join("p"));
    kitti(&root, &pred);
    let out = stereoflow(&["info", root.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("kitti2015 dataset, 2 samples"),
        "{text}"
    );
    let out = stereoflow(&[
        "info",
        pred.join("training/image_2/000000_10.pfm")
            .to_str()
            .unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("6x3"));
    // A safetensors file with a config in its metadata, then truncated.
    let data: Vec<u8> = (0..24).flat_map(|i| (i as f32).to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![2, 3, 4], &data)
        .unwrap();
    let meta = std::collections::HashMap::from([(
        "config".to_string(),
        r#"{"name": "stereoflow-tiny"}"#.to_string(),
    )]);
    let bytes = safetensors::serialize([("w", view)], Some(meta)).unwrap();
    let st = d.path().join("w.safetensors");
    std::fs::write(&st, &bytes).unwrap();
    let out = stereoflow(&["info", st.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("tensors:    1")
            && text.contains("parameters: 24")
            && text.contains("stereoflow-tiny"),
        "{text}"
    );
    std::fs::write(&st, &bytes[..bytes.len() - 10]).unwrap();
    let out = stereoflow(&["info", st.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("truncated") && e.contains("w.safetensors"),
        "{e}"
    );
}

/// A summary whose epe/bad/d1 leave out pixels without a valid
/// prediction says so, in the table and in the JSON notes; a complete one does not.
#[test]
fn hidden_invalid_predictions_are_flagged() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    write_rgb(&data.join("a/left.png"), 6, 4);
    write_rgb(&data.join("a/right.png"), 6, 4);
    write_pfm(&data.join("a/gt.pfm"), &map_from_fn(6, 4, |_, _| 5.0));
    let pat = |n: &str| format!("{}/*/{n}", data.display());
    let (l, r, g) = (pat("left.png"), pat("right.png"), pat("gt.pfm"));
    let pred = d.path().join("pred");
    let json = d.path().join("r.json");
    let run = |value: f32| -> (String, serde_json::Value) {
        write_pfm(
            &pred.join("a/left.pfm"),
            &map_from_fn(6, 4, |x, _| if x < 3 { value } else { 5.0 }),
        );
        let out = stereoflow(&[
            "--quiet",
            "eval",
            "--dataset",
            "folder",
            "--root",
            data.to_str().unwrap(),
            "--left",
            &l,
            "--right",
            &r,
            "--gt",
            &g,
            "--pred-dir",
            pred.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        (
            String::from_utf8_lossy(&out.stdout).into_owned(),
            serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap(),
        )
    };
    // Half the pixels NaN: they are out of epe and d1, which read as perfect.
    let (table, v) = run(f32::NAN);
    assert!(
        table.contains("warning: all: 50.00% of the ground-truth pixels have no valid prediction"),
        "{table}"
    );
    assert!(
        v["notes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|n| n.as_str().unwrap().contains("50.00%")),
        "{}",
        v["notes"]
    );
    assert_eq!(v["summary"]["all"]["epe"], 0.0);
    // Every pixel valid: no warning.
    let (table, v) = run(5.0);
    assert!(!table.contains("warning"), "{table}");
    assert!(v["notes"].as_array().unwrap().is_empty(), "{}", v["notes"]);
}

/// A user error is one line even with RUST_BACKTRACE=1 set (candle attaches backtraces to
/// its errors' text when it is).
#[test]
fn user_errors_are_one_line_under_rust_backtrace() {
    let moto = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/motorcycle");
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("d.pfm");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_stereoflow"))
        .env("RUST_BACKTRACE", "1")
        .env_remove("RUST_LIB_BACKTRACE")
        .args(["infer", "--max-disp", "100"])
        .arg(moto.join("im0.png"))
        .arg(moto.join("im1.png"))
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line expected: {err}");
    assert!(
        lines[0].starts_with("error: ") && lines[0].contains("max disparity 100"),
        "{err}"
    );
}

#[test]
fn options_that_mean_nothing_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = (d.path().join("l.png"), d.path().join("r.png"));
    write_rgb(&l, 64, 48);
    write_rgb(&r, 64, 48);
    let (ls, rs) = (l.to_str().unwrap(), r.to_str().unwrap());
    for (extra, expect) in [
        (
            &["--seed", "3", "--noise", "n.safetensors"][..],
            "cannot be used with",
        ),
        (&["--gt", "x/*.pfm"][..], "--gt and --mask are eval options"),
        (&["--pass", "cleanpass"][..], "apply to --dataset sceneflow"),
        (&["--split", "testing"][..], "--split applies to --dataset"),
    ] {
        let mut args = vec!["infer", ls, rs];
        args.extend_from_slice(extra);
        let o = stereoflow(&args);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(expect), "{extra:?}: {err}");
    }
    let o = stereoflow(&["info", d.path().to_str().unwrap(), "--root", "x"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("drop --root"));
}

#[test]
fn info_names_the_layout_a_folder_looks_like() {
    let d = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(d.path().join("training/image_2")).unwrap();
    let o = stereoflow(&["info", d.path().to_str().unwrap(), "--split", "testing"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("looks like kitti2015") && err.contains("testing"),
        "{err}"
    );
}

#[test]
fn dataset_errors_name_the_folder_of_the_chosen_split() {
    let d = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(d.path().join("trainingQ/Scene")).unwrap();
    let root = d.path().to_str().unwrap();
    let o = stereoflow(&["info", root, "--dataset", "middlebury", "--split", "testQ"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("expected testQ/<Scene>/im0.png"), "{err}");
    let o = stereoflow(&["info", root, "--dataset", "eth3d", "--split", "test"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("expected two_view_test/<scene>/im0.png"),
        "{err}"
    );
}

/// eval runs the model at a scale, with samples (their spread scored) and timings.
#[test]
fn eval_takes_the_run_options_of_infer() {
    let d = tempfile::tempdir().unwrap();
    for dir in ["l", "r", "gt"] {
        std::fs::create_dir_all(d.path().join(dir)).unwrap();
    }
    write_rgb(&d.path().join("l/a.png"), 64, 48);
    write_rgb(&d.path().join("r/a.png"), 64, 48);
    write_pfm(
        &d.path().join("gt/a.pfm"),
        &map_from_fn(64, 48, |x, _| 3.0 + x as f32 / 16.0),
    );
    let w = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/stereoflow-tiny.weights.safetensors");
    let json = d.path().join("r.json");
    let p = |s: &str| d.path().join(s).to_str().unwrap().to_string();
    let o = stereoflow(&[
        "eval",
        "--dataset",
        "folder",
        "--root",
        &p("l"),
        "--left",
        &p("l/*.png"),
        "--right",
        &p("r/*.png"),
        "--gt",
        &p("gt/*.pfm"),
        "--weights",
        w.to_str().unwrap(),
        "--iters",
        "1,1",
        "--steps",
        "1",
        "--scale",
        "0.75",
        "--samples",
        "2",
        "--confidence",
        "--timings",
        "--json",
        json.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("timings over 1 pair(s)"), "{err}");
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    // Every pixel of this untrained run is wrong, so there is no AUROC to take.
    for key in ["ause", "conf_ause", "conf_ause_random", "conf_spearman"] {
        assert!(
            doc["summary"]["all"][key].is_number(),
            "the spread and the confidence are scored ({key}): {doc}"
        );
    }
    let o = stereoflow(&[
        "eval",
        "--dataset",
        "folder",
        "--root",
        &p("l"),
        "--left",
        &p("l/*.png"),
        "--right",
        &p("r/*.png"),
        "--gt",
        &p("gt/*.pfm"),
        "--pred-dir",
        &p("gt"),
        "--scale",
        "0.5",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("apply to a model run"));
}
