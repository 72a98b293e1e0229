//! Scoring stored predictions against a dataset's ground truth.

use crate::datasets::{self, middlebury::Calib, DatasetKind, DatasetSpec, Sample};
use crate::engine::runner::StageTimes;
use crate::evaluation::error_map::{self, Rgb};
use crate::evaluation::metrics::protocol::Validity;
use crate::evaluation::metrics::{
    self, kitti, middlebury as mb, uncertainty, InvalidPolicy, MetricSet, PixelRule, Prepared,
    Protocol, ProtocolName, Region,
};
use crate::evaluation::scores::{
    assemble, region_metrics, ImageScore, Pictures, RegionScore, Report, Skipped,
};
use crate::io::{self, image_file::image_size, DisparityMap};
use crate::outputs::plan::OutputPlan;
use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Extensions searched for a prediction, in order.
pub const PRED_EXTENSIONS: [&str; 4] = ["pfm", "exr", "png", "npy"];

/// Where the prediction of `sample` is stored: PRED_DIR/<id>.<ext>.
pub fn find_prediction(pred_dir: &Path, sample: &Sample) -> Result<PathBuf> {
    for ext in PRED_EXTENSIONS {
        let p = pred_dir.join(format!("{}.{ext}", sample.id));
        if p.is_file() {
            return Ok(p);
        }
    }
    bail!(
        "{}: prediction not found (looked for .{})",
        pred_dir.join(&sample.id).display(),
        PRED_EXTENSIONS.join(", .")
    )
}

fn read_mask(path: &Path, size: (usize, usize)) -> Result<Vec<u8>> {
    let img = io::image_file::decode_image(path)?.to_luma8();
    let (w, h) = img.dimensions();
    if (w as usize, h as usize) != size {
        bail!(
            "{}: mask is {w}x{h}, the ground truth is {}x{}",
            path.display(),
            size.0,
            size.1
        );
    }
    Ok(img.into_raw())
}

fn check_size(path: &Path, got: (usize, usize), want: (usize, usize), what: &Path) -> Result<()> {
    if got != want {
        bail!(
            "{}: size {}x{} does not match {} ({}x{})",
            path.display(),
            got.0,
            got.1,
            what.display(),
            want.0,
            want.1
        );
    }
    Ok(())
}

fn is_valid(v: Validity, d: f32, width: usize) -> bool {
    match v {
        Validity::Finite => d.is_finite(),
        Validity::NonNegative => kitti::is_valid(d),
        Validity::NotInfinite => !d.is_nan() && d != f32::INFINITY,
        Validity::WithinWidth => d.is_finite() && d.abs() <= width as f32,
    }
}

/// One frame's ground truth and what its protocol needs besides the prediction, in memory:
/// what [`score_frame`] scores a prediction against (the Python `metrics` builds it from
/// arrays, `eval` from a sample's files with [`Frame::read`]).
#[derive(Clone, Debug)]
pub struct Frame {
    pub gt: DisparityMap,
    /// A separate non-occluded ground truth (KITTI's disp_noc).
    pub gt_noc: Option<DisparityMap>,
    /// Non-occlusion mask at the ground truth's size, 255 = non-occluded (Middlebury, ETH3D).
    pub mask_noc: Option<Vec<u8>>,
    /// KITTI 2015 object map at the ground truth's size: 0 background, > 0 foreground.
    pub obj_map: Option<Vec<u8>>,
    /// Middlebury's `ndisp` (the official protocol clamps predictions to [0, ndisp]).
    pub ndisp: Option<f32>,
    /// Middlebury's `isint` (the official protocol rounds predictions of such scenes).
    pub isint: bool,
}

impl Frame {
    /// Ground truth alone.
    pub fn new(gt: DisparityMap) -> Frame {
        Frame {
            gt,
            gt_noc: None,
            mask_noc: None,
            obj_map: None,
            ndisp: None,
            isint: false,
        }
    }

