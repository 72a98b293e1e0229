//! DINOv2 ViT as used by Depth-Anything-V2 (`defomencoder.depth_anything.pretrained`), with
//! the DINOv2 bicubic resize of the learned position-embedding grid.

use candle_core::{Device, Result, Tensor};

use super::config::DepthModelConfig;
use super::layers::{Conv2d, LayerNorm, Linear};
use super::ops::attention;
use super::taps::Taps;
use super::weights::Weights;

/// Cubic-convolution coefficient constant of PyTorch's bicubic mode.
const CUBIC_A: f32 = -0.75;

/// Row-stochastic (out, in) matrix of PyTorch's 1D bicubic interpolation (align_corners=False,
/// antialias off) with the given scale factor: source of output o is (o + 0.5)/scale - 0.5,
/// four taps around floor(source), indices clamped to [0, in-1]. f32 as PyTorch's CPU kernel.
fn bicubic_matrix(input: usize, output: usize, scale_factor: f64) -> Vec<f32> {
    let inv_scale = (1.0 / scale_factor) as f32;
    let conv1 = |x: f32| ((CUBIC_A + 2.0) * x - (CUBIC_A + 3.0)) * x * x + 1.0;
    let conv2 = |x: f32| ((CUBIC_A * x - 5.0 * CUBIC_A) * x + 8.0 * CUBIC_A) * x - 4.0 * CUBIC_A;
    let mut m = vec![0f32; output * input];
    for o in 0..output {
        let real = inv_scale * (o as f32 + 0.5) - 0.5;
        let index = (real.floor() as i64).min(input as i64 - 1);
        let t = (real - index as f32).clamp(0.0, 1.0);
        let coeffs = [
            conv2(t + 1.0),
            conv1(t),
            conv1(1.0 - t),
            conv2((1.0 - t) + 1.0),
        ];
        for (j, c) in coeffs.iter().enumerate() {
            let idx = (index - 1 + j as i64).clamp(0, input as i64 - 1) as usize;
            m[o * input + idx] += c;
        }
    }
    m
}

struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ls1: Option<Tensor>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Option<Tensor>,
    heads: usize,
}

impl Block {
    fn attention(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.heads;
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, n, 3, self.heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let q = crate::kernels::movement::contiguous(&(qkv.get(0)? * (hd as f64).powf(-0.5))?)?;
        let k = crate::kernels::movement::contiguous(&qkv.get(1)?)?;
        let v = crate::kernels::movement::contiguous(&qkv.get(2)?)?;
        let out = crate::kernels::movement::contiguous(&attention(&q, &k, &v)?.transpose(1, 2)?)?
            .reshape((b, n, c))?;
        self.proj.forward(&out)
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let scale = |y: Tensor, ls: &Option<Tensor>| match ls {
            Some(g) => y.broadcast_mul(g),
            None => Ok(y),
        };
        let a = scale(self.attention(&self.norm1.forward(x)?)?, &self.ls1)?;
        let x = (x + a)?;
        let m = self.fc2.forward(&crate::kernels::fused::activation(
            &self.fc1.forward(&self.norm2.forward(&x)?)?,
            crate::kernels::fused::Activation::GeluErf,
        )?)?;
        x + scale(m, &self.ls2)?
    }
}

pub struct DinoVit {
    patch_embed: Conv2d,
    cls_token: Tensor,
    /// (1, 1 + grid*grid, C): class-token row, then the grid row-major.
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    grid: usize,
    offset: f64,
    patch: usize,
    layers: Vec<usize>,
}

