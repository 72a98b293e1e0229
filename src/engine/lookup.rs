//! The per-iteration cost lookups of the two stages (reference `GeoLookup`, `CorrLookup`).

use candle_core::{DType, Result, Tensor};

use super::ops::{allpairs_corr, pool_last};
use crate::kernels::{corr_sample, sample1d, sample_into};

/// A pyramid of 1D signals per pixel, (B*H*W, C, L) per level, each level pooled by 2.
struct Pyramid {
    levels: Vec<Tensor>,
}

/// Largest stored stage-2 correlation pyramid; a larger one (wide images) is computed at
/// the looked-up positions instead, so memory stays linear in the pixel count.
pub const CORR_STORE_BYTES: usize = 256 << 20;

/// The stage-2 correlation: stored as a pyramid, or its factors for on-the-fly lookup:
/// the left features (B*H*W, C) scaled by 1/sqrt(C), and per level the right features
/// (B*H, W_i, C) average-pooled along x.
enum Correlation {
    Stored(Pyramid),
    OnTheFly { left: Tensor, right: Vec<Tensor> },
}

impl Pyramid {
    fn new(base: Tensor, n: usize) -> Result<Self> {
        let mut levels = vec![base];
        for _ in 1..n {
            let next = pool_last(levels.last().unwrap())?;
            levels.push(next);
        }
        Ok(Self { levels })
    }
}

/// Stage lookup. Stage 1 (`geo`): GEV along D at d/2^i + k and the correlation along x' at
/// (x - d)/2^i + k, per level [gev, corr]. Stage 2: the correlation only.
pub struct Lookup {
    gev: Option<Pyramid>,
    corr: Correlation,
    radius: usize,
    b: usize,
    h: usize,
    w: usize,
}

impl Lookup {
    /// Stage-1 lookup over the GEV (B, C, D, H, W) and the correlation of fl, fr (B, C, H, W).
    pub fn geo(
        gev: &Tensor,
        fl: &Tensor,
        fr: &Tensor,
        radius: usize,
        levels: usize,
    ) -> Result<Self> {
        let (b, c, d, h, w) = gev.dims5()?;
        let g = crate::kernels::movement::contiguous(&gev.permute((0, 3, 4, 1, 2))?)?.reshape((
            b * h * w,
            c,
            d,
        ))?;
        // Stage 1 keeps its correlation stored (1/8 scale: an eighth of stage 2's at most).
        let corr = allpairs_corr(fl, fr)?.reshape((b * h * w, 1, w))?;
        let mut lookup = Self {
            gev: None,
            corr: Correlation::Stored(Pyramid::new(corr, levels)?),
            radius,
            b,
            h,
            w,
        };
        lookup.gev = Some(Pyramid::new(g, levels)?);
        Ok(lookup)
    }

    /// Stage-2 lookup: all-pairs correlation pyramid of fl, fr (B, C, H, W).
    pub fn corr(fl: &Tensor, fr: &Tensor, radius: usize, levels: usize) -> Result<Self> {
        let (b, c, h, w) = fl.dims4()?;
        let stored_bytes = b * h * w * w * 4 * 3 / 2; // level 0 and the halved levels after it
        let corr =
            if stored_bytes <= CORR_STORE_BYTES || !fl.device().is_cpu() {
                let corr = allpairs_corr(fl, fr)?.reshape((b * h * w, 1, w))?;
                Correlation::Stored(Pyramid::new(corr, levels)?)
            } else {
                let left = fl
                    .permute((0, 2, 3, 1))?
                    .affine(1.0 / (c as f64).sqrt(), 0.0)?
                    .reshape((b * h * w, c))?;
                let mut right =
                    vec![
                        crate::kernels::movement::contiguous(&fr.permute((0, 2, 3, 1))?)?
                            .reshape((b * h, w, c))?,
                    ];
                for _ in 1..levels {
                    let prev = right.last().unwrap();
                    let n = prev.dim(1)? / 2;
                    right.push(
                        prev.narrow(1, 0, 2 * n)?
                            .reshape((b * h, n, 2, c))?
                            .mean(2)?,
                    );
                }
                Correlation::OnTheFly { left, right }
            };
        Ok(Self {
            gev: None,
            corr,
            radius,
            b,
            h,
            w,
        })
    }

    /// Lookup features at disparity `disp` (B, 1, H, W) -> (B, channels, H, W): on the CPU
    /// each stored level sampled straight into its channels (kernels::sample_into), else
    /// the composition.
    pub fn sample(&self, disp: &Tensor) -> Result<Tensor> {
        let Correlation::Stored(corr) = &self.corr else {
            return self.sample_composed(disp);
        };
        if !(disp.device().is_cpu() && disp.dtype() == DType::F32) {
            return self.sample_composed(disp);
        }
        let k = 2 * self.radius + 1;
        let gev_channels = match &self.gev {
            Some(g) => g.levels[0].dim(1)?,
            None => 0,
        };
        let levels = corr.levels.len();
        let out = Tensor::zeros(
            (self.b, levels * (gev_channels + 1) * k, self.h, self.w),
            DType::F32,
            disp.device(),
        )?;
        let mut channel = 0;
        for i in 0..levels {
            let scale = (1usize << i) as f32;
            if let Some(gev) = &self.gev {
                sample_into(
                    &out,
                    &gev.levels[i],
                    disp,
                    channel,
                    scale,
                    self.radius,
                    false,
                )?;
                channel += gev_channels * k;
            }
            sample_into(
                &out,
                &corr.levels[i],
                disp,
                channel,
                scale,
                self.radius,
                true,
            )?;
            channel += k;
        }
        Ok(out)
    }