    /// Reads what `protocol` needs of `sample`, checking that the views and every map agree
    /// in size.
    pub fn read(sample: &Sample, protocol: &Protocol) -> Result<Frame> {
        let gt_path = sample
            .gt
            .as_ref()
            .with_context(|| format!("sample {}: no ground truth in this dataset", sample.id))?;
        let gt = io::read_disparity(gt_path)?;
        let size = gt.size();
        // The views must agree with each other and with the ground truth.
        let left_size = image_size(&sample.left)?;
        check_size(
            &sample.right,
            image_size(&sample.right)?,
            left_size,
            &sample.left,
        )?;
        check_size(gt_path, size, left_size, &sample.left)?;
        let noc = protocol.regions.contains(&Region::Noc);
        let gt_noc = match &sample.gt_noc {
            Some(p) if noc => {
                let m = io::read_disparity(p)?;
                check_size(p, m.size(), size, gt_path)?;
                Some(m)
            }
            _ => None,
        };
        let mask_noc = match &sample.mask_noc {
            Some(p) if noc => Some(read_mask(p, size)?),
            _ => None,
        };
        let obj_map = match &sample.obj_map {
            Some(p) if protocol.invalid == InvalidPolicy::FillBackground => {
                Some(read_mask(p, size)?)
            }
            _ => None,
        };
        let ndisp = if protocol.clamp_to_ndisp {
            let calib = sample
                .calib
                .as_ref()
                .with_context(|| format!("sample {}: no calib.txt for ndisp", sample.id))?;
            let ndisp = Calib::read(calib)?
                .ndisp()
                .with_context(|| format!("{}: cannot use", calib.display()))?;
            Some(ndisp as f32)
        } else {
            None
        };
        let isint = protocol.round_if_isint && scene_is_integer(sample)?;
        Ok(Frame {
            gt,
            gt_noc,
            mask_noc,
            obj_map,
            ndisp,
            isint,
        })
    }
}

/// What a per-pixel map beside a prediction says about its errors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RankingKind {
    /// Larger is less sure: the samples' spread (`<id>.std.<ext>`).
    Spread,
    /// Larger is surer: a confidence (`<id>.conf.<ext>`).
    Confidence,
}

impl RankingKind {
    pub const ALL: [RankingKind; 2] = [RankingKind::Spread, RankingKind::Confidence];

    /// The tag in the file name beside a prediction (X.std.EXT, X.conf.EXT), as infer
    /// names those files.
    pub fn tag(self) -> &'static str {
        match self {
            RankingKind::Spread => crate::outputs::files::SPREAD_TAG,
            RankingKind::Confidence => crate::outputs::files::CONFIDENCE_TAG,
        }
    }

    /// Prefix of its metric keys: `ause`, `auroc`, ... for the spread, `conf_ause`, ... for
    /// the confidence.
    fn key_prefix(self) -> &'static str {
        match self {
            RankingKind::Spread => "",
            RankingKind::Confidence => "conf_",
        }
    }
}

/// A map that ranks a prediction's pixels from surest to least sure, scored by AUSE and
/// AUROC against the true errors.
pub struct Ranking {
    pub kind: RankingKind,
    pub map: DisparityMap,
    /// Names the map in errors.
    pub path: PathBuf,
}

/// Scores one sample whose prediction is `pred_map` (already read). With
/// `pictures`, also draws its error map and the colour map of the prediction.
pub fn score_sample(
    sample: &Sample,
    pred_map: DisparityMap,
    pred_path: &Path,
    protocol: &Protocol,
    pictures: bool,
    rankings: Vec<Ranking>,
) -> Result<(ImageScore, Option<(Rgb, Rgb)>)> {
    let frame = Frame::read(sample, protocol)?;
    let gt_path = sample.gt.as_deref().unwrap_or(Path::new("ground truth"));
    let (mut score, drawn) = score_frame(
        &frame, pred_map, pred_path, gt_path, protocol, pictures, rankings,
    )?;
    score.id = sample.id.clone();
    Ok((score, drawn))
}

