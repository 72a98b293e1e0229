//! Parameter-free operations of the graph (weights-spec/README.md section 3 and
//! scripts/reference/ops.py), written with candle primitives.

use candle_core::{DType, Result, Tensor, D};

use super::config::Photometric;

/// Replicate-padding amounts (top, bottom, left, right) to a multiple; odd pixel bottom/right.
pub fn pad_amounts(h: usize, w: usize, multiple: usize) -> [usize; 4] {
    let ph = (multiple - h % multiple) % multiple;
    let pw = (multiple - w % multiple) % multiple;
    [ph / 2, ph - ph / 2, pw / 2, pw - pw / 2]
}

/// Replicate padding of (B, C, H, W).
pub fn pad_replicate(x: &Tensor, pads: [usize; 4]) -> Result<Tensor> {
    match crate::kernels::movement::pad_replicate(x, pads)? {
        Some(p) => Ok(p),
        None => pad_replicate_composed(x, pads),
    }
}

/// pad_replicate from candle's ops (other devices and dtypes; the parallel copy's reference).
pub fn pad_replicate_composed(x: &Tensor, pads: [usize; 4]) -> Result<Tensor> {
    let [t, b, l, r] = pads;
    x.pad_with_same(3, l, r)?.pad_with_same(2, t, b)
}

/// Removes the padding added by `pad_replicate`.
pub fn crop(x: &Tensor, pads: [usize; 4]) -> Result<Tensor> {
    let [t, b, l, r] = pads;
    let (h, w) = (x.dim(D::Minus2)?, x.dim(D::Minus1)?);
    let rank = x.rank();
    x.narrow(rank - 2, t, h - t - b)?
        .narrow(rank - 1, l, w - l - r)
}

// InstanceNorm2d (no affine) and softmax are fused kernels on the CPU.
pub use crate::kernels::fused::softmax;

pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    crate::kernels::fused::activation(x, crate::kernels::fused::Activation::Sigmoid)
}

pub fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    x.maximum(&(x * slope)?)
}

/// Most bytes one block of attention scores may hold; larger score matrices
/// are computed a block of query rows at a time.
pub const ATTENTION_BLOCK_BYTES: usize = 32 << 20;

/// softmax(q k^T) v for (B, H, L, D) inputs, `q` already scaled. On the CPU
/// in f32 and bf16 this is kernels::attention (scores in cache, per block of
/// query rows). Elsewhere (CUDA) each query row's softmax needs only its own
/// scores, so the rows are taken in blocks: the same values as the whole
/// matrix at once, with memory linear in L instead of quadratic (a 2964x1988
/// pair has 24k StereoDiT tokens: 2.3 GB of scores per head in one piece).
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    if let Some(out) = crate::kernels::attention(q, k, v)? {
        return Ok(out);
    }
    let (b, h, l, _) = q.dims4()?;
    let keys = k.dim(2)?;
    let kt = k.t()?.contiguous()?;
    let rows = (ATTENTION_BLOCK_BYTES / (b * h * keys * 4).max(1)).max(1);
    if rows >= l {
        return softmax(&q.matmul(&kt)?, 3)?.matmul(v);
    }
    let blocks = (0..l)
        .step_by(rows)
        .map(|start| {
            let qb = q.narrow(2, start, rows.min(l - start))?.contiguous()?;
            softmax(&qb.matmul(&kt)?, 3)?.matmul(v)
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&blocks, 2)
}

/// warped(b, c, y, x) = img_r(b, c, y, x - disp(b, 0, y, x)) with 1D linear sampling.
pub fn warp_right_to_left(img_r: &Tensor, disp: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = img_r.dims4()?;
    let xs = Tensor::arange(0f32, w as f32, img_r.device())?
        .to_dtype(disp.dtype())?
        .reshape((1, 1, w))?;
    let pos = xs.broadcast_sub(&disp.squeeze(1)?)?.reshape((b * h, w))?;
    let rows = crate::kernels::movement::contiguous(&img_r.permute((0, 2, 1, 3))?)?.reshape((
        b * h,
        c,
        w,
    ))?;
    let out = crate::kernels::sample1d(&rows, &pos)?;
    crate::kernels::movement::contiguous(&out.reshape((b, h, c, w))?.permute((0, 2, 1, 3))?)
}

