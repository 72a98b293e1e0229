//! The `stereoflow` command line.

use crate::datasets::{DatasetKind, DatasetSpec};
use crate::eval::{self, EvalJob};
use crate::io::DispFormat;
use crate::metrics::ProtocolName;
use crate::{info, report};
use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "stereoflow",
    version,
    about = "StereoFlow stereo matching and benchmark evaluation",
    after_help = "Examples:\n  stereoflow infer left.png right.png            # built-in model, writes left.pfm and left.exr\n  stereoflow eval --dataset kitti2015 --root data/kitti2015 --pred-dir out/kitti --json kitti.json\n  stereoflow info data/middlebury\n\nRun `stereoflow <command> --help` for each command's options and examples."
)]
pub struct Cli {
    /// Worker threads (default: all cores).
    #[arg(long, global = true, value_name = "N")]
    pub threads: Option<usize>,
    /// No progress bars or informational messages (errors are still printed).
    #[arg(long, short, global = true)]
    pub quiet: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Estimate disparity for a pair, a folder, a list or a benchmark.
    #[command(after_help = INFER_EXAMPLES)]
    Infer(InferArgs),
    /// Score stored predictions against a benchmark's ground truth.
    #[command(after_help = EVAL_EXAMPLES)]
    Eval(EvalArgs),
    /// Convert a PyTorch checkpoint to a checked safetensors weights file.
    #[command(after_help = CONVERT_EXAMPLES)]
    Convert(ConvertArgs),
    /// Show what a weights file, disparity map, image or dataset folder holds.
    #[command(after_help = INFO_EXAMPLES)]
    Info(InfoArgs),
}

const EVAL_EXAMPLES: &str = "Examples:
  # KITTI 2015 as the official devkit scores it (D1-bg/fg/all, noc and all, pooled)
  stereoflow eval --dataset kitti2015 --root data/kitti2015 --pred-dir out/kitti2015 --json k15.json
  # the same predictions as IGEV-Stereo's script scores them (>3 px, gt < 192)
  stereoflow eval --dataset kitti2015 --root data/kitti2015 --pred-dir out/kitti2015 --protocol igev
  # Middlebury half resolution; predictions at H or Q are upsampled as the SDK does
  stereoflow eval --dataset middlebury --root data/MiddEval3 --split H --pred-dir out/mb
  # Scene Flow, RAFT-Stereo's 400-image subset
  stereoflow eval --dataset sceneflow --root data/sceneflow --pred-dir out/sf --protocol raft
  # any folder of pairs, by glob patterns
  stereoflow eval --dataset folder --root data/mine --left 'data/mine/*/left.png' \\
      --right 'data/mine/*/right.png' --gt 'data/mine/*/disp.pfm' --pred-dir out/mine --csv mine.csv
  # run the model (built-in, or --weights FILE) and score it in one pass
  stereoflow eval --dataset middlebury --root data/MiddEval3 --split Q --save-dir out/mbq
  # split a run over two machines, then merge the parts into the unsharded result
  stereoflow eval --dataset eth3d --root data/eth3d --pred-dir out/eth3d --shard 0/2 --json part0.json
  stereoflow eval --merge part0.json part1.json --json eth3d.json
  # KITTI devkit error maps and an HTML report, worst images first
  stereoflow eval --dataset kitti2015 --root data/kitti2015 --pred-dir out/kitti --report report/

Predictions are read from PRED_DIR/<sample id>.{pfm,exr,png,npy}, where the
sample id is the left image's path relative to --root without extension;
without --pred-dir the model runs on every sample.";

const INFER_EXAMPLES: &str = "Examples:
  # one pair with the built-in model: writes im0.pfm and im0.exr in the current folder
  stereoflow infer scene/im0.png scene/im1.png
  # converted weights of another config
  stereoflow infer scene/im0.png scene/im1.png --weights weights/stereoflow-s.safetensors
  # one pair to an exact file
  stereoflow infer im0.png im1.png -o disp.pfm --weights w.safetensors
  # a folder of pairs by globs, every format, with a stage timing summary
  stereoflow infer --left 'scenes/*/im0.png' --right 'scenes/*/im1.png' -o out \\
      --format pfm,exr,png16,npy,color --weights w.safetensors --timings
  # a benchmark, split over two machines, resumable
  stereoflow infer --dataset kitti2015 --root data/kitti2015 -o out/kitti --shard 0/2 --skip-existing
  # the paper's ablations
  stereoflow infer im0.png im1.png --no-dit            # matcher priors only
  stereoflow infer im0.png im1.png --stage1-only       # stop after stage 1
  # depth and a coloured point cloud from the scene's calibration
  stereoflow infer im0.png im1.png --calib calib.txt --format pfm,depth-pfm,ply --z-far 20
  # 8 samples: their mean, and their spread as im0.std.pfm
  stereoflow infer im0.png im1.png --samples 8 --format pfm,color
  # a test split in the layout the benchmark's server takes
  stereoflow infer --dataset kitti2015 --root data/kitti2015 --split testing --submission kitti2015 -o sub