/// Scores the prediction `pred_map` of `frame` under `protocol` (the image's id is left
/// empty). `pred_path` and `gt_path` name the maps in errors.
pub fn score_frame(
    frame: &Frame,
    pred_map: DisparityMap,
    pred_path: &Path,
    gt_path: &Path,
    protocol: &Protocol,
    pictures: bool,
    rankings: Vec<Ranking>,
) -> Result<(ImageScore, Option<(Rgb, Rgb)>)> {
    let gt = &frame.gt;
    let size = gt.size();
    let mut pred = pred_map;
    let mut rankings = rankings;
    for r in &rankings {
        check_size(&r.path, r.map.size(), pred.size(), pred_path)?;
    }
    if protocol.upsample_lower_res {
        let k = mb::resolution_factor(pred.size(), size)
            .with_context(|| format!("{}: wrong size", pred_path.display()))?;
        pred = mb::upsample_nearest(&pred, k);
        for r in &mut rankings {
            r.map = mb::upsample_nearest(&r.map, k); // each pixel's rank goes with its disparity
        }
    } else {
        check_size(pred_path, pred.size(), size, gt_path)?;
    }
    for (name, m) in [("mask", &frame.mask_noc), ("object map", &frame.obj_map)] {
        if m.as_ref().is_some_and(|m| m.len() != gt.data.len()) {
            bail!(
                "{}: the {name} is not at the ground truth's size",
                gt_path.display()
            );
        }
    }
    if let Some(noc) = &frame.gt_noc {
        check_size(gt_path, noc.size(), size, gt_path)?;
    }
    let valid: Vec<bool> = pred
        .data
        .iter()
        .map(|&d| is_valid(protocol.validity, d, size.0))
        .collect();
    if protocol.clamp_to_ndisp {
        let ndisp = frame.ndisp.with_context(|| {
            format!(
                "{}: the protocol clamps to ndisp, and none is given",
                gt_path.display()
            )
        })?;
        for (d, &ok) in pred.data.iter_mut().zip(&valid) {
            if ok {
                *d = d.clamp(0.0, ndisp);
            }
        }
    }
    if protocol.round_if_isint && frame.isint {
        // After clamping, as runeval's rounddisp does; f32::round is C's round (half away from zero).
        for (d, &ok) in pred.data.iter_mut().zip(&valid) {
            if ok {
                *d = d.round();
            }
        }
    }
    let fill = protocol.invalid == InvalidPolicy::FillBackground;
    let (main, original) = if fill {
        // Every pixel has a value after interpolation (or -1 if none had one).
        let filled = Prepared {
            values: kitti::interpolate_background(&pred),
            valid: vec![true; valid.len()],
        };
        let made = Prepared {
            values: pred,
            valid,
        };
        (filled, Some(made))
    } else {
        let made = Prepared {
            values: pred,
            valid,
        };
        (made, None)
    };

    let obj_map = frame.obj_map.as_deref().filter(|_| fill);
    let noc_gt: Option<std::borrow::Cow<DisparityMap>> = match (&frame.gt_noc, &frame.mask_noc) {
        (Some(noc), _) if protocol.regions.contains(&Region::Noc) => {
            Some(std::borrow::Cow::Borrowed(noc))
        }
        (_, Some(m)) if protocol.regions.contains(&Region::Noc) => {
            let data = gt
                .data
                .iter()
                .zip(m)
                .map(|(&g, &mv)| if mv == 255 { g } else { f32::INFINITY })
                .collect();
            Some(std::borrow::Cow::Owned(DisparityMap::new(
                size.0, size.1, data,
            )))
        }
        _ => None, // this dataset has no occlusion information
    };
    let drawn = pictures.then(|| {
        (
            error_map::error_image(gt, noc_gt.as_deref(), &main.values, &main.valid),
            error_map::prediction_image(&main.values, &main.valid, gt),
        )
    });
    let rule = protocol.pixel_rule();
    // The masks are scored side by side (a frame's all and noc: two passes over its pixels).
    let regions: Vec<RegionScore> = protocol
        .regions
        .par_iter()
        .filter_map(|&region| {
            let region_gt = match region {
                Region::All => gt,
                Region::Noc => match &noc_gt {
                    Some(noc) => noc.as_ref(),
                    None => return None,
                },
            };
            let acc = metrics::score(region_gt, &main, obj_map, &rule);
            let est = original
                .as_ref()
                .map(|o| metrics::score(region_gt, o, obj_map, &rule));
            let mut metrics = region_metrics(&acc, est.as_ref(), &rule, protocol);
            if let Some(m) = metrics.as_mut() {
                // Over the prediction as made (before any filling of its holes).
                let made = original.as_ref().unwrap_or(&main);
                for r in &rankings {
                    m.extend(uncertainty_metrics(
                        region_gt,
                        &made.values,
                        &made.valid,
                        r,
                        &rule,
                    ));
                }
            }
            let mut acc = acc;
            acc.errors = Vec::new(); // only needed for this image's quantiles
            Some(RegionScore {
                region,
                acc,
                est,
                metrics,
            })
        })
        .collect();
    Ok((
        ImageScore {
            id: String::new(),
            index: 0,
            regions,
            pictures: None,
        },
        drawn,
    ))
}

