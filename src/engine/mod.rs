//! The StereoFlow inference engine (candle, f32). One module per part of the graph documented
//! in weights-spec/README.md; `scripts/reference/` is the executable spec it is tested against.
//!
//! ```no_run
//! # fn main() -> anyhow::Result<()> {
//! use stereoflow::engine::{Noise, StereoFlow, Taps};
//! let dev = candle_core::Device::Cpu;
//! let model = StereoFlow::load("stereoflow-tiny.safetensors".as_ref(), &dev)?;
//! # let (left, right) = (candle_core::Tensor::zeros((1, 3, 59, 91), candle_core::DType::F32, &dev)?, candle_core::Tensor::zeros((1, 3, 59, 91), candle_core::DType::F32, &dev)?);
//! let (hp, wp) = model.padded_size(59, 91);
//! let noise = Noise::from_seed(2024, (1, 1, hp, wp), &dev)?;
//! let disp = model.forward(&left, &right, &noise, model.default_options(), &mut Taps::disabled())?;
//! # Ok(()) }
//! ```

pub mod confidence;
pub mod config;
pub mod device;
pub mod dit;
pub mod dpt;
pub mod encoders;
pub mod layers;
pub mod lookup;
pub mod memory;
pub mod model;
pub mod ops;
pub mod runner;
pub mod sampler;
pub mod samples;
pub mod stage1;
pub mod taps;
pub mod update;
pub mod vit;
pub mod weights;

pub use config::Config;
pub use model::{RunOptions, StereoFlow};
pub use sampler::Noise;
pub use taps::Taps;
pub use weights::Weights;