/// U = mean over RGB of |I_l - warp(I_r, d)| on [0, 1] images (inputs 0..255).
pub fn warp_uncertainty(img_l: &Tensor, img_r: &Tensor, disp: &Tensor) -> Result<Tensor> {
    match crate::kernels::warp_uncertainty(img_l, img_r, disp)? {
        Some(u) => Ok(u),
        None => warp_uncertainty_composed(img_l, img_r, disp),
    }
}

/// warp_uncertainty from candle's ops (other devices and dtypes; the fused pass's reference).
pub fn warp_uncertainty_composed(img_l: &Tensor, img_r: &Tensor, disp: &Tensor) -> Result<Tensor> {
    let il = (img_l / 255.0)?;
    let ir = (img_r / 255.0)?;
    (il - warp_right_to_left(&ir, disp)?)?
        .abs()?
        .mean_keepdim(1)
}

/// The "lk" photometric features' constants (reference ops.LK_*): window, std floor,
/// regulariser, step clamp in pixels.
const LK_WINDOW: usize = 7;
const LK_FLOOR: f64 = 0.02;
const LK_EPS: f64 = 1e-2;
const LK_CLAMP: f64 = 2.0;

/// (I - mean_k) / sqrt(var_k + floor^2) per channel over k x k windows (kernels::box_mean):
/// what is left does not change with a gain or bias between the two views; the floor inside
/// the root keeps flat regions (var ~ 0, all rounding) well conditioned.
pub fn local_normalize(img: &Tensor, k: usize, floor: f64) -> Result<Tensor> {
    let m = crate::kernels::box_mean(img, k)?;
    let var = (crate::kernels::box_mean(&img.sqr()?, k)? - m.sqr()?)?.maximum(0.0)?;
    (img - m)? / (var + floor * floor)?.sqrt()?
}

/// The locally normalised views lk_features reads ((B, C, H, W)): n = local_normalize(I /
/// 255), computed in f64 and stored in f32. They do not depend on the disparity, so a sampler
/// run makes them once. Stored in f32 the pair at 2964x2000 holds 148 MB instead of 296 MB;
/// the built-in model's Motorcycle disparity moves by at most 6.7e-5 px against f64 views
/// (mean 2.4e-6 px). What needs f64 is E[I^2] - mean^2 and the step's sums, computed so.
pub struct LkImages {
    pub left: Tensor,
    pub right: Tensor,
}

impl LkImages {
    pub fn new(img_l: &Tensor, img_r: &Tensor) -> Result<Self> {
        let host = |t: &Tensor| crate::kernels::lk_normalize(t, LK_WINDOW, LK_FLOOR);
        match (host(img_l)?, host(img_r)?) {
            (Some(left), Some(right)) => Ok(Self { left, right }),
            _ => Self::composed(img_l, img_r),
        }
    }

    /// From candle's ops (other devices and dtypes; the host kernel's reference).
    pub fn composed(img_l: &Tensor, img_r: &Tensor) -> Result<Self> {
        let n = |t: &Tensor| {
            local_normalize(&(t.to_dtype(DType::F64)? / 255.0)?, LK_WINDOW, LK_FLOOR)?
                .to_dtype(DType::F32)
        };
        Ok(Self {
            left: n(img_l)?,
            right: n(img_r)?,
        })
    }
}

