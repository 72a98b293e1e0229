//! The per-iteration cost lookups of the two stages (reference `GeoLookup`, `CorrLookup`).

use candle_core::{Result, Tensor};

use super::kernels::sample1d;
use super::ops::{allpairs_corr, pool_last};

/// A pyramid of 1D signals per pixel, (B*H*W, C, L) per level, each level pooled by 2.
struct Pyramid {
    levels: Vec<Tensor>,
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
    corr: Pyramid,
    radius: usize,
    b: usize,
    h: usize,
    w: usize,
}

impl Lookup {
    /// Stage-1 lookup over the GEV (B, C, D, H, W) and the correlation of fl, fr (B, C, H, W).
    pub fn geo(gev: &Tensor, fl: &Tensor, fr: &Tensor, radius: usize, levels: usize) -> Result<Self> {
        let (b, c, d, h, w) = gev.dims5()?;
        let g = gev.permute((0, 3, 4, 1, 2))?.contiguous()?.reshape((b * h * w, c, d))?;
        let mut lookup = Self::corr(fl, fr, radius, levels)?;
        lookup.gev = Some(Pyramid::new(g, levels)?);
        Ok(lookup)
    }

    /// Stage-2 lookup: all-pairs correlation pyramid of fl, fr (B, C, H, W).
    pub fn corr(fl: &Tensor, fr: &Tensor, radius: usize, levels: usize) -> Result<Self> {
        let (b, _, h, w) = fl.dims4()?;
        let corr = allpairs_corr(fl, fr)?.reshape((b * h * w, 1, w))?;
        Ok(Self { gev: None, corr: Pyramid::new(corr, levels)?, radius, b, h, w })
    }

    /// Lookup features at disparity `disp` (B, 1, H, W) -> (B, channels, H, W).
    pub fn sample(&self, disp: &Tensor) -> Result<Tensor> {
        let (b, h, w) = (self.b, self.h, self.w);
        let m = b * h * w;
        let dev = disp.device();
        let r = self.radius as f32;
        let offsets = Tensor::arange_step(-r, r + 0.5, 1.0, dev)?.reshape((1, 2 * self.radius + 1))?;
        let d = disp.reshape((m, 1))?;
        let xs = Tensor::arange(0f32, w as f32, dev)?
            .reshape((1, 1, w))?
            .broadcast_as((b, h, w))?
            .contiguous()?
            .reshape((m, 1))?;
        let x_minus_d = (xs - &d)?;
        let mut out = Vec::new();
        for (i, corr) in self.corr.levels.iter().enumerate() {
            let s = (1usize << i) as f64;
            if let Some(gev) = &self.gev {
                let pos = (&d / s)?.broadcast_add(&offsets)?;
                out.push(sample1d(&gev.levels[i], &pos)?.reshape((m, ()))?);
            }
            let pos = (&x_minus_d / s)?.broadcast_add(&offsets)?;
            out.push(sample1d(corr, &pos)?.reshape((m, ()))?);
        }
        let out = Tensor::cat(&out, 1)?;
        let ch = out.dim(1)?;
        out.reshape((b, h, w, ch))?.permute((0, 3, 1, 2))?.contiguous()
    }
}
