//! Parity of the Rust engine with the PyTorch reference on the `stereoflow-tiny-vit` (ViT + DPT front end) fixture
//! (tests/fixtures/stereoflow-tiny-vit.{weights,case}.safetensors, written by
//! scripts/fixtures/make_fixtures.py): every named boundary of weights-spec/README.md section 4.

use std::sync::OnceLock;

use crate::common::parity::*;
use candle_core::Device;
use stereoflow::engine::vit::DinoVit;
use stereoflow::engine::{weights, Taps, Weights};

fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| run_case("stereoflow-tiny-vit"))
}

fn check(names: &[String]) {
    let run = run();
    assert_taps(&run.taps, &run.reference, names);
}

#[test]
fn vit_and_dpt() {
    let mut names: Vec<String> = ["vit.input", "vit.tokens", "dpt.path1"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    names.extend((0..4).map(|k| format!("vit.block{k}")));
    names.extend((1..=4).map(|k| format!("dpt.l{k}")));
    check(&names);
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

/// The ViT alone on the reference's resized input, so that the bicubic position-embedding
/// resize and the blocks are checked without the bilinear input resize's rounding.
#[test]
fn vit_on_reference_input() {
    let dev = Device::Cpu;
    let path = fixture("stereoflow-tiny-vit.weights.safetensors");
    let cfg = weights::read_config(&path).unwrap();
    let w = Weights::load(&path, &dev).unwrap();
    let vit = DinoVit::load(
        &w,
        "defomencoder.depth_anything.pretrained",
        cfg.depth_model.as_ref().unwrap(),
    )
    .unwrap();
    let mut taps = Taps::recording();
    vit.forward(&run().reference["vit.input"], &mut taps)
        .unwrap();
    let names: Vec<String> = [
        "vit.tokens",
        "vit.block0",
        "vit.block1",
        "vit.block2",
        "vit.block3",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    assert_taps(&taps, &run().reference, &names);
}