/// (B, 3, H, W): U, then one Lucas-Kanade step along x on locally normalised images and its
/// confidence (reference ops.lk_features): with n = local_normalize(I / 255) (`images`),
/// r = n_l - warp(n_r, d), g = warp(n_r, d - 1/2) - warp(n_r, d + 1/2),
/// a = box_mean(sum_c r g), b = box_mean(sum_c g g): step = clamp(-a / (b + 0.01), -2, 2),
/// conf = b / (b + 1). Step and confidence in f64, rounded once, as the reference computes
/// them (in f32 flat regions leave the step uncertain by ~1e-4 px).
pub fn lk_features(
    img_l: &Tensor,
    img_r: &Tensor,
    images: &LkImages,
    disp: &Tensor,
) -> Result<Tensor> {
    let lk = match crate::kernels::lk_step(
        &images.left,
        &images.right,
        disp,
        LK_WINDOW,
        LK_EPS,
        LK_CLAMP,
    )? {
        Some(lk) => lk,
        None => lk_step_composed(images, disp)?,
    };
    Tensor::cat(&[warp_uncertainty(img_l, img_r, disp)?, lk], 1)
}

/// lk_features' step and confidence from candle's ops (other devices and dtypes; the host
/// kernel's reference).
pub fn lk_step_composed(images: &LkImages, disp: &Tensor) -> Result<Tensor> {
    let (nl, nr) = (
        &images.left.to_dtype(DType::F64)?,
        &images.right.to_dtype(DType::F64)?,
    );
    let d = disp.to_dtype(DType::F64)?;
    let r = (nl - warp_right_to_left(nr, &d)?)?;
    let g = (warp_right_to_left(nr, &(&d - 0.5)?)? - warp_right_to_left(nr, &(&d + 0.5)?)?)?;
    let a = crate::kernels::box_mean(&(&r * &g)?.sum_keepdim(1)?, LK_WINDOW)?;
    let b = crate::kernels::box_mean(&g.sqr()?.sum_keepdim(1)?, LK_WINDOW)?;
    let step = (a.neg()? / (&b + LK_EPS)?)?.clamp(-LK_CLAMP, LK_CLAMP)?;
    let conf = (&b / (&b + 1.0)?)?;
    Tensor::cat(&[step, conf], 1)?.to_dtype(disp.dtype())
}

/// What a sampler run needs to make the StereoDiT's photometric input U at any disparity
/// (reference ops.photometric_features): nothing for the paper's U, the normalised views for
/// "lk" (they do not depend on the disparity, so they are made once per run).
pub enum PhotometricInput {
    Abs,
    Lk(LkImages),
}

impl PhotometricInput {
    pub fn new(kind: Photometric, img_l: &Tensor, img_r: &Tensor) -> Result<Self> {
        Ok(match kind {
            Photometric::Abs => Self::Abs,
            Photometric::Lk => Self::Lk(LkImages::new(img_l, img_r)?),
        })
    }

    /// U (B, Cu, H, W) at the disparity `disp`.
    pub fn at(&self, img_l: &Tensor, img_r: &Tensor, disp: &Tensor) -> Result<Tensor> {
        match self {
            Self::Abs => warp_uncertainty(img_l, img_r, disp),
            Self::Lk(images) => lk_features(img_l, img_r, images, disp),
        }
    }
}

/// (B, G, D, H, W): mean over each group's channels of fl(x) * fr(x - d), zero where x < d.
pub fn groupwise_volume(
    fl: &Tensor,
    fr: &Tensor,
    max_disp: usize,
    groups: usize,
) -> Result<Tensor> {
    match crate::kernels::fused::groupwise_volume(fl, fr, max_disp, groups)? {
        Some(v) => Ok(v),
        None => groupwise_volume_composed(fl, fr, max_disp, groups),
    }
}

/// groupwise_volume from candle's ops (other devices and dtypes; the fused pass's reference).
pub fn groupwise_volume_composed(
    fl: &Tensor,
    fr: &Tensor,
    max_disp: usize,
    groups: usize,
) -> Result<Tensor> {
    let (b, c, h, w) = fl.dims4()?;
    let cpg = c / groups;
    let mut slices = Vec::with_capacity(max_disp);
    for d in 0..max_disp {
        if d >= w {
            slices.push(Tensor::zeros((b, groups, h, w), fl.dtype(), fl.device())?);
            continue;
        }
        let prod = fl.narrow(3, d, w - d)?.mul(&fr.narrow(3, 0, w - d)?)?;
        let mean = prod.reshape((b, groups, cpg, h, w - d))?.mean(2)?;
        slices.push(mean.pad_with_zeros(3, d, 0)?);
    }
    Tensor::stack(&slices, 2)
}