impl DinoVit {
    pub fn load(w: &Weights, p: &str, dm: &DepthModelConfig) -> Result<Self> {
        let eps = dm.ln_eps;
        let blocks = (0..dm.depth)
            .map(|i| {
                let b = format!("{p}.blocks.{i}");
                let ls = |name: &str| -> Result<Option<Tensor>> {
                    if dm.layerscale {
                        Ok(Some(w.get(&format!("{b}.{name}.gamma"))?))
                    } else {
                        Ok(None)
                    }
                };
                Ok(Block {
                    norm1: LayerNorm::load(w, &format!("{b}.norm1"), eps)?,
                    qkv: Linear::load(w, &format!("{b}.attn.qkv"))?,
                    proj: Linear::load(w, &format!("{b}.attn.proj"))?,
                    ls1: ls("ls1")?,
                    norm2: LayerNorm::load(w, &format!("{b}.norm2"), eps)?,
                    fc1: Linear::load(w, &format!("{b}.mlp.fc1"))?,
                    fc2: Linear::load(w, &format!("{b}.mlp.fc2"))?,
                    ls2: ls("ls2")?,
                    heads: dm.num_heads,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            patch_embed: Conv2d::load(w, &format!("{p}.patch_embed.proj"), dm.patch_size, 0)?,
            cls_token: w.get(&format!("{p}.cls_token"))?,
            pos_embed: w.get(&format!("{p}.pos_embed"))?,
            blocks,
            norm: LayerNorm::load(w, &format!("{p}.norm"), eps)?,
            grid: dm.pos_grid,
            offset: dm.pos_interp_offset,
            patch: dm.patch_size,
            layers: dm.intermediate_layers.clone(),
        })
    }

    /// Position embedding for a gh x gw token grid (1, 1 + gh*gw, C), DINOv2 style:
    /// bicubic with scale factors ((gh + offset)/grid, (gw + offset)/grid).
    fn position_embedding(&self, gh: usize, gw: usize, dev: &Device) -> Result<Tensor> {
        let g = self.grid;
        if gh == g && gw == g {
            return Ok(self.pos_embed.clone());
        }
        let c = self.pos_embed.dim(2)?;
        let cls = self.pos_embed.narrow(1, 0, 1)?;
        let grid = self
            .pos_embed
            .narrow(1, 1, g * g)?
            .reshape((g, g, c))?
            .permute((2, 0, 1))?
            .contiguous()?; // (C, g, g)
        let wy = Tensor::from_vec(
            bicubic_matrix(g, gh, (gh as f64 + self.offset) / g as f64),
            (gh, g),
            dev,
        )?;
        let wx = Tensor::from_vec(
            bicubic_matrix(g, gw, (gw as f64 + self.offset) / g as f64),
            (gw, g),
            dev,
        )?;
        let resized = wy
            .broadcast_matmul(&grid)?
            .broadcast_matmul(&wx.t()?.contiguous()?)?; // (C, gh, gw)
        let resized = resized
            .permute((1, 2, 0))?
            .contiguous()?
            .reshape((1, gh * gw, c))?;
        Tensor::cat(&[cls, resized], 1)
    }

    /// x: (N, 3, patch*gh, patch*gw) normalised. Returns the intermediate layers, each through
    /// the final norm without the class token, as (N, C, gh, gw). Taps `vit.tokens`, `vit.block<i>`.
    pub fn forward(&self, x: &Tensor, taps: &mut Taps) -> Result<Vec<Tensor>> {
        let (n, _, h, w) = x.dims4()?;
        let (gh, gw) = (h / self.patch, w / self.patch);
        let c = self.cls_token.dim(2)?;
        let tokens = self
            .patch_embed
            .forward(x)?
            .flatten_from(2)?
            .transpose(1, 2)?;
        let cls = self.cls_token.broadcast_as((n, 1, c))?;
        let mut t = Tensor::cat(&[&cls, &tokens], 1)?.broadcast_add(&self.position_embedding(
            gh,
            gw,
            x.device(),
        )?)?;
        taps.put("vit.tokens", &t);
        let mut outs = Vec::new();
        for (i, blk) in self.blocks.iter().enumerate() {
            t = blk.forward(&t)?;
            if self.layers.contains(&i) {
                let o = self.norm.forward(&t)?.narrow(1, 1, gh * gw)?;
                let o = crate::kernels::movement::contiguous(&o.transpose(1, 2)?)?
                    .reshape((n, c, gh, gw))?;
                taps.put(&format!("vit.block{i}"), &o);
                outs.push(o);
            }
        }
        Ok(outs)
    }
}

#[cfg(test)]
mod tests {
    use super::bicubic_matrix;

    /// Against F.interpolate(sin(0..37), scale_factor=(g+0.1)/37, mode="bicubic",
    /// align_corners=False, antialias=False), upsampling (60) and downsampling (20).
    #[test]
    fn bicubic_matches_pytorch() {
        let cases: [(usize, [(usize, f64); 5]); 2] = [
            (
                60,
                [
                    (0, -0.07914751),
                    (1, 0.34320915),
                    (30, -0.53043258),
                    (58, -0.80645126),
                    (59, -1.03350878),
                ],
            ),
            (
                20,
                [
                    (0, 0.34038138),
                    (1, 0.76755017),
                    (10, -0.04727319),
                    (18, 0.87091708),
                    (19, -0.74781775),
                ],
            ),
        ];
        let v: Vec<f32> = (0..37).map(|i| (i as f32).sin()).collect();
        for (g, expected) in cases {
            let m = bicubic_matrix(37, g, (g as f64 + 0.1) / 37.0);
            for (o, e) in expected {
                let got: f32 = (0..37).map(|i| m[o * 37 + i] * v[i]).sum();
                assert!((got as f64 - e).abs() < 1e-5, "g {g} o {o}: {got} vs {e}");
            }
        }
    }
}
