//! StereoDiT: patch encoder (attention with 2D RoPE, AdaLN-Zero) and a pixel decoder of
//! per-patch MLPs whose weights are generated from the encoder tokens (PixNerd-style).

use candle_core::{Device, Result, Tensor, D};

use super::config::Config;
use super::layers::{Conv2d, LayerNorm, Linear, RmsNorm};
use super::ops::attention;
use super::taps::Taps;
use super::weights::Weights;

/// [cos(t*scale*f_k), sin(t*scale*f_k)], f_k = exp(-ln(1e4) k / (dim/2)); f32 arithmetic in
/// the reference's order so the (large) arguments round the same way.
fn timestep_features(t: f32, dim: usize, scale: f32, dev: &Device) -> Result<Tensor> {
    let half = dim / 2;
    let c = -(10000f64.ln()) as f32;
    let ts = t * scale;
    let args: Vec<f32> = (0..half)
        .map(|k| ts * ((c * k as f32) / half as f32).exp())
        .collect();
    let feats: Vec<f32> = args
        .iter()
        .map(|a| a.cos())
        .chain(args.iter().map(|a| a.sin()))
        .collect();
    Tensor::from_vec(feats, (1, dim), dev)
}

/// cos/sin tables (L, hd/2) of the 2D RoPE: columns [0, n) rotate by the token row, [n, 2n)
/// by its column, n = hd/4, frequency theta^(-j/n).
fn rope_tables(
    gh: usize,
    gw: usize,
    head_dim: usize,
    theta: f64,
    dev: &Device,
) -> Result<(Tensor, Tensor)> {
    let n = head_dim / 4;
    let theta = theta as f32;
    let freqs: Vec<f32> = (0..n).map(|j| theta.powf(-(j as f32) / n as f32)).collect();
    let mut cos = Vec::with_capacity(gh * gw * 2 * n);
    let mut sin = Vec::with_capacity(gh * gw * 2 * n);
    for row in 0..gh {
        for col in 0..gw {
            for pos in [row, col] {
                for f in &freqs {
                    let a = pos as f32 * f;
                    cos.push(a.cos());
                    sin.push(a.sin());
                }
            }
        }
    }
    let l = gh * gw;
    Ok((
        Tensor::from_vec(cos, (l, 2 * n), dev)?,
        Tensor::from_vec(sin, (l, 2 * n), dev)?,
    ))
}

/// x (B, heads, L, hd): pairs (x[2j], x[2j+1]) -> (a cos - b sin, a sin + b cos).
fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let (b, h, l, hd) = x.dims4()?;
    let pairs = x.reshape((b, h, l, hd / 2, 2))?;
    let a = pairs.narrow(4, 0, 1)?.squeeze(4)?;
    let bb = pairs.narrow(4, 1, 1)?.squeeze(4)?;
    let ra = (a.broadcast_mul(cos)? - bb.broadcast_mul(sin)?)?;
    let rb = (a.broadcast_mul(sin)? + bb.broadcast_mul(cos)?)?;
    Tensor::stack(&[ra, rb], 4)?.reshape((b, h, l, hd))
}

struct Attention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
}

impl Attention {
    fn forward(&self, x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
        let (b, l, c) = x.dims3()?;
        let hd = c / self.heads;
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, l, 3, self.heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let q = apply_rope(
            &crate::kernels::movement::contiguous(&qkv.get(0)?)?,
            cos,
            sin,
        )?;
        let k = apply_rope(
            &crate::kernels::movement::contiguous(&qkv.get(1)?)?,
            cos,
            sin,
        )?;
        let v = crate::kernels::movement::contiguous(&qkv.get(2)?)?;
        let out = attention(&(q * (hd as f64).powf(-0.5))?, &k, &v)?;
        let out =
            crate::kernels::movement::contiguous(&out.transpose(1, 2)?)?.reshape((b, l, c))?;
        self.proj.forward(&out)
    }
}

/// x * (1 + scale) + shift with (B, C) modulations broadcast over tokens.
fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    x.broadcast_mul(&(scale + 1.0)?.unsqueeze(1)?)?
        .broadcast_add(&shift.unsqueeze(1)?)
}