/// IGEV's combined volume (B, G + 2P, D, H, W) of the matching features m (2B, C, H, W)
/// and their projections p (2B, P, H, W), left views first: the group-wise volume of m's
/// halves, then the concatenation volume of p's.
pub fn combined_volume(m: &Tensor, p: &Tensor, max_disp: usize, groups: usize) -> Result<Tensor> {
    match crate::kernels::fused::combined_volume(m, p, max_disp, groups)? {
        Some(v) => Ok(v),
        None => combined_volume_composed(m, p, max_disp, groups),
    }
}

/// combined_volume from its two parts (other devices and dtypes; the fused pass's reference).
pub fn combined_volume_composed(
    m: &Tensor,
    p: &Tensor,
    max_disp: usize,
    groups: usize,
) -> Result<Tensor> {
    let b = m.dim(0)? / 2;
    Tensor::cat(
        &[
            groupwise_volume(&m.narrow(0, 0, b)?, &m.narrow(0, b, b)?, max_disp, groups)?,
            concat_volume(&p.narrow(0, 0, b)?, &p.narrow(0, b, b)?, max_disp)?,
        ],
        1,
    )
}

/// (B, 2C, D, H, W): [pl(x); pr(x - d)], zero where x < d (both halves).
pub fn concat_volume(pl: &Tensor, pr: &Tensor, max_disp: usize) -> Result<Tensor> {
    match crate::kernels::movement::concat_volume(pl, pr, max_disp)? {
        Some(v) => Ok(v),
        None => concat_volume_composed(pl, pr, max_disp),
    }
}

/// concat_volume from candle's ops (other devices and dtypes; the parallel copy's reference).
pub fn concat_volume_composed(pl: &Tensor, pr: &Tensor, max_disp: usize) -> Result<Tensor> {
    let (b, c, h, w) = pl.dims4()?;
    let mut slices = Vec::with_capacity(max_disp);
    for d in 0..max_disp {
        if d >= w {
            slices.push(Tensor::zeros((b, 2 * c, h, w), pl.dtype(), pl.device())?);
            continue;
        }
        let left = pl.narrow(3, d, w - d)?;
        let right = pr.narrow(3, 0, w - d)?;
        slices.push(Tensor::cat(&[left, right], 1)?.pad_with_zeros(3, d, 0)?);
    }
    Tensor::stack(&slices, 2)
}

/// (B, H, W, W'): sum_c fl(c, y, x) * fr(c, y, x') / sqrt(C).
///
/// The left features are scaled before the product (W' times smaller than the volume), so
/// the volume is made once: dividing it afterwards held a second copy (145 MB for stage 1
/// at 2964x1988). The two orders differ by rounding only.
pub fn allpairs_corr(fl: &Tensor, fr: &Tensor) -> Result<Tensor> {
    let c = fl.dim(1)?;
    let l = fl
        .permute((0, 2, 3, 1))?
        .affine(1.0 / (c as f64).sqrt(), 0.0)?; // (B, H, W, C)
    let l = crate::kernels::movement::contiguous(&l)?;
    let r = crate::kernels::movement::contiguous(&fr.permute((0, 2, 1, 3))?)?; // (B, H, C, W')
    l.matmul(&r)
}

/// Average pooling by 2 along the last axis (kernel 2, stride 2, floor).
pub fn pool_last(v: &Tensor) -> Result<Tensor> {
    match crate::kernels::fused::pool_last(v)? {
        Some(p) => Ok(p),
        None => pool_last_composed(v),
    }
}

/// pool_last from candle's ops (other devices and dtypes; the fused pass's reference).
pub fn pool_last_composed(v: &Tensor) -> Result<Tensor> {
    let mut shape = v.dims().to_vec();
    let n = *shape.last().unwrap() / 2;
    let trimmed = v.narrow(D::Minus1, 0, 2 * n)?;
    *shape.last_mut().unwrap() = n;
    shape.push(2);
    crate::kernels::movement::contiguous(&trimmed)?
        .reshape(shape)?
        .mean(D::Minus1)
}

