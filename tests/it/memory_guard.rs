//! The memory guard's estimate against the measured peak: the built-in model at
//! three sizes, each in a fresh process, within 25% of the peak resident
//! memory that process reports (`infer --timings` prints both).

use crate::common::*;
use std::process::Command;

/// (measured peak, estimate) in MB for one pair of `w x h` with the built-in model.
fn peak_and_estimate(w: u32, h: u32) -> (f64, f64) {
    let d = tempfile::tempdir().unwrap();
    let (l, r) = (d.path().join("l.png"), d.path().join("r.png"));
    write_rgb(&l, w, h);
    write_rgb(&r, w, h);
    let out = Command::new(env!("CARGO_BIN_EXE_stereoflow"))
        .args(["--quiet", "--threads", "2", "infer"])
        .args([&l, &r])
        .args([
            "-o".as_ref(),
            d.path().join("out").as_os_str(),
            "--format".as_ref(),
            "pfm".as_ref(),
            "--timings".as_ref(),
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let line = stderr
        .lines()
        .find(|l| l.starts_with("peak memory"))
        .unwrap_or_else(|| panic!("no peak line: {stderr}"));
    // "peak memory 123.4 MB (estimate for the largest pair 120.0 MB)"
    let nums: Vec<f64> = line
        .split_whitespace()
        .filter_map(|t| t.trim_start_matches('(').parse().ok())
        .collect();
    assert_eq!(nums.len(), 2, "{line}");
    (nums[0], nums[1])
}

#[test]
fn estimate_within_25_percent_of_measured_peak_at_three_sizes() {
    for (w, h) in [(320, 240), (741, 500), (1482, 1000)] {
        let (peak, estimate) = peak_and_estimate(w, h);
        let ratio = estimate / peak;
        eprintln!("{w}x{h}: peak {peak:.1} MB, estimate {estimate:.1} MB, ratio {ratio:.3}");
        assert!(
            (0.75..=1.25).contains(&ratio),
            "{w}x{h}: estimate {estimate:.1} MB vs peak {peak:.1} MB"
        );
    }
}