Outputs are named by sample id (the left image's path relative to --root, or
to the glob's folder, without extension), so nothing overwrites. --seed N draws
the sampler noise exactly as the PyTorch reference does for the same seed.";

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
    /// Read the sampler noise (noise.stage1, noise.stage2 at padded size) from a safetensors file.
    #[arg(long, value_name = "FILE")]
    pub noise: Option<PathBuf>,
    /// Largest disparity of the stage-1 volume, a multiple of 64 (default: the config's max_disp).
    #[arg(long, value_name = "D")]
    pub max_disp: Option<usize>,
    /// cpu, or cuda (builds with the `cuda` feature).
    #[arg(long, value_enum, default_value_t = DeviceName::Cpu, value_name = "DEVICE")]
    pub device: DeviceName,
    /// f32, or bf16: convolutions, linear layers and attention with bf16 inputs and f32 sums
    /// on the CPU's AMX units (Intel Xeon 4th generation or later), 1.3-1.6x faster than f32
    /// on stereoflow-s here; the built-in model's Motorcycle EPE changes by 0.0006 px.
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

#[derive(Args, Debug)]
pub struct InferArgs {
    /// Left and right image of one pair (PNG or JPEG).
    #[arg(value_name = "IMAGE", num_args = 0..=2)]
    pub pair: Vec<PathBuf>,
    #[command(flatten)]
    pub data: DatasetArgs,
    /// A list file of pairs, one `LEFT RIGHT [ID]` per line.
    #[arg(long, value_name = "FILE")]
    pub list: Option<PathBuf>,
    /// Output folder; for one pair also a file name whose extension picks the format.
    #[arg(short, long, value_name = "PATH")]
    pub output: Option<PathBuf>,
    /// Comma-separated formats; depth-pfm, depth-exr, depth-npy (metres) and ply (coloured
    /// point cloud) need a calibration.
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub format: Option<Vec<DispFormat>>,
    /// Camera for depth and ply: Middlebury calib.txt, KITTI calib_cam_to_cam.txt (or
    /// 2012 calib/*.txt), or a file with K (9 numbers) on line 1 and the baseline in metres
    /// on line 2. Middlebury and KITTI datasets find their own.
    #[arg(long, value_name = "FILE")]
    pub calib: Option<PathBuf>,
    /// ply: leave out points farther than Z metres.
    #[arg(long, value_name = "Z")]
    pub z_far: Option<f32>,
    /// ply: leave out a point whose disparity differs from a 4-neighbour's by more than
    /// PX pixels (flying pixels at depth edges); 0 keeps every point.
    #[arg(long, default_value_t = 1.0, value_name = "PX")]
    pub flying_pixels: f32,
    /// Run the sampler N times per pair (seeds --seed .. --seed+N-1), sharing the encoders
    /// and the stage-1 prior; writes their mean (or --reduce median) as the disparity and
    /// their standard deviation as <id>.std.<ext> for each disparity format.
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub samples: usize,
    /// How samples combine.
    #[arg(long, value_enum, default_value_t = crate::samples::Reduce::Mean, value_name = "HOW")]
    pub reduce: crate::samples::Reduce,
    /// Write the layout a benchmark server takes: kitti2015, kitti2012 (disp_0/ and
    /// submission.zip), middlebury (<split>/<scene>/disp0METHOD.pfm, timeMETHOD.txt) or
    /// eth3d (low_res_two_view/<scene>.pfm, <scene>.txt); with --dataset and its test split.
    #[arg(long, value_name = "NAME")]
    pub submission: Option<crate::submission::Submission>,
    /// The method name in Middlebury's file names.
    #[arg(long, value_name = "NAME")]
    pub method: Option<String>,
    #[command(flatten)]
    pub engine: EngineArgs,
    /// Print wall time per stage after the run.
    #[arg(long)]
    pub timings: bool,
    /// Leave pairs whose outputs all exist (to resume a run).
    #[arg(long)]
    pub skip_existing: bool,
    /// Run only part K of N of the pairs.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<String>,
    /// Run the model on the pair resized by S (0 < S <= 1), for large images; the disparity
    /// is scaled by 1/S and resized back, so every output still aligns with the input.
    #[arg(long, default_value_t = 1.0, value_name = "S")]
    pub scale: f64,
    /// Colour map range (default: 2nd-98th percentile of each map).
    #[arg(long, value_name = "D")]
    pub vmin: Option<f32>,
    #[arg(long, value_name = "D")]
    pub vmax: Option<f32>,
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

/// `--dtype` values of `convert`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum StoredDType {
    F32,
    F16,
}

fn parse_device(name: DeviceName) -> Result<candle_core::Device> {
    match name {
        DeviceName::Cpu => Ok(candle_core::Device::Cpu),
        DeviceName::Cuda => {
            if !cfg!(feature = "cuda") {
                bail!("--device cuda: this build has no CUDA support (rebuild with `cargo build --release --features cuda`)");
            }
            candle_core::Device::new_cuda(0).map_err(|e| anyhow::anyhow!("--device cuda: {e}"))
        }
    }
}

fn parse_iters(s: &str) -> Result<[usize; 2]> {
    let v: Vec<usize> = s
        .split(',')
        .map(|p| p.trim().parse::<usize>().with_context(|| format!("--iters {s:?}: expected two numbers like 8,8")))
        .collect::<Result<_>>()?;
    match v.as_slice() {
        [a, b] if *a > 0 && *b > 0 => Ok([*a, *b]),
        _ => bail!("--iters {s:?}: expected two positive numbers like 8,8"),
    }
}


fn engine_spec(args: &EngineArgs) -> Result<crate::infer::EngineSpec> {
    use crate::infer::{EngineSpec, NoiseSource, WeightsSource};
    if args.steps == Some(0) {
        bail!("--steps must be at least 1");
    }
    Ok(EngineSpec {
        // Without --weights, the shipped default model built into the binary.
        weights: args.weights.clone().map_or(WeightsSource::BuiltIn, WeightsSource::File),
        device: parse_device(args.device)?,
        noise: args.noise.clone().map_or(NoiseSource::Seed(args.seed), NoiseSource::File),
        max_disp: args.max_disp,
        iters: args.iters.as_deref().map(parse_iters).transpose()?,
        steps: args.steps,
        no_dit: args.no_dit,
        no_final_dit: args.no_final_dit,
        stage1_only: args.stage1_only,
        precision: match args.precision {
            PrecisionName::F32 => crate::model::kernels::Precision::F32,
            PrecisionName::Bf16 => crate::model::kernels::Precision::Bf16,
        },
    })
}

fn run_infer(args: &InferArgs, quiet: bool) -> Result<()> {
    use crate::infer::{InferJob, PairSource};
    let batch = args.list.is_some() || args.data.dataset.is_some() || args.data.left.is_some();
    let source = match (args.pair.as_slice(), batch) {
        ([l, r], false) => PairSource::One { left: l.clone(), right: r.clone() },
        ([], true) => {
            if let Some(list) = &args.list {
                PairSource::List(list.clone())
            } else if let Some(kind) = args.data.dataset {
                PairSource::Dataset(kind, args.data.spec())
            } else {
                if args.data.right.is_none() {
                    bail!("--left needs --right");
                }
                PairSource::Dataset(DatasetKind::Folder, args.data.spec())
            }
        }
        ([_], _) => bail!("give both a left and a right image"),
        (_, true) => bail!("give either one pair (LEFT RIGHT) or a batch (--left/--right, --list, --dataset), not both"),
        _ => bail!("nothing to do: give LEFT RIGHT, or --left/--right globs, --list FILE or --dataset NAME --root DIR"),
    };
    let job = InferJob {
        source,
        output: args.output.clone(),
        formats: args.format.as_ref().map(|fs| fs.iter().fold(Vec::new(), |mut acc, &f| {
            if !acc.contains(&f) {
                acc.push(f); // a format asked twice is written once
            }
            acc
        })),
        engine: engine_spec(&args.engine)?,
        skip_existing: args.skip_existing,
        shard: args.shard.as_deref().map(parse_shard).transpose()?,
        color: crate::io::disparity::ColorRange { vmin: args.vmin, vmax: args.vmax },
        scale: parse_scale(args.scale)?,
        max_memory: args.engine.max_memory.as_deref().map(crate::memory::parse_size).transpose()?,
        calib: args.calib.clone(),
        cloud: parse_cloud(args.z_far, args.flying_pixels)?,
        samples: match args.samples {
            0 => bail!("--samples 0: at least one sample is needed"),
            n if n > 1024 => bail!("--samples {n}: at most 1024"),
            n => n,
        },
        reduce: args.reduce,
        submission: args.submission,
        method: args.method.clone(),
        progress: !quiet,
    };
    let done = crate::infer::run(&job)?;
    if !quiet {
        if done.stale_removed > 0 {
            eprintln!("removed {} temporary file(s) left by an interrupted run", done.stale_removed);
        }
        eprintln!("{} pair(s) written to {}", done.times.pairs, done.out_dir.display());
    }
    if args.timings {
        eprint!("weights load {:.3} s\n{}", done.load_s, done.times.summary());
        if let Some(peak) = crate::memory::peak_rss() {
            eprintln!("peak memory {:.1} MB (estimate for the largest pair {:.1} MB)", peak as f64 / 1e6, done.largest_estimate as f64 / 1e6);
        }
    }
    Ok(())
}

const INFO_EXAMPLES: &str = "Examples:
  stereoflow info weights/stereoflow-cpu.safetensors
  stereoflow info out/kitti/training/image_2/000000_10.pfm
  stereoflow info data/kitti2015              # detects the dataset layout
  stereoflow info data/MiddEval3 --dataset middlebury --split Q";

const CONVERT_EXAMPLES: &str = "Examples:
  stereoflow convert stereoflow_s.pth weights/stereoflow-s.safetensors --config stereoflow-s
  # a DEFOM-Stereo checkpoint fills the shared modules (the rest is reported missing)
  stereoflow convert defom.pth out.safetensors --config stereoflow-l --map weights-spec/mappings/defom.toml
  stereoflow convert ckpt.pth weights/s-f16.safetensors --config stereoflow-s --dtype f16
  # published weights plus the new modules: later checkpoints fill what earlier ones lack
  stereoflow convert dav2_vitl.pth defom.pth new_modules.pth sf-l.safetensors --config stereoflow-l \
      --map weights-spec/mappings/dav2.toml --map weights-spec/mappings/defom.toml --map -

The checkpoint may be a bare state_dict or nested under \"state_dict\" or \"model\";
DataParallel's \"module.\" prefix is stripped. Every tensor is checked against the
config's manifest (weights-spec/manifests): a missing or wrong-shaped required tensor
is reported and nothing is written. Only inference tensors are stored, with the
config JSON in the file's metadata.";

#[derive(Args, Debug)]
pub struct ConvertArgs {
    /// Checkpoints (.pth/.pt, zip format, or .safetensors), then the output .safetensors
    /// file (written atomically). A later checkpoint fills only what earlier ones lack.
    #[arg(value_name = "CHECKPOINT... OUT", num_args = 2.., required = true)]
    pub files: Vec<PathBuf>,
    /// Config name: stereoflow-l, stereoflow-b, stereoflow-s, stereoflow-cpu, stereoflow-tiny,
    /// stereoflow-tiny-vit, stereoflow-tiny-lk.
    #[arg(long, value_name = "NAME")]
    pub config: String,
    /// Rename table (TOML with `drop`, `[exact]`, `[prefix]`), applied after stripping
    /// `module.`: once for every checkpoint, or once per checkpoint in order (`-` = none).
    #[arg(long, value_name = "FILE")]
    pub map: Vec<PathBuf>,
    /// Stored float type.
    #[arg(long, value_enum, default_value_t = StoredDType::F32, value_name = "f32|f16")]
    pub dtype: StoredDType,
}

#[derive(Args, Debug, Clone, Default)]
pub struct DatasetArgs {
    /// Dataset layout.
    #[arg(long, value_name = "NAME")]
    pub dataset: Option<DatasetKind>,
    /// Dataset root folder (sample ids are relative to it).
    #[arg(long, value_name = "DIR")]
    pub root: Option<PathBuf>,
    /// Which part: Middlebury F, H, Q (training; default: the only one present) or testF,
    /// testH, testQ; KITTI training (default) or testing; ETH3D training (default) or test.
    #[arg(long, value_name = "F|H|Q")]
    pub split: Option<String>,
    /// Scene Flow TEST subset: full or raft400 (default: raft400 for the raft
    /// and defom protocols, full otherwise).
    #[arg(long, value_name = "NAME")]
    pub subset: Option<String>,
    /// Scene Flow render pass: finalpass (default) or cleanpass.
    #[arg(long, value_name = "NAME")]
    pub pass: Option<String>,
    /// Folder dataset: glob of left images.
    #[arg(long, value_name = "GLOB")]
    pub left: Option<String>,
    /// Folder dataset: glob of right images (paired with --left in sorted order).
    #[arg(long, value_name = "GLOB")]
    pub right: Option<String>,
    /// Folder dataset: glob of ground-truth disparities (.pfm, .exr, .png, .npy).
    #[arg(long, value_name = "GLOB")]
    pub gt: Option<String>,
    /// Folder dataset: glob of non-occlusion masks (255 = non-occluded).
    #[arg(long, value_name = "GLOB")]
    pub mask: Option<String>,
}

impl DatasetArgs {
    fn spec(&self) -> DatasetSpec {
        DatasetSpec {
            root: self.root.clone().unwrap_or_default(),
            split: self.split.clone(),
            subset: self.subset.clone(),
            pass: self.pass.clone(),
            left: self.left.clone(),
            right: self.right.clone(),
            gt: self.gt.clone(),
            mask: self.mask.clone(),
        }
    }
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub data: DatasetArgs,
    /// Folder of predictions, laid out by sample id. Without it, the model runs on every
    /// sample (--weights, or the built-in model).
    #[arg(long, value_name = "DIR")]
    pub pred_dir: Option<PathBuf>,
    #[command(flatten)]
    pub engine: EngineArgs,
    /// With --weights: keep the predictions as PRED/<sample id>.pfm.
    #[arg(long, value_name = "DIR")]
    pub save_dir: Option<PathBuf>,
    /// official (the benchmark's own evaluator), or a paper's script: igev, raft, defom.
    #[arg(long, value_enum, default_value_t = ProtocolName::Official, value_name = "NAME")]
    pub protocol: ProtocolName,
    /// Comma-separated bad-N thresholds, replacing the protocol's.
    #[arg(long, value_name = "LIST")]
    pub thresholds: Option<String>,
    /// Write the full result as JSON (schema in README.md).
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Write per-image metrics as CSV.
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// Skip samples with a missing or unreadable file (counted and reported) instead of failing.
    #[arg(long)]
    pub skip_missing: bool,
    /// Score only part K of N (samples at positions K, K+N, ...), to split a run.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<String>,
    /// Per image, write the KITTI devkit's error map (<id>.error.png) and the prediction's
    /// colour map (<id>.color.png) into DIR.
    #[arg(long, value_name = "DIR")]
    pub error_maps: Option<PathBuf>,
    /// Write an HTML report (DIR/index.html, thumbnails in DIR/thumbs; the maps go to
    /// DIR/maps unless --error-maps says otherwise).
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
    /// Merge the --json results of the shards of one run (every K of N) into the result
    /// the unsharded run gives; takes no dataset or predictions.
    #[arg(long, value_name = "PART.json", num_args = 1.., conflicts_with_all = ["dataset", "root", "pred_dir", "weights", "shard", "error_maps", "save_dir", "protocol", "thresholds", "split", "subset", "pass", "left", "right", "gt", "mask", "skip_missing"])]
    pub merge: Vec<PathBuf>,
}

#[derive(Args, Debug)]
pub struct InfoArgs {
    /// A .safetensors file, a disparity map, an image, or a dataset folder.
    pub path: PathBuf,
    #[command(flatten)]
    pub data: DatasetArgs,
}

fn parse_thresholds(s: &str) -> Result<Vec<f32>> {
    let v: Vec<f32> = s
        .split(',')
        .filter(|p| !p.trim().is_empty())
        .map(|p| p.trim().parse::<f32>().with_context(|| format!("--thresholds: {p:?} is not a number")))
        .collect::<Result<_>>()?;
    if v.is_empty() || v.iter().any(|t| !t.is_finite() || *t < 0.0) {
        bail!("--thresholds: expected non-negative numbers, e.g. 1,2,3");
    }
    Ok(v)
}

fn parse_scale(s: f64) -> Result<f64> {
    if !(s > 0.0 && s <= 1.0) {
        bail!("--scale {s}: expected a factor with 0 < S <= 1");
    }
    Ok(s)
}

fn parse_cloud(z_far: Option<f32>, flying_px: f32) -> Result<crate::depth::CloudOptions> {
    if let Some(z) = z_far {
        if !(z.is_finite() && z > 0.0) {
            bail!("--z-far {z}: expected a positive distance in metres");
        }
    }
    if !(flying_px.is_finite() && flying_px >= 0.0) {
        bail!("--flying-pixels {flying_px}: expected 0 (off) or a positive number of pixels");
    }
    Ok(crate::depth::CloudOptions { z_far, flying_px })
}

fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (k, n) = s.split_once('/').with_context(|| format!("--shard {s:?}: expected K/N, e.g. 0/4"))?;
    let k: usize = k.trim().parse().with_context(|| format!("--shard {s:?}: K is not a number"))?;
    let n: usize = n.trim().parse().with_context(|| format!("--shard {s:?}: N is not a number"))?;
    if n == 0 || k >= n {
        bail!("--shard {s:?}: need 0 <= K < N");
    }
    Ok((k, n))
}

