//! stereoflow: the StereoFlow stereo-matching model and benchmark evaluation.
//!
//! The modules, from the command line down (imports point down only; docs/architecture.md
//! has the map and the path of a pair and of a frame):
//! - `cli`: clap options per command, made into typed jobs;
//! - `infer`, `eval`, `info`: the commands;
//! - `engine`: the network (one module per part of the graph) and the run-level engine
//!   (weights, noise, memory guard); `evaluation`: metrics, protocols, scores, merge,
//!   reports; `outputs`: where files may go and what a pair writes; `weights`: the
//!   contract, checkpoints and `convert`; `datasets`: benchmark layouts and pair lists;
//! - `kernels`: the `stereoflow-kernels` crate (crates/kernels): CPU compute behind candle
//!   CustomOps, and the binary's allocator;
//! - `io`: image and disparity formats, atomic writes, limits, sample ids.

// Numeric loops index several parallel buffers by one counter, and some entry points
// take shapes as plain scalars: both read better as they are.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

pub mod cli;
pub mod datasets;
pub mod engine;
pub mod eval;
pub mod evaluation;
pub mod infer;
pub mod info;
pub mod interrupt;
pub mod io;
pub use stereoflow_kernels as kernels;
pub mod numpy_rng;
pub mod outputs;
pub mod progress;
pub mod weights;
