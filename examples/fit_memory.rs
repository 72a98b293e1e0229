//! Refits the memory guard's coefficients (src/memory.rs) to peaks measured now.
//!
//!   cargo build --release && cargo run --release --example fit_memory -- \
//!       [--run WEIGHTS:WxH]... [--threads N]
//!
//! WEIGHTS is `built-in` or a safetensors file. Without --run: the built-in model at six
//! sizes from 320x240 to 2964x1988. Each run is `stereoflow infer --timings` on a textured
//! synthetic pair in its own process (its peak RSS, VmHWM, is what the guard must cover);
//! the table gives the measured peak, today's estimate and the fitted one. Pause other
//! jobs first, and paste the printed coefficients into src/memory.rs.

use std::path::{Path, PathBuf};
use std::process::Command;
use stereoflow::engine::memory::{fit, Terms, COEFFICIENTS};
use stereoflow::engine::runner::{EngineSpec, NoiseSource, WeightsSource};

fn write_pair(dir: &Path, w: u32, h: u32) -> (PathBuf, PathBuf) {
    // A texture with structure at several scales, the right view shifted by a few pixels.
    let texture = |x: u32, y: u32| -> [u8; 3] {
        let v = |a: u32, b: u32, m: u32| {
            ((a.wrapping_mul(2654435761) ^ b.wrapping_mul(40503)) % m) as u8
        };
        [
            v(x / 3, y / 3, 256),
            v(x / 11, y / 7, 256),
            (x * 5 + y * 3) as u8,
        ]
    };
    let left = image::RgbImage::from_fn(w, h, |x, y| image::Rgb(texture(x, y)));
    let right = image::RgbImage::from_fn(w, h, |x, y| image::Rgb(texture(x + 6, y)));
    let (l, r) = (
        dir.join(format!("left_{w}x{h}.png")),
        dir.join(format!("right_{w}x{h}.png")),
    );
    left.save(&l).expect("write the left image");
    right.save(&r).expect("write the right image");
    (l, r)
}

/// (peak, printed estimate) in bytes from `infer --timings`' "peak memory" line.
fn measure(
    binary: &Path,
    weights: &str,
    left: &Path,
    right: &Path,
    out: &Path,
    threads: usize,
) -> (f64, f64) {
    let mut cmd = Command::new(binary);
    cmd.args(["--quiet", "--threads", &threads.to_string(), "infer"])
        .arg(left)
        .arg(right);
    cmd.arg("-o")
        .arg(out)
        .args(["--format", "pfm", "--timings"]);
    if weights != "built-in" {
        cmd.args(["--weights", weights]);
    }
    let run = cmd.output().expect("run stereoflow");
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    let line = stderr
        .lines()
        .find(|l| l.starts_with("peak memory"))
        .unwrap_or_else(|| panic!("no peak line: {stderr}"));
    let nums: Vec<f64> = line
        .split_whitespace()
        .filter_map(|t| t.trim_start_matches('(').parse().ok())
        .collect();
    (nums[0] * 1e6, nums[1] * 1e6)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |i: usize| {
        args.get(i + 1)
            .cloned()
            .unwrap_or_else(|| panic!("{} needs a value", args[i]))
    };
    let mut runs: Vec<(String, u32, u32)> = Vec::new();
    let mut threads = 2;
    for i in 0..args.len() {
        match args[i].as_str() {
            "--run" => {
                let v = value(i);
                let (weights, size) = v
                    .rsplit_once(':')
                    .unwrap_or_else(|| panic!("--run {v}: expected WEIGHTS:WxH"));
                let (w, h) = size
                    .split_once('x')
                    .unwrap_or_else(|| panic!("--run {v}: expected WxH"));
                runs.push((
                    weights.to_string(),
                    w.parse().expect("width"),
                    h.parse().expect("height"),
                ));
            }
            "--threads" => threads = value(i).parse().expect("--threads N"),
            flag if flag.starts_with("--") => {
                panic!("unknown option {flag} (expected --run WEIGHTS:WxH or --threads N)")
            }
            _ => {} // the value of the option before it
        }
    }
    if runs.is_empty() {
        for (w, h) in [
            (320, 240),
            (741, 500),
            (1024, 704),
            (1482, 1000),
            (2000, 1350),
            (2964, 1988),
        ] {
            runs.push(("built-in".into(), w, h));
        }
    }
    let target = std::env::var_os("CARGO_TARGET_DIR").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target"),
        PathBuf::from,
    );
    let binary = target.join("release/stereoflow");
    assert!(
        binary.is_file(),
        "build the binary first: cargo build --release"
    );
    let dir = tempfile::tempdir().expect("a temporary folder");
    let mut samples: Vec<(String, Terms, f64, f64)> = Vec::new();
    for (weights, w, h) in &runs {
        let source = if weights == "built-in" {
            WeightsSource::BuiltIn
        } else {
            WeightsSource::File(weights.into())
        };
        let spec = EngineSpec {
            weights: source,
            device: candle_core::Device::Cpu,
            noise: NoiseSource::Seed(0),
            max_disp: None,
            iters: None,
            steps: None,
            no_dit: false,
            no_final_dit: false,
            stage1_only: false,
            precision: stereoflow::kernels::Precision::F32,
        };
        let engine = spec.load().expect("load the weights");
        let terms = engine.memory_terms((*w as usize, *h as usize));
        let (l, r) = write_pair(dir.path(), *w, *h);
        let out = dir.path().join(format!("out{}", samples.len()));
        let (peak, printed) = measure(&binary, weights, &l, &r, &out, threads);
        eprintln!("{weights} {w}x{h}: peak {:.1} MB", peak / 1e6);
        samples.push((
            format!("{} {w}x{h}", engine.model.config().name),
            terms,
            peak,
            printed,
        ));
    }
    let fitted = fit(
        &samples
            .iter()
            .map(|(_, t, m, _)| (*t, *m))
            .collect::<Vec<_>>(),
        COEFFICIENTS,
    );
    println!(
        "{:<28} {:>10} {:>12} {:>7} {:>12} {:>7}",
        "run", "peak MB", "estimate MB", "ratio", "refit MB", "ratio"
    );
    for (name, t, peak, printed) in &samples {
        let refit = t.total(fitted);
        println!(
            "{name:<28} {:>10.1} {:>12.1} {:>7.3} {:>12.1} {:>7.3}",
            peak / 1e6,
            printed / 1e6,
            printed / peak,
            refit / 1e6,
            refit / peak
        );
    }
    println!(
        "coefficients now {COEFFICIENTS:?}, fitted [{:.3}, {:.3}, {:.3}]",
        fitted[0], fitted[1], fitted[2]
    );
}
