//! The real Middlebury 2014 Motorcycle pair (quarter resolution, 741x500):
//! a prediction made from its ground truth with a known perturbation must
//! score exactly the expected EPE and bad-2.0, in every lossless format.

use crate::common::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use stereoflow::io::{self, ColorRange, DispFormat};

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/motorcycle")
}

#[test]
fn perturbed_ground_truth_scores_exactly() {
    let gt = io::read_disparity(&data().join("disp0GT.pfm")).unwrap();
    assert_eq!(gt.size(), (741, 500));
    let finite = gt.data.iter().filter(|v| v.is_finite()).count();
    // The data's README: 27,226 unknown pixels.
    assert_eq!(finite, 741 * 500 - 27_226);
    // +3 px where (x + y) % 4 == 0, +0.5 px elsewhere. f32 rounding of g + 3
    // moves an error by at most half an ulp of the sum (< 4e-6 px below
    // 64 px), so bad-N away from 0.5 and 3 is exact and EPE is exact to 1e-6.
    let mut pred = gt.clone();
    let mut n_big = 0usize;
    for y in 0..gt.height {
        for x in 0..gt.width {
            let g = gt.get(x, y);
            let v = if !g.is_finite() {
                0.0
            } else if (x + y) % 4 == 0 {
                n_big += 1;
                g + 3.0
            } else {
                g + 0.5
            };
            pred.set(x, y, v);
        }
    }
    let n = finite as f64;
    let epe = (3.0 * n_big as f64 + 0.5 * (n - n_big as f64)) / n;
    let bad2 = 100.0 * n_big as f64 / n;

    let dir = tempfile::tempdir().unwrap();
    for format in [DispFormat::Pfm, DispFormat::Exr, DispFormat::Npy] {
        let pred_dir = dir.path().join(format.name());
        io::write_disparity(
            &pred_dir.join(format!("im0{}", format.suffix())),
            &pred,
            format,
            ColorRange::default(),
        )
        .unwrap();
        let json = dir.path().join(format!("{}.json", format.name()));
        let out = Command::new(env!("CARGO_BIN_EXE_stereoflow"))
            .args(["--quiet", "eval", "--dataset", "folder"])
            .arg("--root")
            .arg(data())
            .arg("--left")
            .arg(data().join("im0.png"))
            .arg("--right")
            .arg(data().join("im1.png"))
            .arg("--gt")
            .arg(data().join("disp0GT.pfm"))
            .arg("--pred-dir")
            .arg(&pred_dir)
            .args(["--thresholds", "1,2,4"])
            .arg("--json")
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
        assert_eq!(v["count"], 1);
        assert_eq!(v["images"][0]["id"], "im0");
        assert_close(all["epe"].as_f64().unwrap(), epe, 1e-6, "EPE");
        assert_close(all["bad_2.0"].as_f64().unwrap(), bad2, 1e-12, "bad-2.0");
        assert_close(
            all["bad_1.0"].as_f64().unwrap(),
            bad2,
            1e-12,
            "bad-1.0: 0.5 is not > 1",
        );
        assert_close(
            all["bad_4.0"].as_f64().unwrap_or(0.0),
            0.0,
            1e-12,
            "no error above 4 px",
        );
    }
}
