//! `stereoflow infer`: its options, made into an [`InferJob`].

use anyhow::{bail, Result};
use clap::Args;
use std::path::PathBuf;

use super::dataset::DatasetArgs;
use super::engine::{engine_spec, EngineArgs};
use super::values::parse_shard;
use crate::datasets::pairs::PairSource;
use crate::datasets::DatasetKind;
use crate::infer::InferJob;
use crate::io::DispFormat;

pub const INFER_EXAMPLES: &str = "Examples:
  # one pair with the built-in model: writes im0.pfm and im0.exr here
  stereoflow infer scene/im0.png scene/im1.png
  # converted weights of another config
  stereoflow infer scene/im0.png scene/im1.png \\
      --weights weights/stereoflow-s.safetensors
  # one pair to an exact file
  stereoflow infer im0.png im1.png -o disp.pfm --weights w.safetensors
  # a folder of pairs by globs, every format, with a stage timing summary
  stereoflow infer --left 'scenes/*/im0.png' --right 'scenes/*/im1.png' \\
      -o out --format pfm,exr,png16,npy,color --weights w.safetensors --timings
  # a benchmark, split over two machines, resumable
  stereoflow infer --dataset kitti2015 --root data/kitti2015 -o out/kitti \\
      --shard 0/2 --skip-existing
  # the paper's ablations
  stereoflow infer im0.png im1.png --no-dit            # matcher priors only
  stereoflow infer im0.png im1.png --stage1-only       # stop after stage 1
  # depth and a coloured point cloud from the scene's calibration
  stereoflow infer im0.png im1.png --calib calib.txt \\
      --format pfm,depth-pfm,ply --z-far 20
  # 8 samples: their mean, and their spread as im0.std.pfm
  stereoflow infer im0.png im1.png --samples 8 --format pfm,color
  # a confidence map (im0.conf.pfm); a cloud without the doubtful pixels
  stereoflow infer im0.png im1.png --confidence
  stereoflow infer im0.png im1.png --calib calib.txt --format ply \\
      --min-confidence 0.5
  # a test split in the layout the benchmark's server takes
  stereoflow infer --dataset kitti2015 --root data/kitti2015 \\
      --submission kitti2015 -o sub

Outputs are named by sample id (the left image's path relative to --root, or
to the glob's folder, without extension), so nothing overwrites. --seed N draws
the sampler noise exactly as the PyTorch reference does for the same seed.";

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
    /// 2012 calib/*.txt), or a file with K (9 numbers) on line 1 and the baseline in metres,
    /// optionally followed by doffs in pixels, on line 2. Middlebury and KITTI datasets find
    /// their own (eval's Middlebury protocol also reads ndisp from calib.txt).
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
    #[arg(long, value_enum, default_value_t = crate::engine::samples::Reduce::Mean, value_name = "HOW")]
    pub reduce: crate::engine::samples::Reduce,
    /// Also run the mirrored pair and write a per-pixel confidence (0..1, from left-right
    /// consistency) as <id>.conf.<ext> for each disparity format; one more model run per pair.
    #[arg(long)]
    pub confidence: bool,
    /// Leave out of the disparity (and depth, ply) the pixels whose confidence is below C
    /// (0..1): unknown (+inf) in PFM, EXR, NPY, 0 in PNG16, no point in the cloud.
    /// Implies --confidence.
    #[arg(long, value_name = "C")]
    pub min_confidence: Option<f32>,
    /// Write the layout a benchmark server takes: kitti2015, kitti2012 (disp_0/ and
    /// submission.zip), middlebury (<split>/<scene>/disp0METHOD.pfm, timeMETHOD.txt) or
    /// eth3d (low_res_two_view/<scene>.pfm, <scene>.txt); with --dataset and its test split.
    #[arg(long, value_name = "NAME")]
    pub submission: Option<crate::outputs::submission::Submission>,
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
    /// Run the model on the pair resized by S (0 < S <= 4): below 1 for large images, above
    /// 1 for finer detail at S^2 times the work; the disparity is scaled by 1/S and resized
    /// back, so every output still aligns with the input.
    #[arg(long, default_value_t = 1.0, value_name = "S")]
    pub scale: f64,
    /// Colour map range (default: 2nd-98th percentile of each map).
    #[arg(long, value_name = "D")]
    pub vmin: Option<f32>,
    #[arg(long, value_name = "D")]
    pub vmax: Option<f32>,
}