fn resize_axis(x: &Tensor, dim: usize, output: usize) -> Result<Tensor> {
    let input = x.dim(dim)?;
    let (i0, i1, w0, w1) = crate::kernels::linear_taps(input, output);
    let dev = x.device();
    let mut shape = vec![1usize; 4];
    shape[dim] = output;
    let pick = |idx: Vec<u32>| x.index_select(&Tensor::from_vec(idx, output, dev)?, dim);
    let weight = |w: Vec<f32>| Tensor::from_vec(w, shape.as_slice(), dev);
    pick(i0)?
        .broadcast_mul(&weight(w0)?)?
        .add(&pick(i1)?.broadcast_mul(&weight(w1)?)?)
}

/// Bilinear resize with align_corners=True (identity when the size is unchanged), x first
/// then y, as PyTorch's CPU kernel.
pub fn resize_bilinear(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (_, _, ih, iw) = x.dims4()?;
    if (ih, iw) == (h, w) {
        return Ok(x.clone());
    }
    if let Some(out) = crate::kernels::resize_bilinear(x, h, w)? {
        return Ok(out);
    }
    resize_bilinear_composed(x, h, w)
}

/// [`resize_bilinear`] from candle ops (the path off the CPU, and the kernel's reference).
pub fn resize_bilinear_composed(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (_, _, ih, iw) = x.dims4()?;
    let x = if iw == w {
        x.clone()
    } else {
        resize_axis(x, 3, w)?
    };
    if ih == h {
        Ok(x)
    } else {
        resize_axis(&x, 2, h)
    }
}

/// avg_pool2d(kernel 3, stride 2, padding 1), zero padding counted (RAFT-Stereo's pool2x).
pub fn pool2x(x: &Tensor) -> Result<Tensor> {
    if let Some(pooled) = crate::kernels::fused::pool2x(x)? {
        return Ok(pooled);
    }
    let padded = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
    padded.avg_pool2d_with_stride((3, 3), (2, 2))
}

/// avg_pool2d with kernel = stride = k.
pub fn avg_pool(x: &Tensor, k: usize) -> Result<Tensor> {
    x.avg_pool2d_with_stride((k, k), (k, k))
}

/// RAFT convex upsampling of disp (B, 1, H, W) with mask (B, 9*f*f, H, W):
/// mask channel k*f*f + i*f + j (k the 3x3 neighbour ky*3+kx), softmax over k, applied to
/// the zero-padded 3x3 neighbours of f*disp.
pub fn convex_upsample(disp: &Tensor, mask: &Tensor, f: usize) -> Result<Tensor> {
    match crate::kernels::fused::convex_upsample(disp, mask, f)? {
        Some(up) => Ok(up),
        None => convex_upsample_composed(disp, mask, f),
    }
}

/// [`convex_upsample`] as candle ops (the path off the CPU, and the fused kernel's test).
pub fn convex_upsample_composed(disp: &Tensor, mask: &Tensor, f: usize) -> Result<Tensor> {
    let (b, _, h, w) = disp.dims4()?;
    let weights = softmax(&mask.reshape((b, 9, f, f, h, w))?, 1)?;
    let padded = (disp * f as f64)?
        .pad_with_zeros(2, 1, 1)?
        .pad_with_zeros(3, 1, 1)?;
    let mut neighbours = Vec::with_capacity(9);
    for ky in 0..3 {
        for kx in 0..3 {
            neighbours.push(padded.narrow(2, ky, h)?.narrow(3, kx, w)?.squeeze(1)?);
        }
    }
    let neighbours = Tensor::stack(&neighbours, 1)?.reshape((b, 9, 1, 1, h, w))?;
    let up = weights.broadcast_mul(&neighbours)?.sum(1)?; // (B, f, f, H, W)
    crate::kernels::movement::contiguous(&up.permute((0, 3, 1, 4, 2))?)?.reshape((
        b,
        1,
        f * h,
        f * w,
    ))
}
