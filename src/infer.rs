//! `stereoflow infer`: the engine over one pair, a folder, a list or a
//! benchmark, writing each disparity in the requested formats.

use crate::datasets::{self, folder, DatasetKind, DatasetSpec};
use crate::depth::{self, Camera, CloudOptions};
use crate::submission::Submission;
use crate::outputs::{self, OutputPlan};
use crate::io::{self, disparity::ColorRange, DispFormat, DisparityMap, RgbImage};
use crate::model::kernels::Precision;
use crate::model::{Noise, RunOptions, StereoFlow, Taps};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// One stereo pair to run, and the id its outputs are named by.
#[derive(Clone, Debug, PartialEq)]
pub struct Pair {
    pub id: String,
    pub left: PathBuf,
    pub right: PathBuf,
    /// The pair's own calibration, where its dataset has one (Middlebury calib.txt, KITTI calib files).
    pub calib: Option<PathBuf>,
}

/// Pairs from a list file: one pair per line, `LEFT RIGHT [ID]`, paths
/// relative to the list's folder; blank lines and `#` comments are skipped.
/// Without an id, the left path (relative, without extension) is the id; ids
/// are confined to the output folder as `outputs` describes.
pub fn pairs_from_list(list: &Path) -> Result<Vec<Pair>> {
    let text = std::fs::read_to_string(list).with_context(|| format!("{}: cannot read the pair list", list.display()))?;
    let base = list.parent().unwrap_or(Path::new("."));
    let mut pairs = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        let (l, r, id) = match fields.as_slice() {
            [l, r] => (*l, *r, None),
            [l, r, id] => (*l, *r, Some(id.to_string())),
            _ => bail!("{}: line {}: expected `LEFT RIGHT [ID]`, found {line:?}", list.display(), n + 1),
        };
        let id = match id {
            Some(id) => outputs::explicit_id(&id).with_context(|| format!("{}: line {}", list.display(), n + 1))?,
            None => outputs::derived_id(Path::new(""), Path::new(l)),
        };
        pairs.push(Pair { id, left: base.join(l), right: base.join(r), calib: None });
    }
    if pairs.is_empty() {
        bail!("{}: the pair list is empty", list.display());
    }
    check_unique(&pairs)?;
    Ok(pairs)
}

/// Pairs from `--left/--right` globs, or from a benchmark layout.
pub fn pairs_from_dataset(kind: DatasetKind, spec: &DatasetSpec) -> Result<Vec<Pair>> {
    let samples = if kind == DatasetKind::Folder {
        let mut spec = spec.clone();
        spec.gt = None; // inference needs no ground truth
        spec.mask = None;
        if spec.root.as_os_str().is_empty() {
            spec.root = folder::literal_prefix(spec.left.as_deref().unwrap_or_default());
        }
        folder::list(&spec)?.samples
    } else {
        datasets::list(kind, spec, crate::metrics::ProtocolName::Official)?.samples
    };
    Ok(samples.into_iter().map(|s| Pair { id: s.id, left: s.left, right: s.right, calib: s.calib }).collect())
}

fn check_unique(pairs: &[Pair]) -> Result<()> {
    let mut ids: Vec<&str> = pairs.iter().map(|p| p.id.as_str()).collect();
    ids.sort_unstable();
    if let Some(w) = ids.windows(2).find(|w| w[0] == w[1]) {
        bail!("two pairs share the id {:?}; their outputs would overwrite each other", w[0]);
    }
    Ok(())
}

/// Wall time of each stage, summed over pairs.
#[derive(Clone, Debug, Default)]
pub struct StageTimes {
    pub read: f64,
    pub encoders: f64,
    pub stage1: f64,
    pub stage2: f64,
    pub write: f64,
    pub pairs: usize,
}