struct DitBlock {
    attn: Attention,
    fc1: Linear,
    fc2: Linear,
    ada: Linear,
    norm: LayerNorm,
}

impl DitBlock {
    fn forward(&self, x: &Tensor, c_silu: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
        let m = self.ada.forward(c_silu)?.chunk(6, D::Minus1)?;
        let (sh1, sc1, g1, sh2, sc2, g2) = (&m[0], &m[1], &m[2], &m[3], &m[4], &m[5]);
        let a = self
            .attn
            .forward(&modulate(&self.norm.forward(x)?, sh1, sc1)?, cos, sin)?;
        let x = (x + a.broadcast_mul(&g1.unsqueeze(1)?)?)?;
        let h = modulate(&self.norm.forward(&x)?, sh2, sc2)?;
        let f = self.fc2.forward(&crate::kernels::fused::activation(
            &self.fc1.forward(&h)?,
            crate::kernels::fused::Activation::GeluErf,
        )?)?;
        x + f.broadcast_mul(&g2.unsqueeze(1)?)?
    }
}

/// Most bytes one per-pixel temporary of the pixel decoder may hold (see StereoDit::forward).
const DECODER_BLOCK_BYTES: usize = 8 << 20;
/// Patch tokens a chunk of the pixel decoder aims at (whole rows of patches, at least one).
const DECODER_CHUNK_TOKENS: usize = 256;

/// How the pixel decoder splits an image of height h (patch p, gw patches per row) whose
/// cost map has `cost_rows` rows: patch rows per chunk, and cost rows per patch row. Chunks
/// split the cost map too, so each patch row must span whole cost rows; else the image is
/// one chunk with the whole cost map (None).
fn decoder_chunks(h: usize, cost_rows: usize, p: usize, gw: usize) -> (usize, Option<usize>) {
    let gh = (h / p.max(1)).max(1);
    let f = h.checked_div(cost_rows).unwrap_or(0);
    match f > 0 && f * cost_rows == h && p.is_multiple_of(f) {
        true => ((DECODER_CHUNK_TOKENS / gw.max(1)).clamp(1, gh), Some(p / f)),
        false => (gh, None),
    }
}

/// x + silu(rms(x) @ W1) @ W2 with (W1 | W2) generated from the patch token.
struct NerfBlock {
    generator: Linear,
    norm: RmsNorm,
    hx: usize,
    ratio: usize,
}

impl NerfBlock {
    /// The per-patch weights (N, 2 hx^2 ratio) generated from the patch tokens z (N, hidden).
    fn params(&self, z: &Tensor) -> Result<Tensor> {
        self.generator.forward(z)
    }

    fn forward(&self, x: &Tensor, params: &Tensor) -> Result<Tensor> {
        crate::kernels::fused::nerf_block(
            x,
            params,
            self.norm.weight(),
            self.hx,
            self.ratio,
            self.norm.eps(),
        )
    }
}

/// (P*P, K*K) features of pixel (i, j) inside a patch: cos(pi fx (j+.5)/P) cos(pi fy (i+.5)/P).
fn patch_pos_features(p: usize, k: usize, dev: &Device) -> Result<Tensor> {
    let pi = std::f32::consts::PI;
    let cu = |pos: usize, f: usize| ((pi * ((pos as f32 + 0.5) / p as f32)) * f as f32).cos();
    let mut out = Vec::with_capacity(p * p * k * k);
    for i in 0..p {
        for j in 0..p {
            for fy in 0..k {
                for fx in 0..k {
                    out.push(cu(i, fy) * cu(j, fx));
                }
            }
        }
    }
    Tensor::from_vec(out, (p * p, k * k), dev)
}

