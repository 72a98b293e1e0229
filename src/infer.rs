//! `stereoflow infer`: the engine over one pair, a folder, a list or a
//! benchmark, writing each disparity in the requested formats.

use crate::datasets::{
    self,
    pairs::{Pair, PairSource},
};
use crate::engine::runner::{run_pair, Budget, EngineSpec, PairRun, StageTimes};
use crate::io::{self, ColorRange, DispFormat};
use crate::outputs::depth::{Camera, CloudOptions};
use crate::outputs::files::{
    prepare_output_dir, remove_empty_tree, write_outputs, Layer, Made, Scene, Target,
};
use crate::outputs::plan::OutputPlan;
use crate::outputs::submission::Submission;
use anyhow::{bail, Result};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything `infer` needs: what to run, where to write, how to run it.
#[derive(Clone, Debug)]
pub struct InferJob {
    pub source: PairSource,
    /// Output folder; for one pair also an exact file whose extension names the format.
    pub output: Option<PathBuf>,
    /// None: pfm and exr (or the exact file's format).
    pub formats: Option<Vec<DispFormat>>,
    pub engine: EngineSpec,
    pub skip_existing: bool,
    pub shard: Option<(usize, usize)>,
    pub color: ColorRange,
    /// The model's work per pair: `--scale` (the disparity is divided by S and resized
    /// back, so outputs still align with the input), `--samples` (with more than one, the
    /// disparity is their `reduce` and `<id>.std.<ext>` their spread) and `--confidence`
    /// (`<id>.conf.<ext>`).
    pub run: PairRun,
    /// Disparity outputs (and depth, the point cloud) leave out the pixels whose
    /// confidence is below this; needs `run.confidence`.
    pub min_confidence: Option<f32>,
    /// Memory the run may use, in bytes (None: what the machine has available).
    pub max_memory: Option<u64>,
    /// Calibration for the depth and point-cloud formats, for every pair (else each pair's own).
    pub calib: Option<PathBuf>,
    pub cloud: CloudOptions,
    /// Write the layout a benchmark server accepts instead of files named by id.
    pub submission: Option<Submission>,
    /// The method name Middlebury's file names carry (disp0NAME.pfm).
    pub method: Option<String>,
    pub progress: bool,
}

impl InferJob {
    /// The calibration file of `pair` (--calib first), if the formats need one.
    fn calib_of<'a>(&'a self, pair: &'a Pair, formats: &[DispFormat]) -> Result<Option<&'a Path>> {
        if !formats.iter().any(|f| f.needs_camera()) {
            return Ok(None);
        }
        match self.calib.as_deref().or(pair.calib.as_deref()) {
            Some(c) => Ok(Some(c)),
            None => bail!(
                "{}: the depth and ply formats need the camera: give --calib FILE (Middlebury calib.txt, KITTI calib_cam_to_cam.txt, or K and baseline)",
                pair.left.display()
            ),
        }
    }
}

/// What a finished `infer` run did.
pub struct InferSummary {
    pub out_dir: PathBuf,
    pub times: StageTimes,
    pub load_s: f64,
    /// Stale temporary files of an interrupted run removed by --skip-existing.
    pub stale_removed: usize,
    /// The memory guard's estimate for the largest pair run, in bytes.
    pub largest_estimate: u64,
}

