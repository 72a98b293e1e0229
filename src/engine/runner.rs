//! The engine as a run uses it: the weights loaded once (a file or the built-in model), the
//! sampler's noise, the iterations and ablations, the memory guard, and one call that turns
//! a pair of images into a disparity map (optionally on the pair resized by `--scale`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};

use super::confidence;
use super::memory::{self, available};
use super::samples::{reduce, Reduce};
use super::{Noise, RunOptions, StereoFlow, Taps};
use crate::io::{self, DisparityMap, RgbImage};
use crate::kernels::Precision;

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
    /// Adds another run's times (and pairs) to these.
    pub fn add(&mut self, other: &StageTimes) {
        self.read += other.read;
        self.encoders += other.encoders;
        self.stage1 += other.stage1;
        self.stage2 += other.stage2;
        self.write += other.write;
        self.pairs += other.pairs;
    }

    pub fn summary(&self) -> String {
        let n = self.pairs.max(1) as f64;
        let total = self.read + self.encoders + self.stage1 + self.stage2 + self.write;
        let row =
            |name: &str, s: f64| format!("  {name:<9} {:>9.3} s total {:>9.3} s/pair\n", s, s / n);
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
/// scripts/train/train_cpu.sh and scripts/train/train_dits.sh (f16), embedded so `stereoflow infer
/// left.png right.png` works from any folder without a weights file.
pub const BUILT_IN_WEIGHTS: &[u8] = include_bytes!("../../weights/stereoflow-cpu.safetensors");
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
        crate::kernels::set_precision(self.precision).map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut engine = Engine::load(
            &self.weights,
            self.device.clone(),
            self.noise.clone(),
            self.max_disp,
        )?;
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
    pub fn input_files(&self) -> Vec<&Path> {
        let weights = match &self.weights {
            WeightsSource::File(p) => Some(p.as_path()),
            WeightsSource::BuiltIn => None,
        };
        let noise = match &self.noise {
            NoiseSource::File(p) => Some(p.as_path()),
            NoiseSource::Seed(_) => None,
        };
        weights.into_iter().chain(noise).collect()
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

/// The image as a (1, 3, H, W) tensor. It takes the image, so that its pixels are freed
/// as soon as they are copied to planes: at 2964x1988 a view is 71 MB.
pub fn image_tensor(img: RgbImage, device: &Device) -> Result<Tensor> {
    Tensor::from_vec(img.data, (img.height, img.width, 3), device)
        .and_then(|t| t.permute((2, 0, 1))?.unsqueeze(0)?.contiguous())
        .map_err(candle_err)
}

impl Engine {
    /// Loads weights after checking them against their config's manifest,
    /// so a wrong or truncated file is refused with a list of what is wrong.
    pub fn load(
        weights: &WeightsSource,
        device: Device,
        noise: NoiseSource,
        max_disp: Option<usize>,
    ) -> Result<Engine> {
        let (model, header) = match weights {
            WeightsSource::File(path) => {
                crate::io::limits::regular_file(path)?;
                let header = crate::weights::manifest::read_safetensors_header(path)?;
                crate::weights::manifest::check_weights_header(
                    header.clone(),
                    &path.display().to_string(),
                )?;
                let model = StereoFlow::load_with(path, &device, max_disp)
                    .map_err(|e| anyhow::anyhow!("{}: cannot load weights: {e}", path.display()))?;
                (model, header)
            }
            WeightsSource::BuiltIn => {
                let header = crate::weights::manifest::safetensors_header_of_buffer(
                    BUILT_IN_WEIGHTS,
                    BUILT_IN_NAME,
                )?;
                crate::weights::manifest::check_weights_header(header.clone(), BUILT_IN_NAME)?;
                let model = StereoFlow::load_buffer(BUILT_IN_WEIGHTS, &device, max_disp)
                    .map_err(|e| anyhow::anyhow!("{BUILT_IN_NAME}: {e}"))?;
                (model, header)
            }
        };
        // The engine holds every tensor in f32, whatever the file stores, and each
        // convolution's weights again in its kernel's layout (Winograd's: 4x the weights).
        let weight_bytes = header
            .tensors
            .values()
            .filter_map(|(_, shape)| {
                let prepared = match shape[..] {
                    [cout, cin, kh, kw] => {
                        crate::kernels::prepared_weight_bytes((cout, cin, kh, kw))
                    }
                    _ => 0,
                };
                Some(crate::io::limits::checked_product(shape)? * 4 + prepared)
            })
            .sum::<u64>();
        let noise = match noise {
            NoiseSource::Seed(s) => LoadedNoise::Seed(s),
            NoiseSource::File(path) => {
                crate::io::limits::regular_file(&path)?;
                let noise = Noise::from_file(&path, &device)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
                LoadedNoise::Fixed { noise, path }
            }
        };
        let opts = model.default_options();
        Ok(Engine {
            model,
            device,
            opts,
            noise,
            weight_bytes,
        })
    }

    /// Draws the sampler noise of later pairs from `seed` (as `--seed`), in place of the
    /// seed or noise file the engine was loaded with.
    pub fn set_seed(&mut self, seed: u32) {
        self.noise = LoadedNoise::Seed(seed);
    }

    /// Estimated peak memory in bytes of a pair of `size` (width, height): see `memory`.
    pub fn memory_estimate(&self, size: (usize, usize)) -> u64 {
        let padded = self.model.padded_size(size.1, size.0);
        memory::estimate(self.model.config(), self.held_weight_bytes(), padded)
    }

    /// The terms of [`Engine::memory_estimate`] before its coefficients (for refitting them).
    pub fn memory_terms(&self, size: (usize, usize)) -> memory::Terms {
        let padded = self.model.padded_size(size.1, size.0);
        memory::terms(self.model.config(), self.held_weight_bytes(), padded)
    }

    /// The weights as held: f32, plus in bf16 mode the linear layers' AMX packs (bf16, so
    /// at most half the f32 bytes).
    fn held_weight_bytes(&self) -> u64 {
        match crate::kernels::precision() {
            crate::kernels::Precision::Bf16 => self.weight_bytes + self.weight_bytes / 2,
            crate::kernels::Precision::F32 => self.weight_bytes,
        }
    }

    /// Runs one pair; `times` accumulates the stage times. The pair is taken, so that the
    /// images do not stay in memory beside the model's copies of them.
    pub fn predict(
        &self,
        left: RgbImage,
        right: RgbImage,
        times: &mut StageTimes,
    ) -> Result<DisparityMap> {
        Ok(self.predict_samples(left, right, 1, times)?.remove(0))
    }

    /// `count` samples of the pair, with the sampler noises of seeds seed, seed+1, ...
    /// (a noise file gives one sample only); the encoders and the stage-1 prior run once.
    pub fn predict_samples(
        &self,
        left: RgbImage,
        right: RgbImage,
        count: usize,
        times: &mut StageTimes,
    ) -> Result<Vec<DisparityMap>> {
        let (w, h) = (left.width, left.height);
        let (l, r) = (
            image_tensor(left, &self.device)?,
            image_tensor(right, &self.device)?,
        );
        let (hp, wp) = self.model.padded_size(h, w);
        let noises: Vec<Noise> = match &self.noise {
            LoadedNoise::Seed(s) => (0..count)
                .map(|i| {
                    let seed = s
                        .checked_add(i as u32)
                        .context("--seed plus --samples passes 2^32")?;
                    Noise::from_seed(seed, (1, 1, hp, wp), &self.device).map_err(candle_err)
                })
                .collect::<Result<_>>()?,
            LoadedNoise::Fixed { noise, path } => {
                if count != 1 {
                    bail!(
                        "{}: a noise file holds one sample; --samples needs seeds (--seed)",
                        path.display()
                    );
                }
                let fits = |t: Tensor| t.dims() == [1, 1, hp, wp];
                if !fits(noise.stage1().map_err(candle_err)?)
                    || !fits(noise.stage2().map_err(candle_err)?)
                {
                    bail!(
                        "{}: noise must be 1x1x{hp}x{wp} for this input (padded size)",
                        path.display()
                    );
                }
                vec![noise.clone()]
            }
        };
        // The one cascade, timed stage by stage through its taps.
        let mut taps = Taps::timing();
        let outs = self
            .model
            .forward_samples(l, r, &noises, self.opts, &mut taps)
            .map_err(candle_err)?;
        times.encoders += taps.seconds("encoders");
        times.stage1 += taps.seconds("stage1");
        times.stage2 += taps.seconds("stage2");
        outs.iter()
            .map(|out| {
                let data = out
                    .flatten_all()
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(candle_err)?;
                Ok(DisparityMap::new(w, h, data))
            })
            .collect()
    }
}

/// Smallest side a pair is scaled down to: below a few cells of the 1/8-scale volume the
/// model sees no structure and returns a near-constant map.
pub const MIN_SCALED_SIDE: usize = 32;

/// [`scaled_size`], refusing a scale that leaves a side below [`MIN_SCALED_SIDE`] (a pair
/// already that small is run at its own size only) or makes more pixels than an input may
/// have (`io::limits::MAX_PIXELS`).
pub fn checked_scaled_size(
    size: (usize, usize),
    scale: f64,
    what: &Path,
) -> Result<(usize, usize)> {
    let run = scaled_size(size, scale);
    if (run.0 as u64).saturating_mul(run.1 as u64) > io::limits::MAX_PIXELS {
        bail!(
            "{}: --scale {scale} makes the {}x{} pair {}x{}, more than the {} pixels a pair may have",
            what.display(),
            size.0,
            size.1,
            run.0,
            run.1,
            io::limits::MAX_PIXELS
        );
    }
    if scale < 1.0 && run.0.min(run.1) < MIN_SCALED_SIDE {
        bail!(
            "{}: --scale {scale} makes the {}x{} pair {}x{}, below the {MIN_SCALED_SIDE} pixels per side the model needs; use a larger --scale",
            what.display(),
            size.0,
            size.1,
            run.0,
            run.1
        );
    }
    Ok(run)
}

/// Size of a `(width, height)` pair after `--scale`: at least one pixel each way.
pub fn scaled_size(size: (usize, usize), scale: f64) -> (usize, usize) {
    let f = |n: usize| ((n as f64 * scale).round() as usize).max(1);
    (f(size.0), f(size.1))
}

/// Runs the engine on the pair resized by `scale`, returning the disparity at
/// the input's size in the input's pixels.
pub fn predict_scaled(
    engine: &Engine,
    left: RgbImage,
    right: RgbImage,
    scale: f64,
    times: &mut StageTimes,
) -> Result<DisparityMap> {
    Ok(predict_scaled_samples(engine, left, right, scale, 1, times)?.remove(0))
}

/// [`predict_scaled`] for `count` samples of the sampler (see `Engine::predict_samples`).
pub fn predict_scaled_samples(
    engine: &Engine,
    left: RgbImage,
    right: RgbImage,
    scale: f64,
    count: usize,
    times: &mut StageTimes,
) -> Result<Vec<DisparityMap>> {
    if scale == 1.0 {
        return engine.predict_samples(left, right, count, times);
    }
    let (w, h) = (left.width, left.height);
    let (sw, sh) = scaled_size((w, h), scale);
    // Each view is dropped once resized: only the run's copies go on to the model.
    let resized = |img: RgbImage| RgbImage {
        width: sw,
        height: sh,
        data: io::resize::bilinear(&img.data, w, h, 3, sw, sh),
    };
    let maps = engine.predict_samples(resized(left), resized(right), count, times)?;
    // Disparities are in pixels of the width they were measured at.
    let gain = w as f32 / sw as f32;
    Ok(maps
        .into_iter()
        .map(|map| {
            let data = io::resize::bilinear(&map.data, sw, sh, 1, w, h)
                .into_iter()
                .map(|d| d * gain)
                .collect();
            DisparityMap::new(w, h, data)
        })
        .collect())
}

/// What a run makes of each pair: the model at a scale, its samples and how they combine,
/// and whether the mirrored pair runs too for a confidence map. Made by [`PairRun::new`],
/// which checks the ranges for every front end (command line, Python).
#[derive(Clone, Copy, Debug)]
pub struct PairRun {
    /// The pair is run resized by this factor (0 < S <= [`MAX_SCALE`]), the disparity
    /// brought back.
    pub scale: f64,
    /// Sampler runs per pair; with more than one, the disparity is their `reduce` and their
    /// spread is kept.
    pub samples: usize,
    pub reduce: Reduce,
    /// Also run the mirrored pair and keep the left-right confidence (`confidence`).
    pub confidence: bool,
}

/// The maps a [`PairRun`] makes of one pair, at the input's size.
pub struct PairMaps {
    pub disparity: DisparityMap,
    /// The samples' per-pixel standard deviation (more than one sample).
    pub std: Option<DisparityMap>,
    /// The left-right confidence, 0..1 (`confidence`).
    pub confidence: Option<DisparityMap>,
}

/// Largest `--scale`: enlarging a pair more than 4 times adds no detail the images have,
/// and the memory guard bounds what a large factor costs.
pub const MAX_SCALE: f64 = 4.0;

/// Most sampler runs per pair.
pub const MAX_SAMPLES: usize = 1024;

/// Most ConvGRU iterations per stage and Euler steps per sampler a run accepts: far above
/// every configuration's defaults (at most 32 and 4), below what would run for hours.
pub const MAX_ITERS: usize = 256;
pub const MAX_STEPS: usize = 256;

/// Checks a run's ConvGRU iterations per stage and Euler steps per sampler (`None`: the
/// weights' defaults) for every front end; the error names the value out of range
/// (`iters ...`, `steps ...`: front ends add their own spelling of the option).
pub fn check_schedule(iters: Option<[usize; 2]>, steps: Option<usize>) -> Result<()> {
    if let Some([a, b]) = iters.filter(|it| it.iter().any(|n| !(1..=MAX_ITERS).contains(n))) {
        bail!("iters {a},{b}: expected 1 to {MAX_ITERS} iterations per stage");
    }
    if let Some(n) = steps.filter(|n| !(1..=MAX_STEPS).contains(n)) {
        bail!("steps {n}: expected 1 to {MAX_STEPS} steps per sampler");
    }
    Ok(())
}

impl PairRun {
    /// A run of `samples` samples at `scale`; an error naming the value out of range
    /// (`scale ...`, `samples ...`: front ends add their own spelling of the option).
    pub fn new(scale: f64, samples: usize, reduce: Reduce, confidence: bool) -> Result<PairRun> {
        if !(scale > 0.0 && scale <= MAX_SCALE) {
            bail!("scale {scale}: expected a factor with 0 < S <= {MAX_SCALE}");
        }
        if samples == 0 || samples > MAX_SAMPLES {
            bail!("samples {samples}: expected 1 to {MAX_SAMPLES}");
        }
        Ok(PairRun {
            scale,
            samples,
            reduce,
            confidence,
        })
    }

    /// The size the model runs at for a pair of `size` (width, height) read from `left`,
    /// after checking that it fits `budget` with everything this run holds beside the
    /// engine's own peak (the samples' noises and maps, the mirrored pass's maps).
    pub fn check(
        &self,
        budget: &Budget,
        engine: &Engine,
        size: (usize, usize),
        left: &Path,
    ) -> Result<(usize, usize)> {
        let run_size = checked_scaled_size(size, self.scale, left)?;
        let (hp, wp) = engine.model.padded_size(run_size.1, run_size.0);
        let map = (size.0 * size.1) as u64 * 4;
        let per_sample = (2 * hp * wp) as u64 * 4 + map;
        let mut extra = if self.samples > 1 {
            per_sample.saturating_mul(self.samples as u64)
        } else {
            0
        };
        if self.confidence {
            // During the mirrored pass: the two mirrored images (3 maps each) and the left
            // disparity it will be checked against.
            extra = extra.saturating_add(7 * map);
        }
        if self.scale != 1.0 {
            // The resized pair (3 maps each) and the samples' maps at the run size before
            // they are resized back.
            let run_map = (run_size.0 * run_size.1) as u64 * 4;
            extra = extra.saturating_add(run_map.saturating_mul(6 + self.samples as u64));
        }
        budget.check(engine, run_size, extra, left)?;
        Ok(run_size)
    }
}

/// Runs `run` on one pair; `times` accumulates the stage times (the mirrored pass included).
/// The pair is taken: without the mirrored pass its images are freed as the model copies
/// them; with it they are kept for that pass and mirrored in place.
pub fn run_pair(
    engine: &Engine,
    left: RgbImage,
    right: RgbImage,
    run: &PairRun,
    times: &mut StageTimes,
) -> Result<PairMaps> {
    let kept = run.confidence.then(|| (left.clone(), right.clone()));
    let maps = predict_scaled_samples(engine, left, right, run.scale, run.samples, times)?;
    let (disparity, std) = if maps.len() == 1 {
        (maps.into_iter().next().context("no sample")?, None)
    } else {
        let (value, std) = reduce(&maps, run.reduce);
        (value, Some(std))
    };
    let confidence = if let Some((left, right)) = kept {
        // The mirrored right view is a left view whose match lies to its right: the model's
        // disparity of it, mirrored back, is the right view's.
        let (ml, mr) = (
            confidence::mirror_image(right),
            confidence::mirror_image(left),
        );
        let mirrored = predict_scaled(engine, ml, mr, run.scale, times)?;
        let right_disparity = confidence::mirror_map(&mirrored);
        Some(confidence::left_right(&disparity, &right_disparity))
    } else {
        None
    };
    Ok(PairMaps {
        disparity,
        std,
        confidence,
    })
}

/// What a run may use, checked per pair before its model work.
pub struct Budget {
    limit: Option<u64>,
    given: bool,
}

impl Budget {
    /// `max_memory` given by the user, else what the machine has available now.
    pub fn new(max_memory: Option<u64>) -> Result<Budget> {
        Ok(match max_memory {
            Some(m) => Budget {
                limit: Some(m),
                given: true,
            },
            None => Budget {
                limit: available(),
                given: false,
            },
        })
    }

    /// Refuses the pair of `left` (of `size` = width x height) if the engine's estimate plus
    /// `extra` bytes the run holds beside it (the noises and maps of several samples, the
    /// mirrored pass's maps: [`PairRun::check`]) exceed the limit.
    pub fn check(
        &self,
        engine: &Engine,
        size: (usize, usize),
        extra: u64,
        left: &Path,
    ) -> Result<()> {
        let Some(limit) = self.limit else {
            return Ok(());
        };
        let need = engine.memory_estimate(size).saturating_add(extra);
        if need > limit {
            let gb = |b: u64| b as f64 / (1u64 << 30) as f64;
            let source = if self.given {
                "--max-memory"
            } else {
                "memory available now"
            };
            bail!(
                "{}: a {}x{} pair needs about {:.2} GiB with {}, more than the {:.2} GiB limit ({source}); \
                 run it smaller (--scale S, or resize the pair), or raise the limit with --max-memory if more is free",
                left.display(),
                size.0,
                size.1,
                gb(need),
                engine.model.config().name,
                gb(limit)
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_run_checks_its_ranges() {
        for scale in [0.25, 1.0, 2.0, MAX_SCALE] {
            assert!(
                PairRun::new(scale, 1, Reduce::Mean, false).is_ok(),
                "{scale}"
            );
        }
        for scale in [0.0, -1.0, MAX_SCALE + 0.5, f64::NAN, f64::INFINITY] {
            let e = PairRun::new(scale, 1, Reduce::Mean, false).unwrap_err();
            assert!(e.to_string().starts_with("scale "), "{e}");
        }
        for samples in [0, MAX_SAMPLES + 1] {
            let e = PairRun::new(1.0, samples, Reduce::Mean, false).unwrap_err();
            assert!(e.to_string().starts_with("samples "), "{e}");
        }
    }

    #[test]
    fn schedule_checks_its_ranges() {
        for (iters, steps) in [
            (None, None),
            (Some([1, 1]), Some(1)),
            (Some([MAX_ITERS, 8]), Some(MAX_STEPS)),
        ] {
            assert!(check_schedule(iters, steps).is_ok(), "{iters:?} {steps:?}");
        }
        for iters in [[0, 8], [8, 0], [MAX_ITERS + 1, 8], [8, usize::MAX]] {
            let e = check_schedule(Some(iters), Some(2)).unwrap_err();
            assert!(e.to_string().starts_with("iters "), "{e}");
        }
        for steps in [0, MAX_STEPS + 1] {
            let e = check_schedule(Some([8, 8]), Some(steps)).unwrap_err();
            assert!(e.to_string().starts_with("steps "), "{e}");
        }
    }

    #[test]
    fn a_scaled_run_stays_within_the_input_limits() {
        let left = Path::new("l.png");
        assert_eq!(
            checked_scaled_size((741, 500), 2.0, left).unwrap(),
            (1482, 1000)
        );
        // 2^27 pixels read fine; four times each way they would be 2^31.
        let e = checked_scaled_size((1 << 14, 1 << 13), 4.0, left).unwrap_err();
        assert!(e.to_string().contains("more than the"), "{e}");
        let e = checked_scaled_size((100, 100), 0.1, left).unwrap_err();
        assert!(e.to_string().contains("32 pixels"), "{e}");
    }
}
