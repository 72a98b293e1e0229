//! Parity of the Rust engine with the PyTorch reference on the `stereoflow-tiny-lk` fixture
//! (tiny with `dit.photometric = "lk"`: the StereoDiTs read the LK photometric features and
//! have the skip path; tests/fixtures/stereoflow-tiny-lk.{weights,case}.safetensors, written
//! by scripts/make_fixtures.py): the samplers' inputs and outputs and the final disparity.

use std::sync::OnceLock;

mod common;
use common::parity::*;

fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| run_case("stereoflow-tiny-lk"))
}

fn check(names: &[String]) {
    let run = run();
    assert_taps(&run.taps, &run.reference, names);
}

#[test]
fn dit1_sampler_with_lk_features() {
    check(&dit_taps("dit1", CASE_OPTS.steps));
}

#[test]
fn stage2_and_dit2_with_lk_features() {
    let mut names = stage2_taps(CASE_OPTS.iters[1]);
    names.extend(dit_taps("dit2", CASE_OPTS.steps));
    check(&names);
}

#[test]
fn final_disparity() {
    let run = run();
    assert_final(run.taps.get("final").unwrap(), &run.reference["final"]);
}