impl StageTimes {
    pub fn summary(&self) -> String {
        let n = self.pairs.max(1) as f64;
        let total = self.read + self.encoders + self.stage1 + self.stage2 + self.write;
        let row = |name: &str, s: f64| format!("  {name:<9} {:>9.3} s total {:>9.3} s/pair\n", s, s / n);
        let mut out = format!("timings over {} pair(s):\n", self.pairs);
        out += &row("read", self.read);
        out += &row("encoders", self.encoders);
        out += &row("stage 1", self.stage1);
        out += &row("stage 2", self.stage2);
        out += &row("write", self.write);
        out += &row("total", total);
        out
    }
}

/// Where the sampler noise comes from.
#[derive(Clone, Debug)]
pub enum NoiseSource {
    /// numpy's `RandomState(seed).standard_normal`, stage 1 then stage 2:
    /// the same noise the PyTorch reference draws for this seed.
    Seed(u32),
    /// `noise.stage1` and `noise.stage2` from a safetensors file (padded size).
    File(PathBuf),
}

/// The shipped default model: `stereoflow-cpu` trained on synthetic scenes by
/// scripts/train_cpu.sh and scripts/train_dits.sh (f16), embedded so `stereoflow infer
/// left.png right.png` works from any folder without a weights file.
pub const BUILT_IN_WEIGHTS: &[u8] = include_bytes!("../weights/stereoflow-cpu.safetensors");
const BUILT_IN_NAME: &str = "built-in model (weights/stereoflow-cpu.safetensors)";

/// Which weights a run uses.
#[derive(Clone, Debug, PartialEq)]
pub enum WeightsSource {
    File(PathBuf),
    /// [`BUILT_IN_WEIGHTS`], used when no `--weights` is given.
    BuiltIn,
}

/// How to build the engine: parsed options, loaded only once every output has been checked.
#[derive(Clone, Debug)]
pub struct EngineSpec {
    pub weights: WeightsSource,
    pub device: Device,
    pub noise: NoiseSource,
    pub max_disp: Option<usize>,
    /// GRU iterations of stage 1 and 2 (None: the config's).
    pub iters: Option<[usize; 2]>,
    /// Euler steps of each StereoDiT (None: the config's).
    pub steps: Option<usize>,
    /// The paper's ablation rows: skip both StereoDiTs, skip StereoDiT_1/4, stop after stage 1.
    pub no_dit: bool,
    pub no_final_dit: bool,
    pub stage1_only: bool,
    /// Rounding of the CPU kernels' matrix products (`--precision`).
    pub precision: Precision,
}

impl EngineSpec {
    pub fn load(&self) -> Result<Engine> {
        if self.precision == Precision::Bf16 && !matches!(self.device, Device::Cpu) {
            anyhow::bail!("--precision bf16 is a CPU mode (AMX); on CUDA the engine runs in f32");
        }
        crate::model::kernels::set_precision(self.precision).map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut engine = Engine::load(&self.weights, self.device.clone(), self.noise.clone(), self.max_disp)?;
        if let Some(iters) = self.iters {
            engine.opts.iters = iters;
        }
        if let Some(n) = self.steps {
            engine.opts.steps = n;
        }
        engine.opts.refine = !self.no_dit;
        engine.opts.final_dit = !self.no_final_dit;
        engine.opts.stage1_only = self.stage1_only;
        Ok(engine)
    }

    /// The files the engine reads, so no output may replace them.
    pub fn inputs(&self, plan: &mut OutputPlan) {
        if let WeightsSource::File(p) = &self.weights {
            plan.input(p);
        }
        if let NoiseSource::File(p) = &self.noise {
            plan.input(p);
        }
    }
}

/// The model, loaded once, with the options of a run.
pub struct Engine {
    pub model: StereoFlow,
    pub device: Device,
    /// Iterations, steps and ablations of every pair.
    pub opts: RunOptions,
    noise: LoadedNoise,
    /// Bytes of the weights as the engine holds them (f32), for the memory estimate.
    weight_bytes: u64,
}

/// The noise as the engine holds it: a noise file is read once at load, not per pair.
enum LoadedNoise {
    Seed(u32),
    Fixed { noise: Noise, path: PathBuf },
}