/// `dec_embed` split by input group. The cost features are embedded at the stage resolution and
/// only the embedding is nearest-upsampled (a per-pixel linear map commutes with nearest
/// upsampling), and the position features, the same in every patch, are embedded once.
struct PixelEmbed {
    /// (1 + Cu + P*P, hx): the disparity column and the Cu photometric ones, then the position
    /// features embedded plus the bias (fused::pixel_embed's table).
    table: Tensor,
    /// (hx, Cc, 1, 1) 1x1 kernel of the cost features.
    w_cost: Tensor,
}

impl PixelEmbed {
    /// `photometric`: the Cu channels of U (config dit.photometric).
    fn load(
        w: &Weights,
        prefix: &str,
        patch: usize,
        pos_freqs: usize,
        photometric: usize,
        dev: &Device,
    ) -> Result<Self> {
        let weight = w.get(&format!("{prefix}.weight"))?; // (hx, 1 + Cc + Cu + K*K)
        let bias = w.get(&format!("{prefix}.bias"))?;
        let (hx, f) = weight.dims2()?;
        let k2 = pos_freqs * pos_freqs;
        let fixed = 1 + photometric + k2;
        if f < fixed {
            candle_core::bail!("{prefix}: {f} input features, fewer than the {fixed} fixed ones (is dit.photometric right?)");
        }
        let cc = f - fixed;
        let w_pos = weight.narrow(1, 1 + cc + photometric, k2)?;
        let pos = patch_pos_features(patch, pos_freqs, dev)?;
        let pos_bias = pos.matmul(&w_pos.t()?)?.broadcast_add(&bias)?;
        Ok(Self {
            table: Tensor::cat(
                &[
                    weight.narrow(1, 0, 1)?.t()?,
                    weight.narrow(1, 1 + cc, photometric)?.t()?,
                    pos_bias,
                ],
                0,
            )?
            .contiguous()?,
            w_cost: weight
                .narrow(1, 1, cc)?
                .contiguous()?
                .reshape((hx, cc, 1, 1))?,
        })
    }

    /// Channels of the embedding (hx).
    fn width(&self) -> Result<usize> {
        self.table.dim(1)
    }

    /// xs (B, 1, H, W), unc (B, Cu, H, W), cost (B, Cc, H/s, W/s). Returns (B*L, P*P, hx),
    /// pixels grouped per patch (row-major patches, row-major pixels inside).
    fn forward(&self, xs: &Tensor, cost: &Tensor, unc: &Tensor, patch: usize) -> Result<Tensor> {
        let cost = crate::kernels::conv2d(cost, &self.w_cost, None, 0, 1)?;
        crate::kernels::fused::pixel_embed(&Tensor::cat(&[xs, unc], 1)?, &cost, &self.table, patch)
            .map_err(|e| candle_core::Error::Msg(format!("StereoDiT: {e}")))
    }
}

pub struct StereoDit {
    x_embed: Conv2d,
    t_mlp0: Linear,
    t_mlp2: Linear,
    blocks: Vec<DitBlock>,
    final_ada: Linear,
    ln: LayerNorm,
    dec_embed: PixelEmbed,
    dec_blocks: Vec<NerfBlock>,
    dec_norm: RmsNorm,
    dec_head: Linear,
    /// (1, Cu, 1, 1): the "lk" configs' linear path from U straight to the velocity
    /// (reference `dec_skip`); None for the paper's one-channel U.
    dec_skip: Option<Tensor>,
    patch: usize,
    hidden: usize,
    heads: usize,
    theta: f64,
    t_freq_dim: usize,
    t_scale: f64,
    s_d: f64,
}

