//! Parity of the Rust engine with the PyTorch reference on the `stereoflow-tiny` fixture
//! (tests/fixtures/stereoflow-tiny.{weights,case}.safetensors, written by
//! scripts/fixtures/make_fixtures.py): every named boundary of weights-spec/README.md section 4.

use std::path::Path;
use std::sync::OnceLock;

use crate::common::parity::*;
use candle_core::{Device, Tensor};
use stereoflow::engine::{Noise, RunOptions, StereoFlow, Taps};

fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| run_case("stereoflow-tiny"))
}

fn check(names: &[String]) {
    let run = run();
    assert_taps(&run.taps, &run.reference, names);
}

#[test]
fn padding_and_encoders() {
    check(&encoder_taps());
}

#[test]
fn stage1_volume_and_gru() {
    check(&stage1_taps(CASE_OPTS.iters[0]));
}

#[test]
fn dit1_sampler() {
    check(&dit_taps("dit1", CASE_OPTS.steps));
}

#[test]
fn stage2_and_dit2() {
    let mut names = stage2_taps(CASE_OPTS.iters[1]);
    names.extend(dit_taps("dit2", CASE_OPTS.steps));
    check(&names);
}

#[test]
fn final_disparity() {
    let run = run();
    assert_final(run.taps.get("final").unwrap(), &run.reference["final"]);
}

/// Loads a PNG as a (1, 3, H, W) f32 tensor in 0..255.
fn read_rgb(path: &Path) -> Tensor {
    let img = image::open(path).unwrap().to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let hwc = Tensor::from_vec(img.into_raw(), (h, w, 3), &Device::Cpu).unwrap();
    hwc.permute((2, 0, 1))
        .unwrap()
        .unsqueeze(0)
        .unwrap()
        .to_dtype(candle_core::DType::F32)
        .unwrap()
}

/// The real 741x500 Motorcycle pair, default iterations [8, 8] and 2 steps, noise drawn from
/// the fixture's seed (numpy RandomState(2024), stage 1 then stage 2).
#[test]
fn motorcycle_real_size() {
    let dev = Device::Cpu;
    let model = StereoFlow::load(&fixture("stereoflow-tiny.weights.safetensors"), &dev).unwrap();
    let reference =
        candle_core::safetensors::load(fixture("motorcycle.tiny.case.safetensors"), &dev).unwrap();
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/motorcycle");
    let (left, right) = (
        read_rgb(&data.join("im0.png")),
        read_rgb(&data.join("im1.png")),
    );
    let (hp, wp) = model.padded_size(500, 741);
    let noise = Noise::from_seed(2024, (1, 1, hp, wp), &dev).unwrap();
    let mut taps = Taps::recording();
    let opts = RunOptions {
        iters: [8, 8],
        steps: 2,
        refine: true,
        final_dit: true,
        stage1_only: false,
    };
    let out = model
        .forward(&left, &right, &noise, opts, &mut taps)
        .unwrap();
    let names: Vec<String> = [
        "stage1.init_disp",
        "stage1.iter7.disp",
        "stage2.init_disp",
        "stage2.iter7.disp",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut failures = tap_failures(&taps, &reference, &names);
    let (d, _) = diff(&out, &reference["final"]);
    eprintln!("final max abs diff {d:.3e} px");
    if d.is_nan() || d > FINAL_TOL_PX {
        failures.push(format!("final: {d:.3e} px"));
    }
    assert!(failures.is_empty(), "{failures:?}");
}

/// Without the StereoDiTs, stage 1 returns its convex-upsampled prior.
#[test]
fn without_dit_stage1_returns_its_prior() {
    let dev = Device::Cpu;
    let model = StereoFlow::load(&fixture("stereoflow-tiny.weights.safetensors"), &dev).unwrap();
    let reference = &run().reference;
    let mut taps = Taps::disabled();
    let f = model
        .features(
            reference["left"].clone(),
            reference["right"].clone(),
            &mut taps,
        )
        .unwrap();
    let opts = RunOptions {
        refine: false,
        ..CASE_OPTS
    };
    let prior = model
        .stage1(&f, reference["noise.stage1"].clone(), opts, &mut taps)
        .unwrap();
    let (d, r) = diff(&prior, &reference["stage1.prior"]);
    assert!(
        d / r.max(1.0) <= INTERMEDIATE_TOL,
        "stage1 prior off by {d}"
    );
}

/// A batch of two different pairs gives each pair's single-pair result (nothing mixes across
/// the batch: instance norms, the DiT conditioning, the lookups).
#[test]
fn batch_of_two() {
    let dev = Device::Cpu;
    let model = StereoFlow::load(&fixture("stereoflow-tiny.weights.safetensors"), &dev).unwrap();
    let r = &run().reference;
    let cat = |a: &Tensor, b: &Tensor| Tensor::cat(&[a, b], 0).unwrap();
    let opts = CASE_OPTS;
    // Second pair: the views swapped, with the noise fields swapped too.
    let (left2, right2) = (&r["right"], &r["left"]);
    let noise2 = Noise::given(r["noise.stage2"].clone(), r["noise.stage1"].clone());
    let single2 = model
        .forward(left2, right2, &noise2, opts, &mut Taps::disabled())
        .unwrap();
    let noise = Noise::given(
        cat(&r["noise.stage1"], &r["noise.stage2"]),
        cat(&r["noise.stage2"], &r["noise.stage1"]),
    );
    let out = model
        .forward(
            &cat(&r["left"], left2),
            &cat(&r["right"], right2),
            &noise,
            opts,
            &mut Taps::disabled(),
        )
        .unwrap();
    let (d0, _) = diff(&out.narrow(0, 0, 1).unwrap(), &r["final"]);
    let (d1, _) = diff(&out.narrow(0, 1, 1).unwrap(), &single2);
    assert!(
        d0 <= FINAL_TOL_PX && d1 <= FINAL_TOL_PX,
        "batch items off by {d0} / {d1} px"
    );
}