fn candle_err(e: candle_core::Error) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

pub fn image_tensor(img: &RgbImage, device: &Device) -> Result<Tensor> {
    Tensor::from_slice(&img.data, (img.height, img.width, 3), device)
        .and_then(|t| t.permute((2, 0, 1))?.unsqueeze(0)?.contiguous())
        .map_err(candle_err)
}

impl Engine {
    /// Loads weights after checking them against their config's manifest,
    /// so a wrong or truncated file is refused with a list of what is wrong.
    pub fn load(weights: &WeightsSource, device: Device, noise: NoiseSource, max_disp: Option<usize>) -> Result<Engine> {
        let (model, header) = match weights {
            WeightsSource::File(path) => {
                if !path.is_file() {
                    bail!("{}: weights file not found", path.display());
                }
                let header = crate::manifest::read_safetensors_header(path)?;
                crate::manifest::check_weights_header(header.clone(), &path.display().to_string())?;
                let model = StereoFlow::load_with(path, &device, max_disp)
                    .map_err(|e| anyhow::anyhow!("{}: cannot load weights: {e}", path.display()))?;
                (model, header)
            }
            WeightsSource::BuiltIn => {
                let header = crate::manifest::safetensors_header_of_buffer(BUILT_IN_WEIGHTS, BUILT_IN_NAME)?;
                crate::manifest::check_weights_header(header.clone(), BUILT_IN_NAME)?;
                let model =
                    StereoFlow::load_buffer(BUILT_IN_WEIGHTS, &device, max_disp).map_err(|e| anyhow::anyhow!("{BUILT_IN_NAME}: {e}"))?;
                (model, header)
            }
        };
        // The engine holds every tensor in f32, whatever the file stores.
        let weight_bytes = header.tensors.values().filter_map(|(_, shape)| crate::io::limits::checked_product(shape)).sum::<u64>() * 4;
        let noise = match noise {
            NoiseSource::Seed(s) => LoadedNoise::Seed(s),
            NoiseSource::File(path) => {
                let noise = Noise::from_file(&path, &device).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
                LoadedNoise::Fixed { noise, path }
            }
        };
        let opts = model.default_options();
        Ok(Engine { model, device, opts, noise, weight_bytes })
    }

    /// Estimated peak memory in bytes of a pair of `size` (width, height): see `memory`.
    pub fn memory_estimate(&self, size: (usize, usize)) -> u64 {
        let padded = self.model.padded_size(size.1, size.0);
        crate::memory::estimate(self.model.config(), self.held_weight_bytes(), padded)
    }

    /// The terms of [`Engine::memory_estimate`] before its coefficients (for refitting them).
    pub fn memory_terms(&self, size: (usize, usize)) -> crate::memory::Terms {
        let padded = self.model.padded_size(size.1, size.0);
        crate::memory::terms(self.model.config(), self.held_weight_bytes(), padded)
    }

    /// The weights as held: f32, plus in bf16 mode the linear layers' AMX packs (bf16, so
    /// at most half the f32 bytes).
    fn held_weight_bytes(&self) -> u64 {
        match crate::model::kernels::precision() {
            crate::model::kernels::Precision::Bf16 => self.weight_bytes + self.weight_bytes / 2,
            crate::model::kernels::Precision::F32 => self.weight_bytes,
        }
    }

    /// Runs one pair; `times` accumulates the stage times.
    pub fn predict(&self, left: &RgbImage, right: &RgbImage, times: &mut StageTimes) -> Result<DisparityMap> {
        Ok(self.predict_samples(left, right, 1, times)?.remove(0))
    }