/// How well `ranking` orders the errors, over the pixels with ground truth (under the
/// rule's filter), a valid prediction and a finite ranking value: AUSE (against the oracle
/// and a random ranking), AUROC for "error > 2 px" and Spearman's correlation with the
/// error (negative for a confidence that informs). Keys carry the kind's prefix.
fn uncertainty_metrics(
    gt: &DisparityMap,
    pred: &DisparityMap,
    valid: &[bool],
    ranking: &Ranking,
    rule: &PixelRule,
) -> MetricSet {
    let (mut errors, mut values) = (Vec::new(), Vec::new());
    for i in 0..gt.data.len() {
        let (g, v) = (gt.data[i], ranking.map.data[i]);
        if g.is_finite() && rule.gt_max.is_none_or(|m| g.abs() < m) && valid[i] && v.is_finite() {
            errors.push((pred.data[i] - g).abs());
            values.push(v);
        }
    }
    if errors.is_empty() {
        return Vec::new();
    }
    // AUSE and AUROC rank by doubt: a confidence's order reversed.
    let doubt: std::borrow::Cow<[f32]> = match ranking.kind {
        RankingKind::Spread => values.as_slice().into(),
        RankingKind::Confidence => values.iter().map(|c| -c).collect::<Vec<_>>().into(),
    };
    let (ause, ause_random) = uncertainty::ause(&errors, &doubt);
    let key = |k: &str| format!("{}{k}", ranking.kind.key_prefix());
    let mut out = vec![
        (key("ause"), ause),
        (key("ause_random"), ause_random),
        (key("spearman"), uncertainty::spearman(&values, &errors)),
    ];
    if let Some(auroc) = uncertainty::auroc(&errors, &doubt, uncertainty::AUROC_ERROR_PX) {
        out.push((key("auroc"), auroc));
    }
    out
}

/// The map of `kind` beside a prediction: X.std.EXT or X.conf.EXT for X.EXT.
pub fn ranking_path(pred: &Path, kind: RankingKind) -> Option<PathBuf> {
    let ext = pred.extension()?.to_str()?;
    Some(crate::outputs::plan::side_path(
        pred,
        &format!(".{ext}"),
        kind.tag(),
    ))
}

/// Whether the scene's calib.txt says its disparities are integers (isint=1).
fn scene_is_integer(sample: &Sample) -> Result<bool> {
    let Some(calib) = &sample.calib else {
        return Ok(false);
    };
    Ok(Calib::read(calib)?
        .number("isint")?
        .is_some_and(|v| v == 1.0))
}

/// The model `eval` runs on every sample when there are no stored predictions.
#[derive(Clone, Debug)]
pub struct ModelRun {
    pub engine: crate::engine::runner::EngineSpec,
    /// Memory a pair may use, in bytes (None: what the machine has available).
    pub max_memory: Option<u64>,
    /// The model's work per pair: the scale; the samples (their mean is scored, their
    /// spread ranks the pixels); the confidence (it ranks them too).
    pub run: crate::engine::runner::PairRun,
}

/// Everything `eval` needs besides the dataset listing.
pub struct EvalJob {
    pub kind: DatasetKind,
    pub spec: DatasetSpec,
    pub protocol: ProtocolName,
    pub thresholds: Option<Vec<f32>>,
    /// Stored predictions, used when there is no `model`.
    pub pred_dir: PathBuf,
    /// Runs a model per sample instead of reading `pred_dir`.
    pub model: Option<ModelRun>,
    /// With a model: where to keep its predictions (PFM, by sample id).
    pub save_dir: Option<PathBuf>,
    pub skip_missing: bool,
    /// (index, count): score only samples with position % count == index.
    pub shard: Option<(usize, usize)>,
    /// Where the results will be written (JSON, CSV): checked before scoring starts.
    pub result_files: Vec<PathBuf>,
    /// Where each image's error map and prediction colour map go (--error-maps).
    pub error_maps: Option<PathBuf>,
    /// The HTML report's folder (--report); it takes the maps too when there is no `error_maps`.
    pub report_dir: Option<PathBuf>,
    pub progress: bool,
}

