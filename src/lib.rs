//! stereoflow: the StereoFlow stereo-matching model and benchmark evaluation.
//!
//! Modules: `io` (images and disparity formats), `metrics` (per-pixel scoring
//! and the protocols of the official benchmarks and of the papers' scripts),
//! `datasets` (benchmark layouts), `eval` (scoring stored predictions),
//! `report` (table, JSON, CSV), `manifest` (the weights contract),
//! `convert` (checkpoints to checked safetensors), `model` (the engine),
//! `infer` (running it over pairs and datasets), `info`, `cli`, and `alloc` (the
//! binary's allocator).

pub mod alloc;
pub mod cli;
pub mod convert;
pub mod datasets;
pub mod depth;
pub mod error_map;
pub mod eval;
pub mod html_report;
pub mod infer;
pub mod info;
pub mod interrupt;
pub mod io;
pub mod manifest;
pub mod memory;
pub mod merge;
pub mod metrics;
pub mod model;
pub mod numpy_rng;
pub mod outputs;
pub mod progress;
pub mod pth;
pub mod report;
pub mod samples;
pub mod submission;