    /// `count` samples of the pair, with the sampler noises of seeds seed, seed+1, ...
    /// (a noise file gives one sample only); the encoders and the stage-1 prior run once.
    pub fn predict_samples(&self, left: &RgbImage, right: &RgbImage, count: usize, times: &mut StageTimes) -> Result<Vec<DisparityMap>> {
        let (l, r) = (image_tensor(left, &self.device)?, image_tensor(right, &self.device)?);
        let (hp, wp) = self.model.padded_size(left.height, left.width);
        let noises: Vec<Noise> = match &self.noise {
            LoadedNoise::Seed(s) => (0..count)
                .map(|i| {
                    let seed = s.checked_add(i as u32).context("--seed plus --samples passes 2^32")?;
                    Noise::from_seed(seed, (1, 1, hp, wp), &self.device).map_err(candle_err)
                })
                .collect::<Result<_>>()?,
            LoadedNoise::Fixed { noise, path } => {
                if count != 1 {
                    bail!("{}: a noise file holds one sample; --samples needs seeds (--seed)", path.display());
                }
                if noise.stage1.dims() != [1, 1, hp, wp] || noise.stage2.dims() != [1, 1, hp, wp] {
                    bail!("{}: noise must be 1x1x{hp}x{wp} for this input (padded size)", path.display());
                }
                vec![noise.clone()]
            }
        };
        // The one cascade, timed stage by stage through its taps.
        let mut taps = Taps::timing();
        let outs = self.model.forward_samples(&l, &r, &noises, self.opts, &mut taps).map_err(candle_err)?;
        times.encoders += taps.seconds("encoders");
        times.stage1 += taps.seconds("stage1");
        times.stage2 += taps.seconds("stage2");
        outs.iter()
            .map(|out| {
                let data = out.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(candle_err)?;
                Ok(DisparityMap::new(left.width, left.height, data))
            })
            .collect()
    }
}

/// Where the pairs of an `infer` run come from.
#[derive(Clone, Debug)]
pub enum PairSource {
    /// One pair; its outputs are named after the left image's stem.
    One { left: PathBuf, right: PathBuf },
    /// A list file (`LEFT RIGHT [ID]` per line).
    List(PathBuf),
    /// A benchmark layout, or `--left/--right` globs (DatasetKind::Folder).
    Dataset(DatasetKind, DatasetSpec),
}

impl PairSource {
    fn is_batch(&self) -> bool {
        !matches!(self, PairSource::One { .. })
    }