impl EvalJob {
    /// The folder the pictures are written to, if any are wanted.
    pub fn maps_dir(&self) -> Option<PathBuf> {
        self.error_maps
            .clone()
            .or_else(|| self.report_dir.as_ref().map(|d| d.join("maps")))
    }
}

/// The error map and colour map file names of a sample under `dir`.
pub fn picture_paths(dir: &Path, id: &str) -> Result<(PathBuf, PathBuf)> {
    Ok((
        crate::outputs::plan::output_path(dir, id, ".error.png")?,
        crate::outputs::plan::output_path(dir, id, ".color.png")?,
    ))
}

/// Writes the JSON and CSV results together: both are in place, or neither is touched.
pub fn write_results(report: &Report, json: Option<&Path>, csv: Option<&Path>) -> Result<()> {
    let json_text = json
        .map(|_| {
            serde_json::to_string_pretty(&crate::evaluation::report::json::to_json(report))
                .map(|t| t + "\n")
        })
        .transpose()?;
    let csv_text = csv.map(|_| crate::evaluation::report::csv::to_csv(report));
    let mut files: Vec<(&Path, &[u8])> = Vec::new();
    if let (Some(p), Some(t)) = (json, &json_text) {
        files.push((p, t.as_bytes()));
    }
    if let (Some(p), Some(t)) = (csv, &csv_text) {
        files.push((p, t.as_bytes()));
    }
    io::atomic::write_all_atomic(&files)
}

/// Writes the results (JSON and CSV together) and the HTML report, after checking
/// that none of them replaces one of `inputs` (a merge's parts) or another output.
pub fn write_outputs(
    report: &Report,
    json: Option<&Path>,
    csv: Option<&Path>,
    report_dir: Option<&Path>,
    inputs: &[PathBuf],
) -> Result<()> {
    let mut plan = OutputPlan::new();
    inputs.iter().for_each(|p| plan.input(p));
    for im in &report.images {
        if let Some(p) = &im.pictures {
            [&p.left, &p.error, &p.color]
                .into_iter()
                .for_each(|f| plan.input(f));
        }
    }
    for p in json.iter().chain(csv.iter()) {
        plan.output(p)?;
    }
    if let Some(dir) = report_dir {
        let ids: Vec<&str> = report.images.iter().map(|im| im.id.as_str()).collect();
        for p in crate::evaluation::report::html::planned_files(dir, &ids)? {
            plan.output(&p)?;
        }
    }
    plan.check()?;
    write_results(report, json, csv)?;
    if let Some(dir) = report_dir {
        crate::evaluation::report::html::write(report, dir)?;
    }
    Ok(())
}

/// Lists the dataset, scores every prediction in parallel and summarises.
pub fn run(job: &EvalJob) -> Result<Report> {
    run_timed(job).map(|(report, _)| report)
}