/// Runs the engine over the job's pairs. Every output path is checked before
/// the model is loaded (inside the output folder, distinct, never an input);
/// an output folder this run created is removed again if the run fails before
/// writing anything into it.
pub fn run(job: &InferJob) -> Result<InferSummary> {
    let batch = job.source.is_batch();
    let mut pairs = datasets::take_shard(job.source.pairs()?, job.shard);
    let (out_dir, exact_file, formats) = output_layout(job, batch)?;
    if let Some(sub) = job.submission {
        match &job.source {
            PairSource::Dataset(kind, _) if *kind == sub.dataset() => {}
            _ => bail!(
                "--submission {} takes the pairs of --dataset {} (its test split: --split ...)",
                sub.name(),
                sub.dataset().name()
            ),
        }
        if job.formats.is_some()
            || exact_file.is_some()
            || job.run.samples > 1
            || job.run.confidence
        {
            bail!(
                "--submission {} fixes the files it writes: drop --format, -o FILE, --samples, --confidence and --min-confidence",
                sub.name()
            );
        }
        sub.check_method(job.method.as_deref())?;
    }
    if job.min_confidence.is_some() && !job.run.confidence {
        bail!("a minimum confidence needs the confidence computed (PairRun::confidence)");
    }
    if job.run.confidence
        && job.min_confidence.is_none()
        && formats.iter().all(|f| f.needs_camera())
    {
        bail!(
            "--confidence writes <id>.conf.<ext> beside a disparity format, and --format {} has none: add one (pfm, exr, npy, png16, color), or use --min-confidence C to drop the doubtful pixels from depth and the point cloud",
            formats.iter().map(|f| f.name()).collect::<Vec<_>>().join(",")
        );
    }
    let targets = |p: &Pair| -> Result<Vec<Target>> {
        if let Some(sub) = job.submission {
            return sub.targets(p, &out_dir, job.method.as_deref());
        }
        let mut all = match &exact_file {
            Some(f) => vec![Target {
                format: formats[0],
                path: f.clone(),
                layer: Layer::Disparity,
            }],
            None => formats
                .iter()
                .map(|&f| {
                    Ok(Target {
                        format: f,
                        path: crate::outputs::plan::output_path(&out_dir, &p.id, f.suffix())?,
                        layer: Layer::Disparity,
                    })
                })
                .collect::<Result<_>>()?,
        };
        // The spread and the confidence beside each disparity file: <id>.std.<ext> and
        // <id>.conf.<ext> (disp.std.pfm for -o disp.pfm).
        let side_maps = [
            (job.run.samples > 1, Layer::Std),
            (job.run.confidence, Layer::Confidence),
        ];
        let mut side = Vec::new();
        let wanted = side_maps.into_iter().filter(|(on, _)| *on);
        for (layer, tag) in wanted.filter_map(|(_, layer)| Some((layer, layer.side_tag()?))) {
            side.extend(
                all.iter()
                    .filter(|t| !t.format.needs_camera())
                    .map(|t| Target {
                        format: t.format,
                        path: crate::outputs::plan::side_path(&t.path, t.format.suffix(), tag),
                        layer,
                    }),
            );
        }
        all.extend(side);
        Ok(all)
    };
    let mut plan = OutputPlan::new();
    for p in &pairs {
        plan.input(&p.left);
        plan.input(&p.right);
        if let Some(c) = job.calib_of(p, &formats)? {
            let camera = Camera::read(c)?; // a bad calibration fails now, not after the model ran
                                           // Middlebury's principal points differ between the views (doffs, tens of pixels
                                           // at full size): without it depth comes out several times too far.
            let middlebury = p.left.file_name().is_some_and(|n| n == "im0.png");
            if middlebury && camera.doffs == 0.0 {
                eprintln!(
                    "warning: {}: no doffs for the Middlebury pair {}; depths assume doffs = 0 (give its calib.txt)",
                    c.display(),
                    p.left.display()
                );
            }
            plan.input(c);
        }
        for t in targets(p)? {
            plan.output_in(&out_dir, &t.path)?;
        }
    }
    job.engine
        .input_files()
        .into_iter()
        .for_each(|p| plan.input(p));
    if let PairSource::List(list) = &job.source {
        plan.input(list);
    }
    // A shard holds part of the pairs: its archive would look complete and not be. The
    // last run over all pairs (--skip-existing) packs them.
    let archive = job
        .submission
        .filter(|_| job.shard.is_none_or(|(_, n)| n == 1))
        .and_then(|sub| sub.archive(&out_dir));
    if let Some(a) = &archive {
        plan.output_in(&out_dir, a)?;
    }
    plan.check()?;
    // Every pair's disparity file, for the archive (pairs --skip-existing leaves included).
    let mut packed = Vec::new();
    if archive.is_some() {
        for p in &pairs {
            packed.extend(
                targets(p)?
                    .into_iter()
                    .filter(|t| t.layer == Layer::Disparity)
                    .map(|t| t.path),
            );
        }
    }
    let created = prepare_output_dir(&out_dir)?;
    let result =
        run_pairs(job, &mut pairs, &targets, &formats, out_dir.clone()).and_then(|summary| {
            if let (Some(sub), Some(_)) = (job.submission, &archive) {
                sub.pack(&out_dir, &packed)?;
            }
            Ok(summary)
        });
    if result.is_err() {
        if let Some(top) = created {
            remove_empty_tree(&top);
        }
    }
    result
}

