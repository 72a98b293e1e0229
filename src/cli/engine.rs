//! The options of a model run, shared by `infer` and `eval`, and the engine spec they make.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;

use crate::engine::runner::{check_schedule, EngineSpec, NoiseSource, WeightsSource};

/// How the model runs: shared by `infer` and `eval --weights`.
#[derive(Args, Debug, Clone)]
pub struct EngineArgs {
    /// Converted StereoFlow weights (.safetensors from `stereoflow convert`); default: the
    /// built-in stereoflow-cpu model trained on synthetic scenes.
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// GRU iterations of stage 1 and stage 2, e.g. 8,8 (default: the config's).
    #[arg(long, value_name = "N,N")]
    pub iters: Option<String>,
    /// Euler steps of each StereoDiT sampler (default: the config's).
    #[arg(long, value_name = "N")]
    pub steps: Option<usize>,
    /// Seed of the sampler noise (the PyTorch reference draws the same noise for it).
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub seed: u32,
    /// Read the sampler noise from a safetensors file instead of drawing it: tensors
    /// noise.stage1 and noise.stage2, f32, each 1x1xHpxWp, the pair's size padded up to the
    /// config's pad_multiple (32 for every shipped config). Not with --seed.
    #[arg(long, value_name = "FILE", conflicts_with = "seed")]
    pub noise: Option<PathBuf>,
    /// Largest disparity of the stage-1 volume, a multiple of 64 (default: the config's max_disp).
    #[arg(long, value_name = "D")]
    pub max_disp: Option<usize>,
    /// cpu, or cuda (builds with the `cuda` feature).
    #[arg(long, value_enum, default_value_t = DeviceName::Cpu, value_name = "DEVICE")]
    pub device: DeviceName,
    /// f32, or bf16: convolutions, linear layers and attention with bf16 inputs and f32 sums
    /// on the CPU's AMX units (Intel Xeon 4th generation or later); speed and accuracy in
    /// docs/performance.md.
    #[arg(long, value_enum, default_value_t = PrecisionName::F32, value_name = "f32|bf16")]
    pub precision: PrecisionName,
    /// Skip both StereoDiTs: the matcher's priors only (ablation).
    #[arg(long)]
    pub no_dit: bool,
    /// Stop after stage 1 (ablation).
    #[arg(long)]
    pub stage1_only: bool,
    /// Skip StereoDiT_1/4 only: the stage-2 prior of the full cascade (ablation).
    #[arg(long)]
    pub no_final_dit: bool,
    /// Memory a pair may use (e.g. 8G, 512M); a pair whose estimated peak is larger is
    /// refused before model work (default: the memory available when the run starts).
    #[arg(long, value_name = "SIZE")]
    pub max_memory: Option<String>,
}

/// `--device` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceName {
    Cpu,
    Cuda,
}

/// `--precision` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PrecisionName {
    F32,
    Bf16,
}

/// Two comma-separated counts, e.g. `8,8`; their range is `runner::check_schedule`'s.
fn parse_iters(s: &str) -> Result<[usize; 2]> {
    let v: Vec<usize> = s
        .split(',')
        .map(|p| {
            p.trim()
                .parse::<usize>()
                .with_context(|| format!("--iters {s:?}: expected two numbers like 8,8"))
        })
        .collect::<Result<_>>()?;
    match v.as_slice() {
        [a, b] => Ok([*a, *b]),
        _ => bail!("--iters {s:?}: expected two numbers like 8,8"),
    }
}

pub fn engine_spec(args: &EngineArgs) -> Result<EngineSpec> {
    let iters = args.iters.as_deref().map(parse_iters).transpose()?;
    check_schedule(iters, args.steps).map_err(|e| anyhow::anyhow!("--{e}"))?;
    Ok(EngineSpec {
        // Without --weights, the shipped default model built into the binary.
        weights: args
            .weights
            .clone()
            .map_or(WeightsSource::BuiltIn, WeightsSource::File),
        device: crate::engine::device::open(args.device == DeviceName::Cuda)?,
        noise: args
            .noise
            .clone()
            .map_or(NoiseSource::Seed(args.seed), NoiseSource::File),
        max_disp: args.max_disp,
        iters,
        steps: args.steps,
        no_dit: args.no_dit,
        no_final_dit: args.no_final_dit,
        stage1_only: args.stage1_only,
        precision: match args.precision {
            PrecisionName::F32 => crate::kernels::Precision::F32,
            PrecisionName::Bf16 => crate::kernels::Precision::Bf16,
        },
    })
}