/// [`run`], with the model's stage times (all zero for stored predictions).
pub fn run_timed(job: &EvalJob) -> Result<(Report, StageTimes)> {
    // The listing takes the protocol's default subset; the protocol itself needs the split
    // the listing found.
    let mut spec = job.spec.clone();
    spec.subset
        .get_or_insert_with(|| job.protocol.sceneflow_subset().into());
    let listing = datasets::list(job.kind, &spec)?;
    let mut protocol = Protocol::new(job.kind, job.protocol, listing.split_factor)?;
    if let Some(t) = &job.thresholds {
        protocol = protocol.with_thresholds(t.clone());
    }
    if job.model.is_none() && !job.pred_dir.is_dir() {
        bail!("{}: prediction folder not found", job.pred_dir.display());
    }
    if let Some(s) = listing.samples.iter().find(|s| s.gt.is_none()) {
        bail!(
            "sample {}: no ground truth to score against ({})",
            s.id,
            if job.kind == DatasetKind::Folder {
                "give --gt GLOB"
            } else {
                "a test split: `infer --submission` writes it for the benchmark's server"
            }
        );
    }
    let listed = listing.samples.len();
    let fingerprint = datasets::listing_fingerprint(&listing.samples);
    let samples =
        datasets::take_shard(listing.samples.into_iter().enumerate().collect(), job.shard);
    let mut skipped = Vec::new();
    // Missing files are found up front, so a run does not fail at image 190 of 200.
    let mut present: Vec<(usize, Sample)> = Vec::with_capacity(samples.len());
    for (index, s) in samples {
        let missing = s
            .first_missing_file()
            .cloned()
            .map(|p| format!("{}: file not found", p.display()));
        match missing {
            Some(reason) if job.skip_missing => skipped.push(Skipped {
                index,
                id: s.id.clone(),
                reason,
            }),
            Some(reason) => bail!(
                "{reason} (sample {}); --skip-missing skips such samples",
                s.id
            ),
            None => present.push((index, s)),
        }
    }
    // Result files and saved predictions: distinct, and never over a file the run reads.
    // Every file the run reads is an input: the samples' files, the predictions and their
    // spread files, the weights and noise of a model run.
    let mut plan = OutputPlan::new();
    for (_, s) in &present {
        s.files().for_each(|f| plan.input(f));
        if job.model.is_none() {
            if let Ok(pred) = find_prediction(&job.pred_dir, s) {
                for kind in RankingKind::ALL {
                    ranking_path(&pred, kind).iter().for_each(|p| plan.input(p));
                }
                plan.input(&pred);
            }
        }
    }
    if let Some(m) = &job.model {
        m.engine
            .input_files()
            .into_iter()
            .for_each(|p| plan.input(p));
    }
    for p in &job.result_files {
        plan.output(p)?;
    }
    if let (Some(_), Some(dir)) = (&job.model, &job.save_dir) {
        for (_, s) in &present {
            plan.output_in(dir, &crate::outputs::plan::output_path(dir, &s.id, ".pfm")?)?;
        }
    }
    let maps_dir = job.maps_dir();
    if let Some(dir) = &maps_dir {
        for (_, s) in &present {
            let (error, color) = picture_paths(dir, &s.id)?;
            plan.output_in(dir, &error)?;
            plan.output_in(dir, &color)?;
        }
    }
    if let Some(dir) = &job.report_dir {
        let ids: Vec<&str> = present.iter().map(|(_, s)| s.id.as_str()).collect();
        for p in crate::evaluation::report::html::planned_files(dir, &ids)? {
            plan.output_in(dir, &p)?;
        }
    }
    plan.check()?;
    // The model loads once the run is known to be well formed.
    let engine = job.model.as_ref().map(|m| m.engine.load()).transpose()?;
    let budget = crate::engine::runner::Budget::new(job.model.as_ref().and_then(|m| m.max_memory))?;
    if let (Some(_), Some(dir)) = (&engine, &job.save_dir) {
        crate::outputs::files::prepare_output_dir(dir)?;
    }
    let times = std::sync::Mutex::new(StageTimes::default());
    // The model's maps of a sample: the disparity, and the spread and confidence if asked.
    let predict = |s: &Sample,
                   engine: &crate::engine::runner::Engine,
                   model: &ModelRun|
     -> Result<crate::engine::runner::PairMaps> {
        let size = image_size(&s.left)?;
        model.run.check(&budget, engine, size, &s.left)?;
        let t = std::time::Instant::now();
        let (l, r) = io::read_pair(&s.left, &s.right)?;
        let mut t_run = StageTimes {
            read: t.elapsed().as_secs_f64(),
            pairs: 1,
            ..Default::default()
        };
        let maps = crate::engine::runner::run_pair(engine, l, r, &model.run, &mut t_run)?;
        times
            .lock()
            .map_err(|_| anyhow::anyhow!("timing lock poisoned"))?
            .add(&t_run);
        Ok(maps)
    };
    crate::interrupt::counting(if engine.is_some() {
        "prediction(s)"
    } else {
        "result file(s)"
    });
    let bar = crate::progress::bar(
        present.len() as u64,
        if engine.is_some() {
            "inferring"
        } else {
            "scoring"
        },
        job.progress,
    );
    let stale_rankings = std::sync::atomic::AtomicUsize::new(0);
    let one = |index: usize, s: &Sample| -> Result<ImageScore> {
        let (map, path, made) = match (&engine, &job.model) {
            (Some(engine), Some(run)) => {
                let maps = predict(s, engine, run)?;
                let path = match &job.save_dir {
                    Some(dir) => {
                        let p = crate::outputs::plan::output_path(dir, &s.id, ".pfm")?;
                        io::pfm::write_pfm(&p, &maps.disparity)?;
                        crate::interrupt::done_one();
                        p
                    }
                    None => PathBuf::from(format!("<prediction of {}>", s.id)),
                };
                let made = [
                    (RankingKind::Spread, maps.std),
                    (RankingKind::Confidence, maps.confidence),
                ];
                (maps.disparity, path, Some(made))
            }
            _ => {
                let p = find_prediction(&job.pred_dir, s)?;
                (io::read_disparity(&p)?, p, None)
            }
        };
        // The model run here ranks with what it made. Stored predictions with the maps written
        // beside them (infer writes those after the disparity), none older than the prediction.
        let mut rankings = Vec::new();
        match made {
            Some(made) => {
                for (kind, map) in made {
                    if let Some(map) = map {
                        let path = PathBuf::from(format!("<{} of {}>", kind.tag(), s.id));
                        rankings.push(Ranking { kind, map, path });
                    }
                }
            }
            None => {
                let modified = |f: &Path| std::fs::metadata(f).and_then(|m| m.modified()).ok();
                for kind in RankingKind::ALL {
                    let Some(side) = ranking_path(&path, kind).filter(|p| p.is_file()) else {
                        continue;
                    };
                    if !matches!((modified(&side), modified(&path)), (Some(a), Some(b)) if a >= b) {
                        stale_rankings.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        continue;
                    }
                    let map = io::read_disparity(&side)?;
                    rankings.push(Ranking {
                        kind,
                        map,
                        path: side,
                    });
                }
            }
        }
        let (mut score, drawn) =
            score_sample(s, map, &path, &protocol, maps_dir.is_some(), rankings)?;
        score.index = index;
        if let (Some(dir), Some((error, color))) = (&maps_dir, drawn) {
            let (error_path, color_path) = picture_paths(dir, &s.id)?;
            error_map::write_png(&error_path, &error)?;
            error_map::write_png(&color_path, &color)?;
            score.pictures = Some(Pictures {
                left: absolute(&s.left),
                error: absolute(&error_path),
                color: absolute(&color_path),
            });
        }
        bar.inc(1);
        Ok(score)
    };
    // Stored predictions stream through all cores; a model already uses them
    // all per sample, so samples then go one at a time (bounded memory).
    let results: Vec<(usize, String, Result<ImageScore>)> = if engine.is_some() {
        present
            .iter()
            .map(|(i, s)| (*i, s.id.clone(), one(*i, s)))
            .collect()
    } else {
        present
            .par_iter()
            .map(|(i, s)| (*i, s.id.clone(), one(*i, s)))
            .collect()
    };
    bar.finish_and_clear();
    let stale = stale_rankings.into_inner();
    if stale > 0 && job.progress {
        eprintln!("warning: {stale} spread or confidence file(s) (<id>.std.<ext>, <id>.conf.<ext>) older than their prediction were ignored");
    }
    let mut images = Vec::with_capacity(results.len());
    for (index, id, r) in results {
        match r {
            Ok(score) => images.push(score),
            Err(e) if job.skip_missing => skipped.push(Skipped {
                index,
                id,
                reason: format!("{e:#}"),
            }),
            Err(e) => return Err(e),
        }
    }
    let shard = job.shard.filter(|&(_, n)| n > 1);
    // A shard may hold nothing scorable (more shards than samples): it is still a part to merge.
    if images.is_empty() && shard.is_none() {
        bail!("no sample could be scored ({} skipped)", skipped.len());
    }
    let report = assemble(
        job.kind,
        protocol,
        listing.notes,
        images,
        skipped,
        shard,
        listed,
        listing.split_factor,
        fingerprint,
    );
    let times = times
        .into_inner()
        .map_err(|_| anyhow::anyhow!("timing lock poisoned"))?;
    Ok((report, times))
}

fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}
