//! The integration tests, as one binary: each file below is a module, so the crate and candle
//! are compiled and linked once for all of them (`autotests = false` in Cargo.toml).
//! `cargo test --test it <module>::` runs one file's tests.

// The shared helpers serve many modules; each module uses only some of them.
#[allow(dead_code)]
mod common;

mod cli;
mod cli_reference;
mod convert;
mod datasets;
mod default_model;
mod depth;
mod fuzz_regressions;
mod infer;
mod io_formats;
mod kernels_composed;
mod memory_guard;
mod merge;
mod metrics;
mod motorcycle;
mod parity_tiny;
mod parity_tiny_lk;
mod parity_tiny_vit;
mod safety;
mod scripts;
mod submission;
