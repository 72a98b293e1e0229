//! The parity harness shared by the engine tests: a fixture case run once, and comparisons
//! of recorded taps against the reference's tensors with the stated tolerances.

use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use stereoflow::engine::{Noise, RunOptions, StereoFlow, Taps};

/// Intermediate tensors: max |rust - ref| / max(1, max |ref|).
pub const INTERMEDIATE_TOL: f32 = 1e-4;
/// Final disparity: max |rust - ref| in pixels.
pub const FINAL_TOL_PX: f32 = 1e-3;
/// Iterations and steps the fixture cases were written with (their metadata says so too).
pub const CASE_OPTS: RunOptions = RunOptions {
    iters: [2, 2],
    steps: 2,
    refine: true,
    final_dit: true,
    stage1_only: false,
};

pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

pub struct Run {
    pub reference: HashMap<String, Tensor>,
    pub taps: Taps,
}

/// `<config>.case.safetensors` through `<config>.weights.safetensors` with the case's own
/// inputs and noise, every tap recorded.
pub fn run_case(config: &str) -> Run {
    let dev = Device::Cpu;
    let model = StereoFlow::load(&fixture(&format!("{config}.weights.safetensors")), &dev).unwrap();
    let reference =
        candle_core::safetensors::load(fixture(&format!("{config}.case.safetensors")), &dev)
            .unwrap();
    let noise = Noise::given(
        reference["noise.stage1"].clone(),
        reference["noise.stage2"].clone(),
    );
    let mut taps = Taps::recording();
    model
        .forward(
            &reference["left"],
            &reference["right"],
            &noise,
            CASE_OPTS,
            &mut taps,
        )
        .unwrap();
    Run { reference, taps }
}

/// (max abs diff, max abs of the reference); NaN anywhere gives NaN.
pub fn diff(ours: &Tensor, reference: &Tensor) -> (f32, f32) {
    assert_eq!(ours.dims(), reference.dims(), "shape");
    let a = ours.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = reference.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let d = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, |m, v| {
            if m.is_nan() || v.is_nan() {
                f32::NAN
            } else {
                m.max(v)
            }
        });
    let r = b.iter().fold(0f32, |m, v| m.max(v.abs()));
    (d, r)
}

/// The taps in `names` that are over `INTERMEDIATE_TOL` relative, described.
pub fn tap_failures(
    taps: &Taps,
    reference: &HashMap<String, Tensor>,
    names: &[String],
) -> Vec<String> {
    let mut failures = Vec::new();
    for name in names {
        let ours = taps.get(name).unwrap_or_else(|| panic!("no tap `{name}`"));
        let want = reference
            .get(name)
            .unwrap_or_else(|| panic!("no reference `{name}`"));
        let (d, r) = diff(ours, want);
        let rel = d / r.max(1.0);
        eprintln!("{name:24} max abs diff {d:.3e}  max |ref| {r:.3e}  rel {rel:.3e}");
        if rel.is_nan() || rel > INTERMEDIATE_TOL {
            failures.push(format!("{name}: rel {rel:.3e}"));
        }
    }
    failures
}

pub fn assert_taps(taps: &Taps, reference: &HashMap<String, Tensor>, names: &[String]) {
    let failures = tap_failures(taps, reference, names);
    assert!(
        failures.is_empty(),
        "over {INTERMEDIATE_TOL:e}: {failures:?}"
    );
}

pub fn assert_final(ours: &Tensor, reference: &Tensor) {
    let (d, _) = diff(ours, reference);
    eprintln!("final max abs diff {d:.3e} px");
    assert!(
        d <= FINAL_TOL_PX,
        "final disparity off by {d} px (tolerance {FINAL_TOL_PX})"
    );
}

fn names(list: &[&str]) -> Vec<String> {
    list.iter().map(|s| s.to_string()).collect()
}

/// Tap names of weights-spec/README.md section 4, per part of the graph.
pub fn encoder_taps() -> Vec<String> {
    let mut v = names(&["pad.left", "pad.right", "fnet.fmap_l", "fnet.fmap_r"]);
    for s in [4, 8, 16] {
        v.extend([
            format!("cnet.net{s}"),
            format!("cnet.inp{s}"),
            format!("cnet.feat{s}"),
        ]);
    }
    v
}

pub fn stage1_taps(iters: usize) -> Vec<String> {
    let mut v = names(&[
        "stage1.match_l",
        "stage1.match_r",
        "stage1.volume",
        "stage1.gev",
        "stage1.init_disp",
    ]);
    for k in 0..iters {
        v.extend([
            format!("stage1.iter{k}.disp"),
            format!("stage1.iter{k}.net"),
        ]);
    }
    v.push("stage1.prior".into());
    v
}

pub fn stage2_taps(iters: usize) -> Vec<String> {
    let mut v = names(&["stage2.init_disp"]);
    for k in 0..iters {
        v.extend([
            format!("stage2.iter{k}.disp"),
            format!("stage2.iter{k}.net"),
        ]);
    }
    v.push("stage2.prior".into());
    v
}

/// `dit1` or `dit2`: the start point, every step's tensors and the output.
pub fn dit_taps(prefix: &str, steps: usize) -> Vec<String> {
    let mut v = vec![format!("{prefix}.x0")];
    for k in 0..steps {
        for t in ["z", "cost", "unc", "v", "x"] {
            v.push(format!("{prefix}.step{k}.{t}"));
        }
    }
    v.push(format!("{prefix}.out"));
    v
}
