//! The StereoFlow cascade (weights-spec/README.md): the encoders, stage 1 at 1/8 and stage 2
//! at 1/4, each refined by its StereoDiT sampler; one `forward` for every run and ablation.

use std::path::Path;

use candle_core::{DType, Device, Result, Tensor};

use super::config::Config;
use super::sampler::Noise;
use super::taps::Taps;
use super::weights::Weights;

use super::dit::StereoDit;
use super::dpt::DepthFrontEnd;
use super::encoders::{ContextEncoder, ContextFeatures, DepthFeatures, ImageNorm, MatchingEncoder};
use super::lookup::Lookup;
use super::sampler::SamplerInputs;
use super::stage1::{guidance_maps, Stage1Volume};
use super::update::{refine, UpdateBlock, ZqrConvs};

/// Iterations and sampler steps of one run.
#[derive(Debug, Clone, Copy)]
pub struct RunOptions {
    /// GRU iterations of stage 1 and stage 2 (each at least 1).
    pub iters: [usize; 2],
    /// Euler steps of each sampler.
    pub steps: usize,
    /// Run the StereoDiT samplers; false returns each stage's convex-upsampled prior instead
    /// (the ablation without StereoDiT; stage 2 then starts from the stage-1 prior).
    pub refine: bool,
    /// With `refine`: also run StereoDiT_1/4; false gives the stage-2 prior of the full
    /// cascade (the ablation without the final StereoDiT).
    pub final_dit: bool,
    /// Stop after stage 1 (its StereoDiT output, or its prior without `refine`).
    pub stage1_only: bool,
}

/// Everything the encoders produce for one padded pair.
pub struct Features {
    /// Padded images, 0..255.
    pub left: Tensor,
    pub right: Tensor,
    pub pads: [usize; 4],
    pub depth: Option<DepthFeatures>,
    pub context: ContextFeatures,
    /// fnet's maps (left, right); None once stage 2's lookup holds what it needs of them.
    pub fmaps: Option<(Tensor, Tensor)>,
}

impl Features {
    fn fmaps(&self) -> Result<(&Tensor, &Tensor)> {
        let (l, r) = self
            .fmaps
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg("fnet's features already released".into()))?;
        Ok((l, r))
    }

    /// Frees what only stage 1's prior reads: the depth features and cnet's level features
    /// (stage 1's guidance).
    fn release_stage1_inputs(&mut self) {
        self.depth = None;
        self.context.feat.clear();
    }

    /// Frees what stage 2's shared parts were made from: fnet's maps (its lookup keeps the
    /// correlation or its own copies) and the GRU context (now in the gate terms). At large
    /// sizes these are the biggest maps held through stage 2 and its StereoDiT.
    fn release_stage2_inputs(&mut self) {
        self.fmaps = None;
        self.context.inp.clear();
    }
}

/// The config with its stage-1 disparity range replaced. The volume's weights do not depend
/// on its depth D = max_disp / scale, which the hourglass halves three times, so max_disp
/// must be a multiple of 8 * stage1.scale.
fn with_max_disp(mut cfg: Config, max_disp: Option<usize>) -> Result<Config> {
    if let Some(d) = max_disp {
        let unit = 8 * cfg.stage1.scale;
        if d == 0 || d % unit != 0 {
            candle_core::bail!("max disparity {d} must be a positive multiple of {unit}");
        }
        cfg.max_disp = d;
    }
    Ok(cfg)
}

pub struct StereoFlow {
    cfg: Config,
    norm: ImageNorm,
    /// ViT + DPT, when the config has a depth model.
    depth: Option<DepthFrontEnd>,
    cnet: ContextEncoder,
    fnet: MatchingEncoder,
    stage1: Stage1Volume,
    zqr1: ZqrConvs,
    update1: UpdateBlock,
    zqr2: ZqrConvs,
    update2: UpdateBlock,
    dit1: StereoDit,
    dit2: StereoDit,
}