pub fn run(args: &InferArgs, quiet: bool) -> Result<()> {
    // Dataset options that mean nothing here are refused rather than ignored.
    let d = &args.data;
    if d.gt.is_some() || d.mask.is_some() {
        bail!("--gt and --mask are eval options: infer reads no ground truth");
    }
    if (d.subset.is_some() || d.pass.is_some()) && d.dataset != Some(DatasetKind::SceneFlow) {
        bail!("--subset and --pass apply to --dataset sceneflow");
    }
    if d.split.is_some() && d.dataset.is_none() {
        bail!("--split applies to --dataset");
    }
    let batch = args.list.is_some() || args.data.dataset.is_some() || args.data.left.is_some();
    let source = match (args.pair.as_slice(), batch) {
        ([l, r], false) => PairSource::One { left: l.clone(), right: r.clone() },
        ([], true) => {
            if let Some(list) = &args.list {
                PairSource::List(list.clone())
            } else if let Some(kind) = args.data.dataset {
                let mut spec = args.data.spec();
                // A submission is made from the test split unless --split says otherwise.
                if args.submission.is_some() && spec.split.is_none() {
                    spec.split = crate::datasets::test_split(kind, &spec.root)?;
                }
                PairSource::Dataset(kind, spec)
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
    if let (Some(lo), Some(hi)) = (args.vmin, args.vmax) {
        if lo.partial_cmp(&hi) != Some(std::cmp::Ordering::Less) {
            bail!("--vmin {lo} --vmax {hi}: expected --vmin below --vmax");
        }
    }
    let ply = args.format.iter().flatten().any(|f| *f == DispFormat::Ply);
    if args.z_far.is_some() && !ply {
        bail!("--z-far limits the point cloud: add ply to --format");
    }
    let job = InferJob {
        source,
        output: args.output.clone(),
        formats: args.format.as_ref().map(|fs| {
            fs.iter().fold(Vec::new(), |mut acc, &f| {
                if !acc.contains(&f) {
                    acc.push(f); // a format asked twice is written once
                }
                acc
            })
        }),
        engine: engine_spec(&args.engine)?,
        skip_existing: args.skip_existing,
        shard: args.shard.as_deref().map(parse_shard).transpose()?,
        color: crate::io::ColorRange {
            vmin: args.vmin,
            vmax: args.vmax,
        },
        run: crate::engine::runner::PairRun::new(
            args.scale,
            args.samples,
            args.reduce,
            args.confidence || args.min_confidence.is_some(),
        )
        .map_err(|e| anyhow::anyhow!("--{e}"))?,
        min_confidence: args
            .min_confidence
            .map(|c| {
                if (0.0..=1.0).contains(&c) {
                    Ok(c)
                } else {
                    Err(anyhow::anyhow!(
                        "--min-confidence {c}: expected a confidence from 0 to 1"
                    ))
                }
            })
            .transpose()?,
        max_memory: args
            .engine
            .max_memory
            .as_deref()
            .map(crate::engine::memory::parse_size)
            .transpose()?,
        calib: args.calib.clone(),
        cloud: parse_cloud(args.z_far, args.flying_pixels)?,
        submission: args.submission,
        method: args.method.clone(),
        progress: !quiet,
    };
    let done = crate::infer::run(&job)?;
    if !quiet {
        if done.stale_removed > 0 {
            eprintln!(
                "removed {} temporary file(s) left by an interrupted run",
                done.stale_removed
            );
        }
        eprintln!(
            "{} pair(s) written to {}",
            done.times.pairs,
            done.out_dir.display()
        );
    }
    if args.timings {
        eprint!(
            "weights load {:.3} s\n{}",
            done.load_s,
            done.times.summary()
        );
        if let Some(peak) = crate::engine::memory::peak_rss() {
            eprintln!(
                "peak memory {:.1} MB (estimate for the largest pair {:.1} MB)",
                peak as f64 / 1e6,
                done.largest_estimate as f64 / 1e6
            );
        }
    }
    Ok(())
}

fn parse_cloud(z_far: Option<f32>, flying_px: f32) -> Result<crate::outputs::depth::CloudOptions> {
    if let Some(z) = z_far {
        if !(z.is_finite() && z > 0.0) {
            bail!("--z-far {z}: expected a positive distance in metres");
        }
    }
    if !(flying_px.is_finite() && flying_px >= 0.0) {
        bail!("--flying-pixels {flying_px}: expected 0 (off) or a positive number of pixels");
    }
    Ok(crate::outputs::depth::CloudOptions { z_far, flying_px })
}