fn run_eval(args: &EvalArgs, quiet: bool) -> Result<()> {
    if !args.merge.is_empty() {
        let result = crate::merge::merge(&args.merge)?;
        return finish_eval(&result, args, &args.merge, quiet);
    }
    let kind = args.data.dataset.context("--dataset is required")?;
    if kind != DatasetKind::Folder && args.data.root.is_none() {
        bail!("--root is required for --dataset {}", kind.name());
    }
    if args.pred_dir.is_some() && args.engine.weights.is_some() {
        bail!("give either --pred-dir (stored predictions) or --weights (run the model), not both");
    }
    if args.save_dir.is_some() && args.pred_dir.is_some() {
        bail!("--save-dir keeps the model's predictions: it needs a model run, not --pred-dir");
    }
    let model = match &args.pred_dir {
        None => Some(eval::ModelRun {
            engine: engine_spec(&args.engine)?,
            max_memory: args.engine.max_memory.as_deref().map(crate::memory::parse_size).transpose()?,
        }),
        Some(_) => None,
    };
    let job = EvalJob {
        kind,
        spec: args.data.spec(),
        protocol: args.protocol,
        thresholds: args.thresholds.as_deref().map(parse_thresholds).transpose()?,
        pred_dir: args.pred_dir.clone().unwrap_or_default(),
        model,
        save_dir: args.save_dir.clone(),
        skip_missing: args.skip_missing,
        shard: args.shard.as_deref().map(parse_shard).transpose()?,
        result_files: args.json.iter().chain(args.csv.iter()).cloned().collect(),
        error_maps: args.error_maps.clone(),
        report_dir: args.report.clone(),
        progress: !quiet,
    };
    let result = eval::run(&job)?;
    for s in &result.skipped {
        if !quiet {
            eprintln!("warning: skipped {}: {}", s.id, s.reason);
        }
    }
    finish_eval(&result, args, &[], quiet)
}