/// The output folder, the exact output file (one pair, `-o disp.pfm`) and the formats.
fn output_layout(
    job: &InferJob,
    batch: bool,
) -> Result<(PathBuf, Option<PathBuf>, Vec<DispFormat>)> {
    let mut formats = job.formats.clone();
    let exact_file = match &job.output {
        Some(o) if !batch && !o.is_dir() && o.extension().is_some() => {
            let ext = o
                .extension()
                .unwrap_or_default()
                .to_string_lossy()
                .to_ascii_lowercase();
            let f = match ext.as_str() {
                "pfm" => DispFormat::Pfm,
                "exr" => DispFormat::Exr,
                "npy" => DispFormat::Npy,
                "png" => DispFormat::Png16,
                "ply" => DispFormat::Ply,
                other => bail!(
                    "-o {}: unknown extension .{other} (pfm, exr, npy, png, ply)",
                    o.display()
                ),
            };
            match &formats {
                Some(fs) if fs.as_slice() != [f] => bail!(
                    "-o {} names one {} file but --format asks for {}",
                    o.display(),
                    f.name(),
                    fs.iter().map(|f| f.name()).collect::<Vec<_>>().join(",")
                ),
                _ => formats = Some(vec![f]),
            }
            Some(o.clone())
        }
        _ => None,
    };
    let formats = formats.unwrap_or_else(|| vec![DispFormat::Pfm, DispFormat::Exr]);
    let out_dir = match (&exact_file, &job.output) {
        (Some(f), _) => f
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(".")),
        (None, Some(d)) => d.clone(),
        (None, None) if batch => bail!("a batch run needs -o DIR"),
        (None, None) => PathBuf::from("."),
    };
    Ok((out_dir, exact_file, formats))
}

type Targets<'a> = dyn Fn(&Pair) -> Result<Vec<Target>> + 'a;

fn run_pairs(
    job: &InferJob,
    pairs: &mut Vec<Pair>,
    targets: &Targets,
    formats: &[DispFormat],
    out_dir: PathBuf,
) -> Result<InferSummary> {
    let mut stale_removed = 0;
    if job.skip_existing {
        // Clear what an interrupted run left, then leave the pairs that are complete.
        let mut by_dir: std::collections::HashMap<PathBuf, std::collections::HashSet<String>> =
            Default::default();
        for p in pairs.iter() {
            for t in targets(p)? {
                let dir = t.path.parent().map(Path::to_path_buf).unwrap_or_default();
                by_dir.entry(dir).or_default().insert(
                    t.path
                        .file_name()
                        .unwrap_or_default()
                        .to_string_lossy()
                        .into_owned(),
                );
            }
        }
        stale_removed = by_dir
            .iter()
            .map(|(d, names)| io::atomic::remove_stale_temps(d, names))
            .sum();
        let mut keep = Vec::with_capacity(pairs.len());
        for p in pairs.drain(..) {
            if !targets(&p)?.iter().all(|t| t.path.is_file()) {
                keep.push(p);
            }
        }
        *pairs = keep;
    }
    let t_load = Instant::now();
    let engine = job.engine.load()?;
    let load_s = t_load.elapsed().as_secs_f64();
    let budget = Budget::new(job.max_memory)?;
    let bar = crate::progress::bar(pairs.len() as u64, "pairs", job.progress && pairs.len() > 1);
    let mut times = StageTimes::default();
    crate::interrupt::counting("pair(s)");
    let mut largest_estimate = 0;
    for p in pairs.iter() {
        let size = io::image_file::image_size(&p.left)?;
        let run_size = job.run.check(&budget, &engine, size, &p.left)?;
        largest_estimate = largest_estimate.max(engine.memory_estimate(run_size));
        let t = Instant::now();
        let (l, r) = io::read_pair(&p.left, &p.right)?;
        times.read += t.elapsed().as_secs_f64();
        let camera = job.calib_of(p, formats)?.map(Camera::read).transpose()?;
        // The point cloud's colours: the left view is kept beside the model's run only for
        // the formats that need the camera; otherwise the run takes the pair and frees it.
        let left = camera.as_ref().map(|_| l.clone());
        let model_s = times.encoders + times.stage1 + times.stage2;
        let maps = run_pair(&engine, l, r, &job.run, &mut times)?;
        let model_s = times.encoders + times.stage1 + times.stage2 - model_s;
        let bad = maps
            .disparity
            .data
            .iter()
            .filter(|v| !v.is_finite())
            .count();
        if bad > 0 {
            bar.suspend(|| {
                eprintln!(
                    "warning: {}: {bad} of {} output pixels are not finite (NaN or infinity)",
                    p.left.display(),
                    maps.disparity.data.len()
                )
            });
        }
        let map = match (job.min_confidence, &maps.confidence) {
            (Some(min), Some(c)) => crate::engine::confidence::drop_below(&maps.disparity, c, min),
            _ => maps.disparity,
        };
        let t = Instant::now();
        let scene = camera
            .as_ref()
            .zip(left.as_ref())
            .map(|(camera, left)| Scene {
                camera,
                left,
                cloud: &job.cloud,
            });
        let made = Made {
            disparity: &map,
            std: maps.std.as_ref(),
            confidence: maps.confidence.as_ref(),
            model_s,
        };
        write_outputs(&targets(p)?, &made, job.color, scene.as_ref())?;
        times.write += t.elapsed().as_secs_f64();
        times.pairs += 1;
        crate::interrupt::done_one();
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(InferSummary {
        out_dir,
        times,
        load_s,
        stale_removed,
        largest_estimate,
    })
}