    /// [`Lookup::sample`] as candle ops with the sample1d kernel (the path off the CPU and for
    /// the on-the-fly correlation).
    pub fn sample_composed(&self, disp: &Tensor) -> Result<Tensor> {
        let (b, h, w) = (self.b, self.h, self.w);
        let m = b * h * w;
        let dev = disp.device();
        let r = self.radius as f32;
        let offsets =
            Tensor::arange_step(-r, r + 0.5, 1.0, dev)?.reshape((1, 2 * self.radius + 1))?;
        let d = disp.reshape((m, 1))?;
        let xs = Tensor::arange(0f32, w as f32, dev)?
            .reshape((1, 1, w))?
            .broadcast_as((b, h, w))?
            .contiguous()?
            .reshape((m, 1))?;
        let x_minus_d = (xs - &d)?;
        let mut out = Vec::new();
        let levels = match &self.corr {
            Correlation::Stored(p) => p.levels.len(),
            Correlation::OnTheFly { right, .. } => right.len(),
        };
        for i in 0..levels {
            let s = (1usize << i) as f64;
            if let Some(gev) = &self.gev {
                let pos = (&d / s)?.broadcast_add(&offsets)?;
                out.push(sample1d(&gev.levels[i], &pos)?.reshape((m, ()))?);
            }
            let pos = (&x_minus_d / s)?.broadcast_add(&offsets)?;
            out.push(match &self.corr {
                Correlation::Stored(p) => sample1d(&p.levels[i], &pos)?.reshape((m, ()))?,
                Correlation::OnTheFly { left, right } => corr_sample(left, &right[i], &pos, w)?,
            });
        }
        let out = Tensor::cat(&out, 1)?;
        let ch = out.dim(1)?;
        crate::kernels::movement::contiguous(&out.reshape((b, h, w, ch))?.permute((0, 3, 1, 2))?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The on-the-fly correlation against the stored pyramid, on the same inputs.
    #[test]
    fn on_the_fly_correlation_matches_the_stored_pyramid() {
        let dev = Device::Cpu;
        let (b, c, h, w) = (1, 16, 5, 37);
        let fl = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
        let fr = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
        let disp = Tensor::rand(0f32, 1.0, (b, 1, h, w), &dev)
            .unwrap()
            .affine(45.0, -4.0)
            .unwrap();
        for levels in [1, 2, 3] {
            let stored = Lookup::corr(&fl, &fr, 4, levels).unwrap();
            assert!(matches!(stored.corr, Correlation::Stored(_)));
            let mut fly = Lookup::corr(&fl, &fr, 4, levels).unwrap();
            // Force the on-the-fly form on this small input.
            let left = fl
                .permute((0, 2, 3, 1))
                .unwrap()
                .affine(1.0 / (c as f64).sqrt(), 0.0)
                .unwrap()
                .reshape((b * h * w, c))
                .unwrap();
            let mut right = vec![fr
                .permute((0, 2, 3, 1))
                .unwrap()
                .contiguous()
                .unwrap()
                .reshape((b * h, w, c))
                .unwrap()];
            for _ in 1..levels {
                let prev = right.last().unwrap();
                let n = prev.dim(1).unwrap() / 2;
                right.push(
                    prev.narrow(1, 0, 2 * n)
                        .unwrap()
                        .reshape((b * h, n, 2, c))
                        .unwrap()
                        .mean(2)
                        .unwrap(),
                );
            }
            fly.corr = Correlation::OnTheFly { left, right };
            let a = stored
                .sample(&disp)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let f = fly
                .sample(&disp)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let scale = a.iter().fold(0f32, |m, v| m.max(v.abs()));
            let diff = a
                .iter()
                .zip(&f)
                .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(
                diff <= 1e-5 * scale.max(1.0),
                "levels {levels}: max diff {diff} (scale {scale})"
            );
        }
    }

    /// The fused lookup (each level sampled into its channels) gives the composition's values
    /// bit for bit: stage 1 (GEV and correlation) and stage 2 (correlation), 1-3 levels, a
    /// batch of two, disparities reaching past both ends of the signals.
    #[test]
    fn fused_lookup_matches_the_composition() {
        let dev = Device::Cpu;
        let (b, c, h, w, d) = (2, 8, 4, 23, 6);
        let fl = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
        let fr = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
        let gev = Tensor::randn(0f32, 1.0, (b, 3, d, h, w), &dev).unwrap();
        let disp = Tensor::rand(0f32, 1.0, (b, 1, h, w), &dev)
            .unwrap()
            .affine(30.0, -5.0)
            .unwrap();
        for levels in [1, 2, 3] {
            for lookup in [
                Lookup::geo(&gev, &fl, &fr, 4, levels).unwrap(),
                Lookup::corr(&fl, &fr, 3, levels).unwrap(),
            ] {
                let fused = lookup.sample(&disp).unwrap();
                let composed = lookup.sample_composed(&disp).unwrap();
                assert_eq!(fused.dims(), composed.dims());
                let (a, e) = (
                    fused.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    composed.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                );
                assert_eq!(a, e, "levels {levels}, geo {}", lookup.gev.is_some());
            }
        }
    }
}