impl StereoFlow {
    /// Loads a StereoFlow safetensors file; the config is read from its metadata (`config`).
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        Self::load_with(path, device, None)
    }

    /// `load`, optionally replacing the stage-1 disparity range (`--max-disp`).
    pub fn load_with(path: &Path, device: &Device, max_disp: Option<usize>) -> Result<Self> {
        let cfg = with_max_disp(super::weights::read_config(path)?, max_disp)?;
        Self::from_weights(cfg, &Weights::load(path, device)?)
    }

    /// Loads from safetensors bytes in memory (the default model embedded in the binary).
    pub fn load_buffer(bytes: &[u8], device: &Device, max_disp: Option<usize>) -> Result<Self> {
        let cfg = with_max_disp(super::weights::config_of_buffer(bytes)?, max_disp)?;
        Self::from_weights(
            cfg,
            &Weights::new(candle_core::safetensors::load_buffer(bytes, device)?)?,
        )
    }

    pub fn from_weights(cfg: Config, w: &Weights) -> Result<Self> {
        if let Err(e) = cfg.validate() {
            candle_core::bail!("config `{}`: {e}", cfg.name);
        }
        let (s1, s2) = (cfg.stage1_settings(), cfg.stage2_settings());
        Ok(Self {
            norm: ImageNorm {
                mean: w.get("mean")?,
                std: w.get("std")?,
            },
            depth: cfg
                .depth_model
                .as_ref()
                .map(|dm| DepthFrontEnd::load(w, dm))
                .transpose()?,
            cnet: ContextEncoder::load(w, &cfg)?,
            fnet: MatchingEncoder::load(w, &cfg)?,
            stage1: Stage1Volume::load(w, &cfg)?,
            zqr1: ZqrConvs::load(w, "stage1.context_zqr_convs", s1.gru_levels)?,
            update1: UpdateBlock::load(w, "stage1.update_block", s1.gru_levels)?,
            zqr2: ZqrConvs::load(w, "context_zqr_convs", s2.gru_levels)?,
            update2: UpdateBlock::load(w, "update_block", s2.gru_levels)?,
            dit1: StereoDit::load(w, &cfg, "dit1", 0)?,
            dit2: StereoDit::load(w, &cfg, "dit2", 1)?,
            cfg,
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The config's iterations and sampler steps.
    pub fn default_options(&self) -> RunOptions {
        RunOptions {
            iters: self.cfg.iters,
            steps: self.cfg.sampler.steps,
            refine: true,
            final_dit: true,
            stage1_only: false,
        }
    }

    /// Size of an H x W input after padding (the noise shape is (B, 1, Hp, Wp)).
    pub fn padded_size(&self, h: usize, w: usize) -> (usize, usize) {
        let [t, b, l, r] = super::ops::pad_amounts(h, w, self.cfg.pad_multiple);
        (h + t + b, w + l + r)
    }

    /// Pads the pair and runs the encoders (each normalises a view just before its stem).
    /// left/right: (B, 3 or 1, H, W), 0..255, any dtype (computed in f32); taken by value so
    /// that the unpadded views are freed once padded (at 2964x2000 they are 142 MB).
    pub fn features(&self, left: Tensor, right: Tensor, taps: &mut Taps) -> Result<Features> {
        let (_, _, h, w) = left.dims4()?;
        let pads = super::ops::pad_amounts(h, w, self.cfg.pad_multiple);
        let padded = |x: Tensor| -> Result<Tensor> {
            let x = x.to_dtype(DType::F32)?;
            let x = if x.dim(1)? == 1 {
                x.repeat((1, 3, 1, 1))?
            } else {
                x
            };
            super::ops::pad_replicate(&x, pads)
        };
        let (lp, rp) = (padded(left)?, padded(right)?);
        taps.put("pad.left", &lp);
        taps.put("pad.right", &rp);
        let depth = match &self.depth {
            Some(front) => {
                Some(front.forward(&self.norm.apply(&lp)?, &self.norm.apply(&rp)?, taps)?)
            }
            None => None,
        };
        // The feature network before the context network: whichever runs second holds the
        // other's outputs through its full-resolution trunk, and the two 1/4-scale feature
        // maps are half the size of the context's nine maps (at 2964x2000 the encoders'
        // peak of live bytes went from 1399 to 1109 MB, the run's from 1501 to 1412 MB).
        let (fmap_l, fmap_r) =
            self.fnet
                .forward(&lp, &rp, &self.norm, depth.as_ref().map(|d| &d.path1))?;
        taps.put("fnet.fmap_l", &fmap_l);
        taps.put("fnet.fmap_r", &fmap_r);
        let context = self.cnet.forward(&lp, &self.norm, depth.as_ref())?;
        for (i, s) in [4, 8, 16].iter().enumerate() {
            taps.put(&format!("cnet.net{s}"), &context.net[i]);
            taps.put(&format!("cnet.inp{s}"), &context.inp[i]);
            taps.put(&format!("cnet.feat{s}"), &context.feat[i]);
        }
        Ok(Features {
            left: lp,
            right: rp,
            pads,
            depth,
            context,
            fmaps: Some((fmap_l, fmap_r)),
        })
    }

    /// Stage 1 up to its sampler: the correlation lookup and the convex-upsampled prior
    /// (B, 1, Hp, Wp). None of it depends on the sampler's noise.
    pub fn stage1_prior(
        &self,
        f: &Features,
        opts: RunOptions,
        taps: &mut Taps,
    ) -> Result<(Lookup, Tensor)> {
        let s1 = self.cfg.stage1_settings();
        let guide = guidance_maps(&self.cfg, f.depth.as_ref(), &f.context)?;
        let (fmap_l, fmap_r) = f.fmaps()?;
        let out = self.stage1.forward(fmap_l, fmap_r, &guide, taps)?;
        taps.put("stage1.match_l", &out.match_l);
        taps.put("stage1.match_r", &out.match_r);
        taps.put("stage1.gev", &out.gev);
        taps.put("stage1.init_disp", &out.init_disp);
        let o = self.cfg.stage1_level_offset();
        let n = s1.gru_levels;
        let zqr = self.zqr1.forward(&f.context.inp[o..o + n])?;
        let lookup = Lookup::geo(
            &out.gev,
            &out.match_l,
            &out.match_r,
            s1.corr_radius,
            s1.corr_levels,
        )?;
        // The lookup holds its own layouts of these; the GRU iterations need only those.
        let init_disp = out.init_disp;
        drop((out.gev, out.match_l, out.match_r));
        let net = f.context.net[o..o + n].to_vec();
        let (_, prior) = refine(
            &self.update1,
            net,
            &zqr,
            &lookup,
            init_disp,
            opts.iters[0],
            &s1,
            taps,
            "stage1.",
        )?;
        Ok((lookup, prior))
    }

    /// StereoDiT_1/8 from the stage-1 prior with noise `eps`: `dit1.out` (the prior without `refine`).
    pub fn stage1_sample(
        &self,
        f: &Features,
        lookup: &Lookup,
        prior: Tensor,
        eps: Tensor,
        opts: RunOptions,
        taps: &mut Taps,
    ) -> Result<Tensor> {
        if !opts.refine {
            return Ok(prior);
        }
        let inputs = self.sampler_inputs(lookup, self.cfg.stage1_settings().scale, f);
        super::sampler::sample(&self.dit1, prior, eps, opts.steps, &inputs, taps, "dit1.")
    }

    /// Stage 1 and its sampler: returns `dit1.out` (B, 1, Hp, Wp) (the prior without `refine`).
    pub fn stage1(
        &self,
        f: &Features,
        eps: Tensor,
        opts: RunOptions,
        taps: &mut Taps,
    ) -> Result<Tensor> {
        let (lookup, prior) = self.stage1_prior(f, opts, taps)?;
        self.stage1_sample(f, &lookup, prior, eps, opts, taps)
    }

    /// What stage 2 computes from the features alone: the gate inputs and the correlation
    /// lookup (the same for every sample of a pair).
    pub fn stage2_shared(&self, f: &Features) -> Result<Stage2Shared> {
        let n = self.cfg.stage2_settings().gru_levels;
        let zqr = self.zqr2.forward(&f.context.inp[..n])?;
        let s2 = self.cfg.stage2_settings();
        let (fmap_l, fmap_r) = f.fmaps()?;
        let lookup = Lookup::corr(fmap_l, fmap_r, s2.corr_radius, s2.corr_levels)?;
        Ok(Stage2Shared { zqr, lookup })
    }

    /// Stage 2 from the stage-1 output x1 (B, 1, Hp, Wp) with the shared parts: returns
    /// `dit2.out` (padded; the prior without `refine`).
    pub fn stage2_from(
        &self,
        f: &Features,
        shared: &Stage2Shared,
        x1: &Tensor,
        eps: Tensor,
        opts: RunOptions,
        taps: &mut Taps,
    ) -> Result<Tensor> {
        let s2 = self.cfg.stage2_settings();
        let init = (super::ops::avg_pool(x1, s2.scale)? / s2.scale as f64)?;
        taps.put("stage2.init_disp", &init);
        let net = f.context.net[..s2.gru_levels].to_vec();
        let (_, prior) = refine(
            &self.update2,
            net,
            &shared.zqr,
            &shared.lookup,
            init,
            opts.iters[1],
            &s2,
            taps,
            "stage2.",
        )?;
        if !opts.refine {
            return Ok(prior);
        }
        let inputs = self.sampler_inputs(&shared.lookup, s2.scale, f);
        super::sampler::sample(&self.dit2, prior, eps, opts.steps, &inputs, taps, "dit2.")
    }

    /// Stage 2 from the stage-1 output x1: returns `dit2.out` (padded; the prior without `refine`).
    pub fn stage2(
        &self,
        f: &Features,
        x1: &Tensor,
        eps: Tensor,
        opts: RunOptions,
        taps: &mut Taps,
    ) -> Result<Tensor> {
        let shared = self.stage2_shared(f)?;
        self.stage2_from(f, &shared, x1, eps, opts, taps)
    }

    fn sampler_inputs<'a>(
        &self,
        lookup: &'a Lookup,
        scale: usize,
        f: &'a Features,
    ) -> SamplerInputs<'a> {
        SamplerInputs {
            lookup,
            scale,
            left: &f.left,
            right: &f.right,
            sigma_max: self.cfg.sampler.sigma_max,
            photometric: self.cfg.dit.photometric,
        }
    }

    /// The whole graph: cropped disparity (B, 1, H, W) in pixels of the input.
    /// `noise` is at padded size (see `padded_size`). Taps are recorded when `taps` is enabled.
    pub fn forward(
        &self,
        left: &Tensor,
        right: &Tensor,
        noise: &Noise,
        opts: RunOptions,
        taps: &mut Taps,
    ) -> Result<Tensor> {
        let mut out = self.forward_samples(
            left.clone(),
            right.clone(),
            std::slice::from_ref(noise),
            opts,
            taps,
        )?;
        Ok(out.remove(0))
    }

    /// The whole graph once per noise, sharing what does not depend on it: the encoders,
    /// stage 1 up to its prior, and stage 2's gate inputs and correlation. Each sample's
    /// StereoDiT_1/8 and stage 2 (which starts from that sample) run per noise. Returns
    /// the cropped disparities in the order of `noises`; stage times sum over samples.
    pub fn forward_samples(
        &self,
        left: Tensor,
        right: Tensor,
        noises: &[Noise],
        opts: RunOptions,
        taps: &mut Taps,
    ) -> Result<Vec<Tensor>> {
        let device = left.device().clone();
        let mut f = self.features(left, right, taps)?;
        taps.mark("encoders", &device)?;
        let (lookup1, prior1) = self.stage1_prior(&f, opts, taps)?;
        let (mut lookup1, mut prior1) = (Some(lookup1), Some(prior1));
        f.release_stage1_inputs();
        taps.mark("stage1", &device)?;
        let mut shared2: Option<Stage2Shared> = None;
        let mut outs = Vec::with_capacity(noises.len());
        for (i, noise) in noises.iter().enumerate() {
            let last = i + 1 == noises.len();
            let freed = || candle_core::Error::Msg("stage 1 already freed".into());
            // The last sample takes the prior, which the sampler drops once it has made x0.
            let prior = if last { prior1.take() } else { prior1.clone() }.ok_or_else(freed)?;
            let eps = noise.stage1()?;
            taps.put("noise.stage1", &eps);
            let lookup = lookup1.as_ref().ok_or_else(freed)?;
            let x1 = self.stage1_sample(&f, lookup, prior, eps, opts, taps)?;
            if last {
                lookup1 = None; // free stage 1's volume before stage 2 runs
            }
            taps.mark("stage1", &device)?;
            let x = if opts.stage1_only {
                x1
            } else {
                if shared2.is_none() {
                    shared2 = Some(self.stage2_shared(&f)?);
                    f.release_stage2_inputs();
                }
                let shared = shared2.as_ref().ok_or_else(|| {
                    candle_core::Error::Msg("stage 2 shared parts missing".into())
                })?;
                let opts2 = RunOptions {
                    refine: opts.refine && opts.final_dit,
                    ..opts
                };
                let eps = noise.stage2()?;
                taps.put("noise.stage2", &eps);
                self.stage2_from(&f, shared, &x1, eps, opts2, taps)?
            };
            let out = super::ops::crop(&x, f.pads)?;
            taps.mark("stage2", &device)?;
            taps.put("final", &out);
            outs.push(out);
        }
        Ok(outs)
    }
}

/// Stage 2's noise-independent parts, computed once per pair.
pub struct Stage2Shared {
    zqr: Vec<super::update::Zqr>,
    lookup: Lookup,
}