/// Writes what a scored or merged evaluation asked for, then prints the table.
fn finish_eval(result: &eval::Report, args: &EvalArgs, inputs: &[PathBuf], quiet: bool) -> Result<()> {
    eval::write_outputs(result, args.json.as_deref(), args.csv.as_deref(), args.report.as_deref(), inputs)?;
    if let (Some(dir), false) = (&args.report, quiet) {
        eprintln!("report: {}", dir.join("index.html").display());
    }
    stdout(&report::to_table(result))
}

fn run_convert(args: &ConvertArgs, quiet: bool) -> Result<()> {
    let spec = crate::manifest::Spec::shipped(&args.config)?;
    let (output, inputs) = args.files.split_last().context("give CHECKPOINT... OUT")?;
    // The last path is written: a forgotten OUT must not turn a checkpoint into the output.
    if output.extension().is_none_or(|e| !e.eq_ignore_ascii_case("safetensors")) {
        bail!("{}: the output (the last path) must be a .safetensors file", output.display());
    }
    let mut plan = crate::outputs::OutputPlan::new();
    inputs.iter().for_each(|p| plan.input(p));
    plan.output(output)?;
    plan.check()?;
    // Only a file this command wrote may be replaced: anything else there may be a checkpoint.
    if output.exists() {
        let ours = crate::manifest::read_safetensors_header(output)
            .is_ok_and(|h| h.metadata.get("format").is_some_and(|f| f == "stereoflow-weights-1"));
        if !ours {
            bail!("{}: exists and is not a weights file written by `stereoflow convert`; refusing to replace it (is it a checkpoint meant as an input? the output is the last path)", output.display());
        }
    }
    let read = |p: &PathBuf| -> Result<crate::convert::Mapping> {
        if p.as_os_str() == "-" {
            Ok(Default::default())
        } else {
            crate::convert::Mapping::read(p)
        }
    };
    let mappings: Vec<crate::convert::Mapping> = match args.map.len() {
        0 => vec![Default::default(); inputs.len()],
        1 => vec![read(&args.map[0])?; inputs.len()],
        n if n == inputs.len() => args.map.iter().map(read).collect::<Result<_>>()?,
        n => bail!("{n} --map given for {} checkpoints: give one for all, or one per checkpoint in order (`-` for none)", inputs.len()),
    };
    let sources: Vec<crate::convert::Source> =
        inputs.iter().zip(&mappings).map(|(path, mapping)| crate::convert::Source { path, mapping }).collect();
    let dtype = match args.dtype {
        StoredDType::F32 => candle_core::DType::F32,
        StoredDType::F16 => candle_core::DType::F16,
    };
    let done = crate::convert::convert_sources(&sources, output, &spec, dtype)?;
    if !quiet {
        let mut text = format!(
            "{}: {} tensors stored as {} ({:.2} MB), config {}\n{}",
            output.display(),
            done.stored,
            match args.dtype {
                StoredDType::F32 => "f32",
                StoredDType::F16 => "f16",
            },
            done.bytes as f64 / 1e6,
            spec.name,
            done.check.report(20)
        );
        if sources.len() > 1 {
            text += &done.provenance_report();
        } else if done.dropped_by_map > 0 {
            text += &format!("{} tensors dropped by the mapping\n", done.dropped_by_map);
        }
        stdout(&text)?;
    }
    Ok(())
}