impl StereoDit {
    /// `prefix` is `dit1` or `dit2`; `stage` 0 or 1 picks the depths.
    pub fn load(w: &Weights, cfg: &Config, prefix: &str, stage: usize) -> Result<Self> {
        let d = &cfg.dit;
        let dev = w
            .get(&format!("{prefix}.dec_embed.weight"))?
            .device()
            .clone();
        let dev = &dev;
        let lin = |name: &str| Linear::load(w, &format!("{prefix}.{name}"));
        let blocks = (0..d.enc_depth[stage])
            .map(|i| {
                let b = format!("blocks.{i}");
                Ok(DitBlock {
                    attn: Attention {
                        qkv: lin(&format!("{b}.attn.qkv"))?,
                        proj: lin(&format!("{b}.attn.proj"))?,
                        heads: d.num_heads,
                    },
                    fc1: lin(&format!("{b}.mlp.fc1"))?,
                    fc2: lin(&format!("{b}.mlp.fc2"))?,
                    ada: lin(&format!("{b}.adaLN_modulation.1"))?,
                    norm: LayerNorm::plain(d.ln_eps),
                })
            })
            .collect::<Result<_>>()?;
        let dec_blocks = (0..d.dec_depth[stage])
            .map(|i| {
                Ok(NerfBlock {
                    generator: lin(&format!("dec_blocks.{i}.param_generator"))?,
                    norm: RmsNorm::load(w, &format!("{prefix}.dec_blocks.{i}.norm"), d.rms_eps)?,
                    hx: d.dec_hidden,
                    ratio: d.dec_ratio,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            x_embed: Conv2d::load(w, &format!("{prefix}.x_embedder.proj"), d.patch_size, 0)?,
            t_mlp0: lin("t_embedder.mlp.0")?,
            t_mlp2: lin("t_embedder.mlp.2")?,
            blocks,
            final_ada: lin("final_adaLN.1")?,
            ln: LayerNorm::plain(d.ln_eps),
            dec_embed: PixelEmbed::load(
                w,
                &format!("{prefix}.dec_embed"),
                d.patch_size,
                d.dec_pos_freqs,
                d.photometric.channels(),
                dev,
            )?,
            dec_blocks,
            dec_norm: RmsNorm::load(w, &format!("{prefix}.dec_norm"), d.rms_eps)?,
            dec_head: lin("dec_head")?,
            dec_skip: match d.photometric.channels() {
                1 => None,
                cu => Some(
                    w.get(&format!("{prefix}.dec_skip.weight"))?
                        .reshape((1, cu, 1, 1))?,
                ),
            },
            patch: d.patch_size,
            hidden: d.hidden,
            heads: d.num_heads,
            theta: d.rope_theta,
            t_freq_dim: d.t_freq_dim,
            t_scale: d.t_scale,
            s_d: cfg.s_d,
        })
    }

    /// Velocity (B, 1, H, W) at disparity x (B, 1, H, W) (full padded resolution), time t, cost
    /// features at the stage resolution (B, Cc, H/s, W/s; each feeds its s x s pixels) and
    /// photometric features (B, Cu, H, W; ops::PhotometricInput). Taps `<prefix>z`.
    pub fn forward(
        &self,
        x: &Tensor,
        t: f64,
        cost: &Tensor,
        unc: &Tensor,
        taps: &mut Taps,
        prefix: &str,
    ) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        let p = self.patch;
        let (gh, gw) = (h / p, w / p);
        let l = gh * gw;
        let dev = x.device();
        let xs = (x / self.s_d)?;
        let mut tok = crate::kernels::movement::contiguous(
            &self
                .x_embed
                .forward(&xs)?
                .flatten_from(2)?
                .transpose(1, 2)?,
        )?; // (B, L, h)
        let tfeat = timestep_features(t as f32, self.t_freq_dim, self.t_scale as f32, dev)?;
        let c = self
            .t_mlp2
            .forward(&self.t_mlp0.forward(&tfeat)?.silu()?)?
            .broadcast_as((b, self.hidden))?
            .contiguous()?;
        let c_silu = c.silu()?;
        let (cos, sin) = rope_tables(gh, gw, self.hidden / self.heads, self.theta, dev)?;
        for blk in &self.blocks {
            tok = blk.forward(&tok, &c_silu, &cos, &sin)?;
        }
        let m = self.final_ada.forward(&c_silu)?.chunk(2, D::Minus1)?;
        let z = modulate(&self.ln.forward(&tok)?, &m[0], &m[1])?; // (B, L, h)
        taps.put(&format!("{prefix}z"), &z);

        // Pixel decoder over each patch's pixels, a chunk of patch rows at a time: the chunk's
        // pixel embedding (B*L, P*P, hx) and its tokens' generated weights (2 hx^2 ratio floats
        // per token and block) are made per chunk, so neither is held for the whole image
        // (stereoflow-s's StereoDiT_1/4 held 0.6 GB of generated weights at 1482x1000).
        // Inside a chunk, blocks of patches keep the per-pixel temporaries (hx * ratio
        // channels) a few MB, reused by the allocator instead of fresh pages.
        let zf = z.reshape((b * l, self.hidden))?;
        let (chunk_rows, cost_unit) = decoder_chunks(h, cost.dim(2)?, p, gw);
        let widest = self
            .dec_blocks
            .iter()
            .map(|blk| blk.hx * blk.ratio)
            .max()
            .unwrap_or(1)
            .max(self.dec_embed.width()?);
        let per_block = (DECODER_BLOCK_BYTES / (p * p * widest * 4).max(1)).max(1);
        let mut parts = Vec::new();
        for bi in 0..b {
            for gy in (0..gh).step_by(chunk_rows) {
                let rows = chunk_rows.min(gh - gy);
                let band =
                    |t: &Tensor, unit: usize| t.narrow(0, bi, 1)?.narrow(2, gy * unit, rows * unit);
                let cost_band = match cost_unit {
                    Some(unit) => band(cost, unit)?,
                    None => cost.narrow(0, bi, 1)?,
                };
                let y = self
                    .dec_embed
                    .forward(&band(&xs, p)?, &cost_band, &band(unc, p)?, p)?;
                let tokens = zf.narrow(0, bi * l + gy * gw, rows * gw)?;
                let params = self
                    .dec_blocks
                    .iter()
                    .map(|blk| blk.params(&tokens))
                    .collect::<Result<Vec<_>>>()?;
                for start in (0..rows * gw).step_by(per_block) {
                    let n = per_block.min(rows * gw - start);
                    let mut yb = y.narrow(0, start, n)?;
                    for (blk, p) in self.dec_blocks.iter().zip(&params) {
                        yb = blk.forward(&yb, &p.narrow(0, start, n)?)?;
                    }
                    parts.push(self.dec_head.forward(&self.dec_norm.forward(&yb)?)?);
                }
            }
        }
        let head = Tensor::cat(&parts, 0)?; // (B*L, P*P, 1)
        let mut v = crate::kernels::movement::contiguous(
            &head.reshape((b, gh, gw, p, p))?.permute((0, 1, 3, 2, 4))?,
        )?
        .reshape((b, 1, h, w))?;
        if let Some(skip) = &self.dec_skip {
            v = (v + crate::kernels::conv2d(unc, skip, None, 0, 1)?)?;
        }
        v * self.s_d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Chunks of whole patch rows whose cost rows tile the cost map exactly; a patch that
    /// does not span whole cost rows (patch 4 or 12 over a 1/8 map) keeps the image whole.
    #[test]
    fn decoder_chunks_cover_the_cost_map() {
        // (h, cost rows, patch, patches per row)
        for &(h, cost_rows, p, gw) in &[
            (256, 64, 16, 32),
            (1024, 256, 16, 96),
            (2048, 256, 16, 188),
            (64, 8, 16, 4),
            (256, 32, 4, 128),
            (192, 24, 12, 16),
            (100, 0, 4, 2),
        ] {
            let gh = h / p;
            let (rows, unit) = decoder_chunks(h, cost_rows, p, gw);
            assert!(
                rows >= 1 && rows <= gh.max(1),
                "case {:?}: {rows} rows",
                (h, cost_rows, p)
            );
            match unit {
                Some(u) => {
                    assert_eq!(u * gh, cost_rows, "case {:?}", (h, cost_rows, p));
                    assert!(rows * gw <= DECODER_CHUNK_TOKENS || rows == 1);
                }
                None => {
                    assert_eq!(rows, gh.max(1));
                    assert!(
                        cost_rows == 0 || p % (h / cost_rows) != 0,
                        "case {:?} need not be whole",
                        (h, cost_rows, p)
                    );
                }
            }
        }
    }
}
