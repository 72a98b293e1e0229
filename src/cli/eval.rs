//! `stereoflow eval`: its options, made into an [`EvalJob`] or a merge of parts.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

use super::dataset::DatasetArgs;
use super::engine::{engine_spec, EngineArgs};
use super::values::parse_shard;
use crate::datasets::DatasetKind;
use crate::eval::{self, EvalJob};
use crate::evaluation::metrics::ProtocolName;
use crate::evaluation::report;
use crate::evaluation::scores::Report;
use crate::io::atomic::is_stdout;
use crate::io::stdout::print as stdout;
use crate::outputs::files::CreatedFolders;

pub const EVAL_EXAMPLES: &str = "Examples:
  # KITTI 2015 as the official devkit scores it (D1-bg/fg/all, noc and all)
  stereoflow eval --dataset kitti2015 --root data/kitti2015 \\
      --pred-dir out/kitti2015 --json k15.json
  # the same predictions as IGEV-Stereo's script scores them (>3 px, gt < 192)
  stereoflow eval --dataset kitti2015 --root data/kitti2015 \\
      --pred-dir out/kitti2015 --protocol igev
  # Middlebury half resolution; predictions at H or Q upsampled as the SDK does
  stereoflow eval --dataset middlebury --root data/MiddEval3 --split H \\
      --pred-dir out/mb
  # Scene Flow, RAFT-Stereo's 400-image subset
  stereoflow eval --dataset sceneflow --root data/sceneflow --pred-dir out/sf \\
      --protocol raft
  # any folder of pairs, by glob patterns
  stereoflow eval --dataset folder --root data/mine \\
      --left 'data/mine/*/left.png' --right 'data/mine/*/right.png' \\
      --gt 'data/mine/*/disp.pfm' --pred-dir out/mine --csv mine.csv
  # run the model (built-in, or --weights FILE) and score it in one pass
  stereoflow eval --dataset middlebury --root data/MiddEval3 --split Q \\
      --save-dir out/mbq
  # split a run over two machines, then merge the parts into the whole result
  stereoflow eval --dataset eth3d --root data/eth3d --pred-dir out/eth3d \\
      --shard 0/2 --json part0.json
  stereoflow eval --merge part0.json part1.json --json eth3d.json
  # KITTI devkit error maps and an HTML report, worst images first
  stereoflow eval --dataset kitti2015 --root data/kitti2015 \\
      --pred-dir out/kitti --report report/

Predictions are read from PRED_DIR/<sample id>.{pfm,exr,png,npy}, where the
sample id is the left image's path relative to --root without extension;
without --pred-dir the model runs on every sample.";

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
    /// When the model runs: the pair resized by S (0 < S <= 4), as `infer --scale`; the
    /// disparity is brought back to the ground truth's size and pixels.
    #[arg(long, default_value_t = 1.0, value_name = "S")]
    pub scale: f64,
    /// When the model runs: N sampler runs per pair; their mean is scored and their spread
    /// gives the uncertainty metrics (AUSE, as for `infer --samples` spread files).
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub samples: usize,
    /// When the model runs: also run the mirrored pair and score the left-right confidence
    /// (conf_ause, conf_auroc, ..., as for `infer --confidence` files).
    #[arg(long)]
    pub confidence: bool,
    /// When the model runs: print wall time per stage after the run.
    #[arg(long)]
    pub timings: bool,
    /// When the model runs (no --pred-dir): keep its predictions as DIR/<sample id>.pfm.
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
    #[arg(long, value_name = "PART.json", num_args = 1.., conflicts_with_all = ["dataset", "root", "pred_dir", "weights", "shard", "error_maps", "save_dir", "protocol", "thresholds", "split", "subset", "pass", "left", "right", "gt", "mask", "skip_missing", "scale", "samples", "timings"])]
    pub merge: Vec<PathBuf>,
}

fn parse_thresholds(s: &str) -> Result<Vec<f32>> {
    let v: Vec<f32> = s
        .split(',')
        .filter(|p| !p.trim().is_empty())
        .map(|p| {
            p.trim()
                .parse::<f32>()
                .with_context(|| format!("--thresholds: {p:?} is not a number"))
        })
        .collect::<Result<_>>()?;
    if v.is_empty() || v.iter().any(|t| !t.is_finite() || *t < 0.0) {
        bail!("--thresholds: expected non-negative numbers, e.g. 1,2,3");
    }
    Ok(v)
}

pub fn run(args: &EvalArgs, quiet: bool) -> Result<()> {
    // Folders the result files need are made on the way; a failure removes them again.
    let parent = |p: &PathBuf| p.parent().map(Path::to_path_buf).unwrap_or_default();
    let folders: Vec<PathBuf> = args
        .json
        .iter()
        .chain(&args.csv)
        .map(parent)
        .chain(args.report.iter().cloned())
        .chain(args.error_maps.iter().cloned())
        .chain(args.save_dir.iter().cloned())
        .collect();
    let created = CreatedFolders::before(folders.iter().map(PathBuf::as_path));
    run_and_write(args, quiet)?;
    created.keep();
    Ok(())
}

fn run_and_write(args: &EvalArgs, quiet: bool) -> Result<()> {
    if !args.merge.is_empty() {
        let result = crate::evaluation::merge::merge(&args.merge)?;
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
    let model_only = args.scale != 1.0 || args.samples != 1 || args.timings || args.confidence;
    if args.pred_dir.is_some() && model_only {
        bail!("--scale, --samples, --confidence and --timings apply to a model run, not to --pred-dir (which scores the <id>.std.<ext> and <id>.conf.<ext> files beside the predictions)");
    }
    let run = crate::engine::runner::PairRun::new(
        args.scale,
        args.samples,
        crate::engine::samples::Reduce::Mean,
        args.confidence,
    )
    .map_err(|e| anyhow::anyhow!("--{e}"))?;
    let model = match &args.pred_dir {
        None => Some(eval::ModelRun {
            run,
            engine: engine_spec(&args.engine)?,
            max_memory: args
                .engine
                .max_memory
                .as_deref()
                .map(crate::engine::memory::parse_size)
                .transpose()?,
        }),
        Some(_) => None,
    };
    let job = EvalJob {
        kind,
        spec: args.data.spec(),
        protocol: args.protocol,
        thresholds: args
            .thresholds
            .as_deref()
            .map(parse_thresholds)
            .transpose()?,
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
    let (result, times) = eval::run_timed(&job)?;
    if args.timings {
        eprint!("{}", times.summary());
    }
    for s in &result.skipped {
        if !quiet {
            eprintln!("warning: skipped {}: {}", s.id, s.reason);
        }
    }
    finish_eval(&result, args, &[], quiet)
}

/// Writes what a scored or merged evaluation asked for, then prints the table.
fn finish_eval(result: &Report, args: &EvalArgs, inputs: &[PathBuf], quiet: bool) -> Result<()> {
    eval::write_outputs(
        result,
        args.json.as_deref(),
        args.csv.as_deref(),
        args.report.as_deref(),
        inputs,
    )?;
    if let (Some(dir), false) = (&args.report, quiet) {
        eprintln!("report: {}", dir.join("index.html").display());
    }
    let table = report::table::to_table(result);
    // With a result file on standard output the table goes to standard error.
    let stdout_taken = args.json.iter().chain(&args.csv).any(|p| is_stdout(p));
    if stdout_taken {
        if !quiet {
            eprint!("{table}");
        }
        Ok(())
    } else {
        stdout(&table)
    }
}