pub fn run(cli: Cli) -> Result<()> {
    crate::model::kernels::keep_candle_on_the_pool();
    let mut pool = rayon::ThreadPoolBuilder::new().stack_size(WORKER_STACK_BYTES);
    if let Some(n) = cli.threads {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        // Candle's matmul reads RAYON_NUM_THREADS; the rest uses the global pool.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        pool = pool.num_threads(n);
    }
    // Without --threads an already started pool (a second run in one process) is kept.
    if let Err(e) = pool.build_global() {
        if cli.threads.is_some() {
            return Err(e).context("cannot start the thread pool");
        }
    }
    // The command itself runs on a worker of the pool, so each kernel's parallel loop is
    // split from inside the pool rather than handed over by the main thread, which would
    // sleep and be woken once per loop (thousands per pair; with one thread the two
    // threads then traded the CPU and its caches at every op).
    rayon::scope(|_| dispatch(&cli))
}

/// A pool worker's stack: the main thread's usual 8 MiB, as the commands run there.
const WORKER_STACK_BYTES: usize = 8 << 20;

fn dispatch(cli: &Cli) -> Result<()> {
    match &cli.command {
        Command::Eval(a) => run_eval(a, cli.quiet),
        Command::Infer(a) => run_infer(a, cli.quiet),
        Command::Convert(a) => run_convert(a, cli.quiet),
        Command::Info(a) => stdout(&info::describe(&a.path, a.data.dataset, &a.data.spec())?),
    }
}

/// Prints to standard output. A closed pipe (`stereoflow eval ... | head`) ends the
/// process as it ends other Unix tools, by SIGPIPE, quietly; any other failure
/// (a full disk) is an error.
fn stdout(text: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|_| out.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {
            let _ = signal_hook::low_level::emulate_default_handler(signal_hook::consts::SIGPIPE);
            std::process::exit(141)
        }
        Err(e) => Err(anyhow::anyhow!("standard output: {e}")),
    }
}

/// Entry point of the binary: one-line errors and a non-zero exit.
pub fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    crate::interrupt::install();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
