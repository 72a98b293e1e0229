//! The built-in default model (weights/stereoflow-cpu.safetensors, trained on synthetic
//! scenes by scripts/train/train_cpu.sh and scripts/train/train_dits.sh) on the real Middlebury
//! Motorcycle pair, all pixels with ground truth: fails if bad-2.0 rises above the figure
//! shipped in README.md plus 1 point.

use crate::common::*;
use std::path::PathBuf;
use std::process::Command;

/// bad-2.0 (%) and EPE (px) of the shipped model on Motorcycle (README, "Default model"),
/// measured with `scripts/train/eval_model.sh` (seed 0, the config's 8,8 iterations and 2 steps).
const SHIPPED_BAD2: f64 = 15.46;
const SHIPPED_EPE: f64 = 1.787;

#[test]
fn default_model_on_motorcycle() {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/motorcycle");
    let d = tempfile::tempdir().unwrap();
    let json = d.path().join("r.json");
    let arg = |name: &str| data.join(name).to_string_lossy().into_owned();
    // No --weights and no --pred-dir: the built-in model runs on the pair.
    let out = Command::new(env!("CARGO_BIN_EXE_stereoflow"))
        .args([
            "--quiet",
            "eval",
            "--dataset",
            "folder",
            "--root",
            &arg(""),
            "--left",
            &arg("im0.png"),
        ])
        .args([
            "--right",
            &arg("im1.png"),
            "--gt",
            &arg("disp0GT.pfm"),
            "--thresholds",
            "1,2,3",
            "--json",
        ])
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let all = &v["summary"]["all"];
    let (bad2, epe) = (
        all["bad_2.0"].as_f64().unwrap(),
        all["epe"].as_f64().unwrap(),
    );
    eprintln!("default model on Motorcycle: bad-2.0 {bad2:.2}%, EPE {epe:.3} px");
    assert!(
        bad2 <= SHIPPED_BAD2 + 1.0,
        "bad-2.0 {bad2:.2}% is above the shipped {SHIPPED_BAD2}% + 1"
    );
    // Every pixel is estimated: nothing counted as missing.
    assert_close(all["invalid"].as_f64().unwrap(), 0.0, 0.0, "invalid");
    assert_close(epe, SHIPPED_EPE, 0.05, "EPE near the shipped figure");
}
