//! Parity of the Rust engine with the PyTorch reference on the `stereoflow-tiny-lk` fixture
//! (tiny with `dit.photometric = "lk"`: the StereoDiTs read the LK photometric features and
//! have the skip path; tests/fixtures/stereoflow-tiny-lk.{weights,case}.safetensors, written
//! by scripts/fixtures/make_fixtures.py): both samplers' inputs and outputs, stage 2 between them
//! (it starts from StereoDiT_1/8's output) and the final disparity.

use crate::common::parity::*;

#[test]
fn samplers_stage2_and_final_with_lk_features() {
    let run = run_case("stereoflow-tiny-lk");
    let mut names = dit_taps("dit1", CASE_OPTS.steps);
    names.extend(stage2_taps(CASE_OPTS.iters[1]));
    names.extend(dit_taps("dit2", CASE_OPTS.steps));
    assert_taps(&run.taps, &run.reference, &names);
    assert_final(run.taps.get("final").unwrap(), &run.reference["final"]);
}