    fn pairs(&self) -> Result<Vec<Pair>> {
        match self {
            PairSource::One { left, right } => {
                let id = left.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "disparity".into());
                Ok(vec![Pair {
                    id: outputs::explicit_id(&id).unwrap_or_else(|_| "disparity".into()),
                    left: left.clone(),
                    right: right.clone(),
                    calib: None,
                }])
            }
            PairSource::List(list) => pairs_from_list(list),
            PairSource::Dataset(kind, spec) => pairs_from_dataset(*kind, spec),
        }
    }
}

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
    /// Run the model on the pair resized by this factor (0 < S <= 1); the disparity is
    /// divided by S and resized back, so outputs still align with the input.
    pub scale: f64,
    /// Memory the run may use, in bytes (None: what the machine has available).
    pub max_memory: Option<u64>,
    /// Calibration for the depth and point-cloud formats, for every pair (else each pair's own).
    pub calib: Option<PathBuf>,
    pub cloud: CloudOptions,
    /// Sampler runs per pair (seeds seed .. seed+N-1); with more than one, the disparity
    /// is their `reduce` and `<id>.std.<ext>` their spread.
    pub samples: usize,
    pub reduce: crate::samples::Reduce,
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
            _ => bail!("--submission {} takes the pairs of --dataset {} (its test split: --split ...)", sub.name(), sub.dataset().name()),
        }
        if job.formats.is_some() || exact_file.is_some() || job.samples > 1 {
            bail!("--submission {} fixes the files it writes: drop --format, -o FILE and --samples", sub.name());
        }
        sub.check_method(job.method.as_deref())?;
    }
    let targets = |p: &Pair| -> Result<Vec<Target>> {
        if let Some(sub) = job.submission {
            return sub.targets(p, &out_dir, job.method.as_deref());
        }
        let mut all = match &exact_file {
            Some(f) => vec![Target { format: formats[0], path: f.clone(), layer: Layer::Disparity }],
            None => formats
                .iter()
                .map(|&f| Ok(Target { format: f, path: outputs::output_path(&out_dir, &p.id, f.suffix())?, layer: Layer::Disparity }))
                .collect::<Result<_>>()?,
        };
        if job.samples > 1 {
            // The spread beside each disparity file: <id>.std.<ext> (disp.std.pfm for -o disp.pfm).
            let std: Vec<Target> = all
                .iter()
                .filter(|t| !t.format.needs_camera())
                .map(|t| {
                    let name = t.path.file_name().unwrap_or_default().to_string_lossy();
                    let stem = name.strip_suffix(t.format.suffix()).unwrap_or(&name);
                    Target { format: t.format, path: t.path.with_file_name(format!("{stem}.std{}", t.format.suffix())), layer: Layer::Std }
                })
                .collect();
            all.extend(std);
        }
        Ok(all)
    };
    let mut plan = OutputPlan::new();
    for p in &pairs {
        plan.input(&p.left);
        plan.input(&p.right);
        if let Some(c) = job.calib_of(p, &formats)? {
            Camera::read(c)?; // a bad calibration fails now, not after the model ran
            plan.input(c);
        }
        for t in targets(p)? {
            plan.output(&t.path)?;
        }
    }
    job.engine.inputs(&mut plan);
    if let PairSource::List(list) = &job.source {
        plan.input(list);
    }
    // A shard holds part of the pairs: its archive would look complete and not be. The
    // last run over all pairs (--skip-existing) packs them.
    let archive = job.submission.filter(|_| job.shard.is_none_or(|(_, n)| n == 1)).and_then(|sub| sub.archive(&out_dir));
    if let Some(a) = &archive {
        plan.output(a)?;
    }
    plan.check()?;
    // Every pair's disparity file, for the archive (pairs --skip-existing leaves included).
    let mut packed = Vec::new();
    if archive.is_some() {
        for p in &pairs {
            packed.extend(targets(p)?.into_iter().filter(|t| t.layer == Layer::Disparity).map(|t| t.path));
        }
    }
    let created = prepare_output_dir(&out_dir)?;
    let result = run_pairs(job, &mut pairs, &targets, &formats, out_dir.clone()).and_then(|summary| {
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
fn output_layout(job: &InferJob, batch: bool) -> Result<(PathBuf, Option<PathBuf>, Vec<DispFormat>)> {
    let mut formats = job.formats.clone();
    let exact_file = match &job.output {
        Some(o) if !batch && !o.is_dir() && o.extension().is_some() => {
            let ext = o.extension().unwrap_or_default().to_string_lossy().to_ascii_lowercase();
            let f = match ext.as_str() {
                "pfm" => DispFormat::Pfm,
                "exr" => DispFormat::Exr,
                "npy" => DispFormat::Npy,
                "png" => DispFormat::Png16,
                "ply" => DispFormat::Ply,
                other => bail!("-o {}: unknown extension .{other} (pfm, exr, npy, png, ply)", o.display()),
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
        (Some(f), _) => f.parent().filter(|p| !p.as_os_str().is_empty()).map(PathBuf::from).unwrap_or_else(|| PathBuf::from(".")),
        (None, Some(d)) => d.clone(),
        (None, None) if batch => bail!("a batch run needs -o DIR"),
        (None, None) => PathBuf::from("."),
    };
    Ok((out_dir, exact_file, formats))
}

type Targets<'a> = dyn Fn(&Pair) -> Result<Vec<Target>> + 'a;

/// Which map an output file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layer {
    /// The disparity (the reduced samples with --samples), or what the format derives from it.
    Disparity,
    /// The samples' per-pixel standard deviation (--samples N > 1).
    Std,
    /// A submission's run-time file (the pair's model time, in the layout's words).
    Runtime(Submission),
}

/// One output file of a pair.
#[derive(Clone, Debug)]
pub struct Target {
    pub format: DispFormat,
    pub path: PathBuf,
    pub layer: Layer,
}

fn run_pairs(job: &InferJob, pairs: &mut Vec<Pair>, targets: &Targets, formats: &[DispFormat], out_dir: PathBuf) -> Result<InferSummary> {
    let mut stale_removed = 0;
    if job.skip_existing {
        // Clear what an interrupted run left, then leave the pairs that are complete.
        let mut by_dir: std::collections::HashMap<PathBuf, std::collections::HashSet<String>> = Default::default();
        for p in pairs.iter() {
            for t in targets(p)? {
                let dir = t.path.parent().map(Path::to_path_buf).unwrap_or_default();
                by_dir.entry(dir).or_default().insert(t.path.file_name().unwrap_or_default().to_string_lossy().into_owned());
            }
        }
        stale_removed = by_dir.iter().map(|(d, names)| io::atomic::remove_stale_temps(d, names)).sum();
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
    let budget = crate::memory::Budget::new(job.max_memory)?;
    let bar = crate::progress::bar(pairs.len() as u64, "pairs", job.progress && pairs.len() > 1);
    let mut times = StageTimes::default();
    crate::interrupt::counting("pair(s)");
    let mut largest_estimate = 0;
    for p in pairs.iter() {
        let size = io::image_file::image_size(&p.left)?;
        let run_size = scaled_size(size, job.scale);
        // Several samples keep their noises (two maps at padded size) and outputs.
        let (hp, wp) = engine.model.padded_size(run_size.1, run_size.0);
        let per_sample = (2 * hp * wp + size.0 * size.1) as u64 * 4;
        let extra = if job.samples > 1 { per_sample.saturating_mul(job.samples as u64) } else { 0 };
        budget.check_with(&engine, run_size, extra, &p.left)?;
        largest_estimate = largest_estimate.max(engine.memory_estimate(run_size));
        let t = Instant::now();
        let (l, r) = io::read_pair(&p.left, &p.right)?;
        times.read += t.elapsed().as_secs_f64();
        let model_s = times.encoders + times.stage1 + times.stage2;
        let maps = predict_scaled_samples(&engine, &l, &r, job.scale, job.samples, &mut times)?;
        let model_s = times.encoders + times.stage1 + times.stage2 - model_s;
        let (map, std) = if maps.len() == 1 {
            (maps.into_iter().next().context("no sample")?, None)
        } else {
            let (value, std) = crate::samples::reduce(&maps, job.reduce);
            (value, Some(std))
        };
        let t = Instant::now();
        let camera = job.calib_of(p, formats)?.map(Camera::read).transpose()?;
        let scene = camera.as_ref().map(|camera| Scene { camera, left: &l, cloud: &job.cloud });
        let made = Made { disparity: &map, std: std.as_ref(), model_s };
        write_outputs(&targets(p)?, &made, job.color, scene.as_ref())?;
        times.write += t.elapsed().as_secs_f64();
        times.pairs += 1;
        crate::interrupt::done_one();
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(InferSummary { out_dir, times, load_s, stale_removed, largest_estimate })
}

/// Size of a `(width, height)` pair after `--scale`: at least one pixel each way.
pub fn scaled_size(size: (usize, usize), scale: f64) -> (usize, usize) {
    let f = |n: usize| ((n as f64 * scale).round() as usize).max(1);
    (f(size.0), f(size.1))
}

/// Runs the engine on the pair resized by `scale`, returning the disparity at
/// the input's size in the input's pixels.
pub fn predict_scaled(engine: &Engine, left: &RgbImage, right: &RgbImage, scale: f64, times: &mut StageTimes) -> Result<DisparityMap> {
    Ok(predict_scaled_samples(engine, left, right, scale, 1, times)?.remove(0))
}

/// [`predict_scaled`] for `count` samples of the sampler (see `Engine::predict_samples`).
pub fn predict_scaled_samples(engine: &Engine, left: &RgbImage, right: &RgbImage, scale: f64, count: usize, times: &mut StageTimes) -> Result<Vec<DisparityMap>> {
    if scale == 1.0 {
        return engine.predict_samples(left, right, count, times);
    }
    let (w, h) = (left.width, left.height);
    let (sw, sh) = scaled_size((w, h), scale);
    let small = |img: &RgbImage| RgbImage { width: sw, height: sh, data: io::resize::bilinear(&img.data, w, h, 3, sw, sh) };
    let maps = engine.predict_samples(&small(left), &small(right), count, times)?;
    // Disparities are in pixels of the width they were measured at.
    let gain = w as f32 / sw as f32;
    Ok(maps
        .into_iter()
        .map(|map| {
            let data = io::resize::bilinear(&map.data, sw, sh, 1, w, h).into_iter().map(|d| d * gain).collect();
            DisparityMap::new(w, h, data)
        })
        .collect())
}

/// Creates `dir` if needed and checks it takes files, before any model work.
/// Returns the topmost folder it created, if any.
pub fn prepare_output_dir(dir: &Path) -> Result<Option<PathBuf>> {
    let mut top = None;
    let mut probe = dir.to_path_buf();
    while !probe.as_os_str().is_empty() && !probe.exists() {
        top = Some(probe.clone());
        if !probe.pop() {
            break;
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create the output folder", dir.display()))?;
    let writable = tempfile::Builder::new().prefix(".stereoflow-write-test").tempfile_in(dir);
    if let Err(e) = writable {
        if let Some(t) = &top {
            remove_empty_tree(t);
        }
        return Err(anyhow::anyhow!("{}: output folder is not writable: {e}", dir.display()));
    }
    Ok(top)
}

/// Removes `dir` and the folders below it, as far as they are empty.
pub fn remove_empty_tree(dir: &Path) {
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                remove_empty_tree(&e.path());
            }
        }
    }
    let _ = std::fs::remove_dir(dir);
}

/// What the depth and point-cloud formats need besides the disparity.
pub struct Scene<'a> {
    pub camera: &'a Camera,
    /// The left view, which colours the points.
    pub left: &'a RgbImage,
    pub cloud: &'a CloudOptions,
}

/// What the model made for one pair.
pub struct Made<'a> {
    pub disparity: &'a DisparityMap,
    /// The samples' spread (--samples N > 1).
    pub std: Option<&'a DisparityMap>,
    /// Seconds the model took for the pair.
    pub model_s: f64,
}

/// Writes one pair's disparity (and its spread, with samples) in every format, each
/// atomically; depth is computed once.
pub fn write_outputs(targets: &[Target], made: &Made, range: ColorRange, scene: Option<&Scene>) -> Result<()> {
    let (map, std) = (made.disparity, made.std);
    let mut depth = None;
    for t in targets {
        let (format, path) = (t.format, &t.path);
        if let Layer::Runtime(sub) = t.layer {
            io::atomic::write_bytes_atomic(path, sub.runtime_text(made.model_s).as_bytes())?;
            continue;
        }
        if t.layer == Layer::Std {
            let std = std.with_context(|| format!("{}: no samples to take the spread of", path.display()))?;
            // The spread's colour map starts at 0 (no spread) unless --vmin says otherwise.
            let range = ColorRange { vmin: Some(range.vmin.unwrap_or(0.0)), vmax: range.vmax };
            io::write_disparity(path, std, format, range)?;
            continue;
        }
        if !format.needs_camera() {
            io::write_disparity(path, map, format, range)?;
            continue;
        }
        let scene = scene.with_context(|| format!("{}: the {} format needs a calibration", path.display(), format.name()))?;
        if format == DispFormat::Ply {
            depth::write_ply(path, &depth::point_cloud(map, scene.camera, scene.left, scene.cloud))
                .with_context(|| format!("writing {} as ply", path.display()))?;
        } else {
            let z = depth.get_or_insert_with(|| depth::depth_map(map, scene.camera));
            io::write_disparity(path, z, format, range)?;
        }
    }
    Ok(())
}
