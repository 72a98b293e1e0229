//! Fused element-wise work: the normalisations as one pass per group of
//! values (candle's compositions make six tensors and six passes over
//! memory), and softmax over the last axis. CPU f32 only; other devices and
//! dtypes take the candle composition, which the tests compare against.

use super::common::{cpu_f32, cpu_storage, f32_input_mut, f32_inputs};
use super::fastmath;
use super::matmul::{matmul, MatRef, Parallelism};
use super::movement::{concat_plane, Half};
use candle_core::{CpuStorage, CustomOp2, DType, InplaceOp2, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// What a group is normalised by.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Norm {
    /// (x - mean) / sqrt(var + eps), biased variance (LayerNorm, InstanceNorm).
    Standard,
    /// x / sqrt(mean(x^2) + eps) (RMSNorm).
    Rms,
}

/// Normalises each run of `len` contiguous values of x, then scales and
/// shifts value i of a run by scale[i], shift[i] (packed as the second input:
/// `len` scales, then `len` shifts).
struct GroupNorm {
    len: usize,
    eps: f64,
    norm: Norm,
    /// ReLU on the output.
    relu: bool,
}

impl CustomOp2 for GroupNorm {
    fn name(&self) -> &'static str {
        "stereoflow-group-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [x, affine] = f32_inputs("stereoflow-group-norm", [(s1, l1), (s2, l2)])?;
        let len = self.len;
        self.check(x.len(), affine.len())?;
        let mut out = vec![0f32; x.len()];
        // Small groups (a token's channels) are batched per task; planes go one per task.
        out.par_chunks_mut(len)
            .with_min_len((4096 / len).max(1))
            .zip(x.par_chunks(len))
            .for_each(|(dst, src)| {
                dst.copy_from_slice(src);
                self.normalise(dst, affine);
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

impl GroupNorm {
    /// Normalises one group in place, then scales, shifts and (when `relu`) rectifies it.
    fn normalise(&self, group: &mut [f32], affine: &[f32]) {
        fastmath::vectorized(
            #[inline(always)]
            || self.normalise_here(group, affine),
        )
    }

    #[inline(always)]
    fn normalise_here(&self, group: &mut [f32], affine: &[f32]) {
        let (scale, shift) = affine.split_at(group.len());
        let n = group.len() as f64;
        let (mean, denom) = match self.norm {
            Norm::Standard => {
                let mean = lane_sum(group, |v| v) / n;
                let m = mean as f32;
                (mean, lane_sum(group, |v| (v - m) * (v - m)) / n)
            }
            Norm::Rms => (0.0, lane_sum(group, |v| v * v) / n),
        };
        let inv = (1.0 / (denom + self.eps).sqrt()) as f32;
        let mean = mean as f32;
        for ((d, &a), &b) in group.iter_mut().zip(scale).zip(shift) {
            *d = (*d - mean) * inv * a + b;
        }
        if self.relu {
            for d in group.iter_mut() {
                *d = d.max(0.0);
            }
        }
    }

    fn check(&self, values: usize, affine: usize) -> Result<()> {
        if self.len == 0 || !values.is_multiple_of(self.len) || affine != 2 * self.len {
            candle_core::bail!(
                "stereoflow-group-norm: {values} values do not form groups of {}",
                self.len
            );
        }
        Ok(())
    }
}

impl InplaceOp2 for GroupNorm {
    fn name(&self) -> &'static str {
        "stereoflow-group-norm-in-place"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let [affine] = f32_inputs("stereoflow-group-norm-in-place", [(s2, l2)])?;
        let x = f32_input_mut("stereoflow-group-norm-in-place", s1, l1)?;
        self.check(x.len(), affine.len())?;
        x.par_chunks_mut(self.len)
            .with_min_len((4096 / self.len).max(1))
            .for_each(|group| self.normalise(group, affine));
        Ok(())
    }
}

/// Sum of f(v) over `values`: 16 f32 lanes (the loop vectorizes), each lane's
/// partial sums over at most 4096 values, added up in f64.
fn lane_sum(values: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    let mut total = 0f64;
    for block in values.chunks(4096) {
        let mut lanes = [0f32; 16];
        let mut chunks = block.chunks_exact(16);
        for c in &mut chunks {
            for (l, &v) in lanes.iter_mut().zip(c) {
                *l += f(v);
            }
        }
        total += lanes.iter().map(|&l| l as f64).sum::<f64>()
            + chunks.remainder().iter().map(|&v| f(v) as f64).sum::<f64>();
    }
    total
}

/// cat(parts, 1) of (B, Ci, H, W) maps, one task per output plane. candle copies the parts
/// on the calling thread: with the ConvGRU's cat(h, x) at every iteration that was a
/// serial tenth of stage 2's time on 2 threads. Other devices, dtypes and ranks: candle's.
pub fn cat_channels(parts: &[Tensor]) -> Result<Tensor> {
    let dims: Option<Vec<_>> = parts.iter().map(|t| t.dims4().ok()).collect();
    let fits = |d: &Vec<(usize, usize, usize, usize)>| {
        !d.is_empty()
            && parts.iter().all(cpu_f32)
            && d.iter()
                .all(|&(b, _, h, w)| (b, h, w) == (d[0].0, d[0].2, d[0].3))
    };
    let Some(dims) = dims.filter(fits) else {
        return Tensor::cat(parts, 1);
    };
    let (b, _, h, w) = dims[0];
    let channels: Vec<usize> = dims.iter().map(|d| d.1).collect();
    let total: usize = channels.iter().sum();
    let px = h * w;
    if b * total * px == 0 {
        return Tensor::cat(parts, 1);
    }
    let parts: Vec<Tensor> = parts
        .iter()
        .map(|t| t.contiguous())
        .collect::<Result<_>>()?;
    let guards: Vec<_> = parts.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(parts.len());
    for (storage, layout) in &guards {
        let [v] = f32_inputs(
            "cat_channels",
            [(cpu_storage("cat_channels", storage)?, layout)],
        )?;
        slices.push(v);
    }
    let out = fastmath::par_filled(b * total * px, px, |i, dst| {
        let (bi, mut k) = (i / total, i % total);
        let mut j = 0;
        while k >= channels[j] {
            k -= channels[j];
            j += 1;
        }
        dst.copy_from_slice(&slices[j][(bi * channels[j] + k) * px..][..px]);
    });
    Tensor::from_vec(out, (b, total, h, w), parts[0].device())
}

/// The group-wise correlation volume (B, G, D, H, W) of fl, fr (B, C, H, W): the mean over
/// each group's C / G channels of fl(x) * fr(x - d), zero where x < d, in one parallel
/// pass (one task per (b, g, d) plane) with candle's arithmetic (products summed from zero
/// in channel order, then times 1 / (C / G)), so equal to ops::groupwise_volume's
/// composition, which made ~5 tensors per candidate disparity on the calling thread.
/// None off the CPU or in another dtype (the caller's composition).
pub fn groupwise_volume(
    fl: &Tensor,
    fr: &Tensor,
    max_disp: usize,
    groups: usize,
) -> Result<Option<Tensor>> {
    let (b, c, h, w) = fl.dims4()?;
    if !cpu_f32(fl)
        || !cpu_f32(fr)
        || fr.dims() != fl.dims()
        || groups == 0
        || c % groups != 0
        || b * c * h * w * max_disp == 0
    {
        return Ok(None);
    }
    let (fl, fr) = (fl.contiguous()?, fr.contiguous()?);
    Ok(Some(fl.apply_op2_no_bwd(
        &fr,
        &GroupwiseVolume { max_disp, groups },
    )?))
}

struct GroupwiseVolume {
    max_disp: usize,
    groups: usize,
}

impl CustomOp2 for GroupwiseVolume {
    fn name(&self) -> &'static str {
        "stereoflow-groupwise-volume"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [fl, fr] = f32_inputs("stereoflow-groupwise-volume", [(s1, l1), (s2, l2)])?;
        let (b, c, h, w) = l1.shape().dims4()?;
        let (g, dmax) = (self.groups, self.max_disp);
        let view = View { c, h, w };
        let out = fastmath::par_filled(b * g * dmax * h * w, h * w, |i, dst| {
            let (bg, d) = (i / dmax, i % dmax);
            let (bi, gi) = (bg / g, bg % g);
            groupwise_plane(dst, (fl, bi), (fr, bi), view, (gi, c / g), d);
        });
        Ok((CpuStorage::F32(out), Shape::from((b, g, dmax, h, w))))
    }
}

/// Channels and size of a batch of feature maps, (N, c, h, w) contiguous.
#[derive(Clone, Copy)]
struct View {
    c: usize,
    h: usize,
    w: usize,
}

/// One (group, disparity d) plane of the group-wise volume into `dst` (h x w, zeroed): the
/// mean over the group's `cpg` channels from `group * cpg` of left(x) * right(x - d), zero
/// where x < d; `left` and `right` name a map of a batch by its index. Products are summed
/// from zero in channel order, then times candle's f64 reciprocal taken to f32 (an affine,
/// plus 0), as the composition computes it.
fn groupwise_plane(
    dst: &mut [f32],
    (left, li): (&[f32], usize),
    (right, ri): (&[f32], usize),
    View { c, h, w }: View,
    (group, cpg): (usize, usize),
    d: usize,
) {
    if d >= w {
        return; // no x >= d: zeros
    }
    let scale = (1.0 / cpg as f64) as f32;
    for (y, row) in dst.chunks_exact_mut(w).enumerate() {
        let acc = &mut row[d..];
        for ci in group * cpg..(group + 1) * cpg {
            let (l, r) = (
                &left[((li * c + ci) * h + y) * w..][d..w],
                &right[((ri * c + ci) * h + y) * w..][..w - d],
            );
            for ((a, &lv), &rv) in acc.iter_mut().zip(l).zip(r) {
                *a += lv * rv;
            }
        }
        for a in acc.iter_mut() {
            *a = *a * scale + 0.0;
        }
    }
}

/// IGEV's combined volume (B, G + 2P, D, H, W) from the pair's matching features
/// m (2B, C, H, W) and their projections p (2B, P, H, W), the B left views first: the
/// group-wise volume of m's halves ([`groupwise_volume`]) followed by the concatenation
/// volume of p's halves ([p_l(x); p_r(x - d)], zero where x < d: movement::concat_volume),
/// equal to their concatenation, made in one buffer. The two parts and their concatenation
/// held it twice over: 440 MB at the start of stage 1 for a 2964x1988 pair, now 220 MB.
/// None off the CPU, in another dtype, or on shapes [`groupwise_volume`] leaves to the
/// composition.
pub fn combined_volume(
    m: &Tensor,
    p: &Tensor,
    max_disp: usize,
    groups: usize,
) -> Result<Option<Tensor>> {
    let (b2, c, h, w) = m.dims4()?;
    let (pb, pc, ph, pw) = p.dims4()?;
    if !cpu_f32(m)
        || !cpu_f32(p)
        || b2 % 2 != 0
        || (pb, ph, pw) != (b2, h, w)
        || groups == 0
        || c % groups != 0
        || b2 * c * h * w * max_disp == 0
    {
        return Ok(None);
    }
    Ok(Some(m.contiguous()?.apply_op2_no_bwd(
        &p.contiguous()?,
        &CombinedVolume {
            max_disp,
            groups,
            projected: pc,
        },
    )?))
}

struct CombinedVolume {
    max_disp: usize,
    groups: usize,
    projected: usize,
}

impl CustomOp2 for CombinedVolume {
    fn name(&self) -> &'static str {
        "stereoflow-combined-volume"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [m, p] = f32_inputs("stereoflow-combined-volume", [(s1, l1), (s2, l2)])?;
        let (b2, c, h, w) = l1.shape().dims4()?;
        let (b, g, pc, dmax) = (b2 / 2, self.groups, self.projected, self.max_disp);
        let channels = g + 2 * pc;
        let plane = h * w;
        let out = fastmath::par_filled(b * channels * dmax * plane, plane, |i, dst| {
            let (bc, d) = (i / dmax, i % dmax);
            let (bi, ch) = (bc / channels, bc % channels);
            if ch < g {
                let view = View { c, h, w };
                return groupwise_plane(dst, (m, bi), (m, b + bi), view, (ch, c / g), d);
            }
            let ch = ch - g;
            let (src, half) = if ch < pc {
                (&p[(bi * pc + ch) * plane..][..plane], Half::Left)
            } else {
                (
                    &p[((b + bi) * pc + ch - pc) * plane..][..plane],
                    Half::Right,
                )
            };
            concat_plane(dst, src, w, d, half);
        });
        Ok((CpuStorage::F32(out), Shape::from((b, channels, dmax, h, w))))
    }
}

/// Average pooling by 2 along the last axis (kernel 2, stride 2, floor) in one parallel
/// pass, as ops::pool_last's composition computes it ((0 + a + b) * 0.5); None off the
/// CPU or in another dtype.
pub fn pool_last(v: &Tensor) -> Result<Option<Tensor>> {
    if !cpu_f32(v) || v.rank() == 0 || v.elem_count() == 0 || v.dims()[v.rank() - 1] < 2 {
        return Ok(None);
    }
    Ok(Some(v.contiguous()?.apply_op1_no_bwd(&PoolLast)?))
}

struct PoolLast;

impl candle_core::CustomOp1 for PoolLast {
    fn name(&self) -> &'static str {
        "stereoflow-pool-last"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let [v] = f32_inputs("stereoflow-pool-last", [(s, l)])?;
        let mut dims = l.dims().to_vec();
        let w = *dims.last().unwrap();
        let n = w / 2;
        *dims.last_mut().unwrap() = n;
        let rows = v.len() / w;
        let per_task = (16 * 1024 / n).max(1);
        // SAFETY: each task writes every value of its rows (n pairs, n values).
        let out = unsafe {
            fastmath::par_written(rows * n, per_task * n, |task, dst| {
                for (k, row) in dst.chunks_exact_mut(n).enumerate() {
                    let src = &v[(task * per_task + k) * w..][..2 * n];
                    for (d, pair) in row.iter_mut().zip(src.chunks_exact(2)) {
                        d.write((0.0 + pair[0] + pair[1]) * 0.5 + 0.0);
                    }
                }
            })
        };
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }
}

/// avg_pool2d(kernel 3, stride 2, padding 1) with the zero padding counted (RAFT-Stereo's
/// pool2x) in one parallel pass, summed in candle's order (so equal to the composition);
/// None off the CPU or in another dtype (the caller's composition).
pub fn pool2x(x: &Tensor) -> Result<Option<Tensor>> {
    if !cpu_f32(x) || x.rank() != 4 || x.elem_count() == 0 {
        return Ok(None);
    }
    Ok(Some(x.contiguous()?.apply_op1_no_bwd(&Pool2x)?))
}

struct Pool2x;

impl candle_core::CustomOp1 for Pool2x {
    fn name(&self) -> &'static str {
        "stereoflow-pool2x"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let [x] = f32_inputs("stereoflow-pool2x", [(s, l)])?;
        let (b, c, h, w) = l.shape().dims4()?;
        let (ho, wo) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
        // candle scales the sum by 1/9 rounded to f32 (not a division).
        const NINTH: f32 = (1.0f64 / 9.0) as f32;
        let out = fastmath::par_filled(b * c * ho * wo, ho * wo, |i, dst| {
            let src = &x[i * h * w..][..h * w];
            for (oy, row) in dst.chunks_exact_mut(wo).enumerate() {
                for (ox, v) in row.iter_mut().enumerate() {
                    let mut sum = 0f32;
                    // Padded row 2 oy + ky is input row 2 oy + ky - 1; zeros outside add nothing.
                    for ky in 0..3 {
                        let Some(y) = (2 * oy + ky).checked_sub(1).filter(|&y| y < h) else {
                            continue;
                        };
                        for kx in 0..3 {
                            if let Some(xx) = (2 * ox + kx).checked_sub(1).filter(|&xx| xx < w) {
                                sum += src[y * w + xx];
                            }
                        }
                    }
                    *v = sum * NINTH;
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((b, c, ho, wo))))
    }
}

/// The packed (scale, shift) second input; ones and zeros where absent.
fn affine(
    len: usize,
    scale: Option<&Tensor>,
    shift: Option<&Tensor>,
    like: &Tensor,
) -> Result<Tensor> {
    let scale = match scale {
        Some(s) => s.to_dtype(DType::F32)?.reshape(len)?,
        None => Tensor::ones(len, DType::F32, like.device())?,
    };
    let shift = match shift {
        Some(s) => s.to_dtype(DType::F32)?.reshape(len)?,
        None => Tensor::zeros(len, DType::F32, like.device())?,
    };
    Tensor::cat(&[scale, shift], 0)
}

/// LayerNorm over the last axis, with optional (weight, bias) of that length.
pub fn layer_norm(x: &Tensor, affine_wb: Option<(&Tensor, &Tensor)>, eps: f64) -> Result<Tensor> {
    if !cpu_f32(x) {
        return layer_norm_composed(x, affine_wb, eps);
    }
    let len = x.dim(D::Minus1)?;
    let packed = affine(len, affine_wb.map(|a| a.0), affine_wb.map(|a| a.1), x)?;
    x.contiguous()?.apply_op2_no_bwd(
        &packed,
        &GroupNorm {
            len,
            eps,
            norm: Norm::Standard,
            relu: false,
        },
    )
}

fn layer_norm_composed(
    x: &Tensor,
    affine_wb: Option<(&Tensor, &Tensor)>,
    eps: f64,
) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centered = x.broadcast_sub(&mean)?;
    let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
    let y = centered.broadcast_div(&(var + eps)?.sqrt()?)?;
    match affine_wb {
        Some((w, b)) => y.broadcast_mul(w)?.broadcast_add(b),
        None => Ok(y),
    }
}

/// RMSNorm over the last axis times `weight`.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    if !cpu_f32(x) {
        return rms_norm_composed(x, weight, eps);
    }
    let len = x.dim(D::Minus1)?;
    let packed = affine(len, Some(weight), None, x)?;
    x.contiguous()?.apply_op2_no_bwd(
        &packed,
        &GroupNorm {
            len,
            eps,
            norm: Norm::Rms,
            relu: false,
        },
    )
}

fn rms_norm_composed(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_div(&(ms + eps)?.sqrt()?)?.broadcast_mul(weight)
}

/// InstanceNorm2d without affine of (B, C, H, W) (biased variance over H, W), then ReLU
/// when `relu` (in the same pass on the CPU).
pub fn instance_norm_act(x: &Tensor, eps: f64, relu: bool) -> Result<Tensor> {
    if !cpu_f32(x) {
        let y = instance_norm_composed(x, eps)?;
        return if relu { y.relu() } else { Ok(y) };
    }
    let (_, _, h, w) = x.dims4()?;
    let packed = affine(h * w, None, None, x)?;
    x.contiguous()?.apply_op2_no_bwd(
        &packed,
        &GroupNorm {
            len: h * w,
            eps,
            norm: Norm::Standard,
            relu,
        },
    )
}

/// [`instance_norm_act`] written over x's own values on the CPU. x must be a tensor no one
/// else holds (a convolution's fresh output): its storage is overwritten. Saves the
/// full-resolution copy that the encoders' trunks would otherwise hold beside it.
pub fn instance_norm_act_in_place(x: Tensor, eps: f64, relu: bool) -> Result<Tensor> {
    if !cpu_f32(&x) || !x.is_contiguous() {
        return instance_norm_act(&x, eps, relu);
    }
    let (_, _, h, w) = x.dims4()?;
    let packed = affine(h * w, None, None, &x)?;
    x.inplace_op2(
        &packed,
        &GroupNorm {
            len: h * w,
            eps,
            norm: Norm::Standard,
            relu,
        },
    )?;
    Ok(x)
}

fn instance_norm_composed(x: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim((2, 3))?;
    let centered = x.broadcast_sub(&mean)?;
    let var = centered.sqr()?.mean_keepdim((2, 3))?;
    centered.broadcast_div(&(var + eps)?.sqrt()?)
}

/// Softmax along `dim`, max-subtracted: one pass per row over the last axis
/// on the CPU (fastmath's exp), candle's composition otherwise.
pub fn softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    if dim + 1 == x.rank() && cpu_f32(x) {
        x.contiguous()?.apply_op1_no_bwd(&SoftmaxLastDim)
    } else {
        candle_nn::ops::softmax(x, dim)
    }
}

/// dst = softmax(src) of one row: max-subtracted, exp in vector loops (AVX2 with FMA where
/// the CPU has it, else fastmath's exp), the sum over f32 lanes added in f64. Shared by
/// softmax and the attention kernels.
pub(super) fn softmax_row(dst: &mut [f32], src: &[f32]) {
    softmax_row_by(dst, src, row_max, exp_shifted_sum)
}

/// [`softmax_row`] from its two passes: the dispatched ones, or (in tests) one ISA's.
fn softmax_row_by(
    dst: &mut [f32],
    src: &[f32],
    row_max: impl Fn(&[f32]) -> f32,
    exp_shifted_sum: impl Fn(&mut [f32], &[f32], f32) -> f64,
) {
    let total = exp_shifted_sum(dst, src, row_max(src));
    let inv = 1.0 / total as f32;
    for d in dst.iter_mut() {
        *d *= inv;
    }
}

/// The largest value of a row (-inf for an empty one); a NaN is passed over, as
/// `f32::max` does.
pub(super) fn row_max(src: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if fastmath::Isa::best() != fastmath::Isa::Portable {
        // SAFETY: every Isa but Portable has AVX2 and FMA.
        return unsafe { row_max_avx2(src) };
    }
    row_max_portable(src)
}

fn row_max_portable(src: &[f32]) -> f32 {
    src.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v))
}

/// dst = exp(src - max), returning the sum of dst in f64: the middle pass of
/// [`softmax_row`], and one key chunk's pass of the attention's online softmax.
pub(super) fn exp_shifted_sum(dst: &mut [f32], src: &[f32], max: f32) -> f64 {
    assert_eq!(dst.len(), src.len());
    #[cfg(target_arch = "x86_64")]
    if fastmath::Isa::best() != fastmath::Isa::Portable {
        // SAFETY: every Isa but Portable has AVX2 and FMA.
        return unsafe { exp_shifted_sum_avx2(dst, src, max) };
    }
    exp_shifted_sum_portable(dst, src, max)
}

fn exp_shifted_sum_portable(dst: &mut [f32], src: &[f32], max: f32) -> f64 {
    fastmath::map1(dst, src, move |v| fastmath::exp(v - max));
    lane_sum(dst, |v| v)
}

/// [`row_max`] over 8 lanes.
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn row_max_avx2(src: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    // max_ps(v, acc) keeps acc where v is NaN, as f32::max in the portable fold does.
    let mut acc = _mm256_set1_ps(f32::NEG_INFINITY);
    let chunks = src.chunks_exact(8);
    let max = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    for c in chunks {
        // SAFETY: c holds 8 values.
        acc = _mm256_max_ps(_mm256_loadu_ps(c.as_ptr()), acc);
    }
    let mut l = [0f32; 8];
    _mm256_storeu_ps(l.as_mut_ptr(), acc);
    l.iter().fold(max, |m, &v| m.max(v))
}

/// [`exp_shifted_sum`] with AVX2: 8 f32 lanes over blocks of 4096 values, each block's
/// lanes added in f64, like [`lane_sum`]'s 16.
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_shifted_sum_avx2(dst: &mut [f32], src: &[f32], max: f32) -> f64 {
    use std::arch::x86_64::*;
    let m = _mm256_set1_ps(max);
    let mut l = [0f32; 8];
    let mut total = 0f64;
    for (d, s) in dst.chunks_mut(4096).zip(src.chunks(4096)) {
        let mut lanes = _mm256_setzero_ps();
        let mut tail = 0f64;
        for (d, s) in d.chunks_mut(8).zip(s.chunks(8)) {
            if d.len() == 8 {
                // SAFETY: both chunks hold 8 values.
                let e = fastmath::exp_avx2(_mm256_sub_ps(_mm256_loadu_ps(s.as_ptr()), m));
                _mm256_storeu_ps(d.as_mut_ptr(), e);
                lanes = _mm256_add_ps(lanes, e);
            } else {
                for (d, &s) in d.iter_mut().zip(s) {
                    *d = fastmath::exp(s - max);
                    tail += *d as f64;
                }
            }
        }
        _mm256_storeu_ps(l.as_mut_ptr(), lanes);
        total += l.iter().map(|&v| v as f64).sum::<f64>() + tail;
    }
    total
}

struct SoftmaxLastDim;

impl candle_core::CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "stereoflow-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let [x] = f32_inputs("stereoflow-softmax", [(s, l)])?;
        let len = l.shape().dims().last().copied().unwrap_or(1).max(1);
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(len)
            .with_min_len((4096 / len).max(1))
            .zip(x.par_chunks(len))
            .for_each(|(dst, src)| softmax_row(dst, src));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// RAFT's convex upsampling (ops::convex_upsample) in one pass per output row on the CPU:
/// disp (B, 1, H, W), mask (B, 9 f f, H, W) -> (B, 1, f H, f W). Output (f y + i, f x + j)
/// is the softmax over the 9 logits mask[k f f + i f + j] at (y, x) applied to f times the
/// zero-padded 3x3 neighbours of (y, x), k = 3 ky + kx. None elsewhere (the composition).
pub fn convex_upsample(disp: &Tensor, mask: &Tensor, f: usize) -> Result<Option<Tensor>> {
    if !cpu_f32(disp) || !cpu_f32(mask) {
        return Ok(None);
    }
    let (b, one, h, w) = disp.dims4()?;
    if one != 1 || f == 0 || mask.dims4()? != (b, 9 * f * f, h, w) {
        candle_core::bail!(
            "convex_upsample: disparity {:?} and mask {:?} do not fit factor {f}",
            disp.dims(),
            mask.dims()
        );
    }
    Ok(Some(disp.contiguous()?.apply_op2_no_bwd(
        &mask.contiguous()?,
        &ConvexUpsample { f },
    )?))
}

struct ConvexUpsample {
    f: usize,
}

impl CustomOp2 for ConvexUpsample {
    fn name(&self) -> &'static str {
        "stereoflow-convex-upsample"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [disp, mask] = f32_inputs("stereoflow-convex-upsample", [(s1, l1), (s2, l2)])?;
        let (b, _, h, w) = l1.shape().dims4()?;
        let f = self.f;
        let (ff, plane) = (f * f, h * w);
        let mut out = vec![0f32; b * ff * plane];
        if out.is_empty() {
            return Ok((CpuStorage::F32(out), Shape::from((b, 1, f * h, f * w))));
        }
        // One task per output row (image bi, input row y, sub-row i): f * w values.
        out.par_chunks_mut(f * w)
            .enumerate()
            .for_each(|(row, dst)| {
                let (bi, y, i) = (row / (h * f), row / f % h, row % f);
                let image = &disp[bi * plane..(bi + 1) * plane];
                // f * the 3x3 neighbours of row y, zero outside the image: neighbours[k][x].
                let mut neighbours = vec![0f32; 9 * w];
                for ky in 0..3 {
                    let Some(yy) = (y + ky).checked_sub(1).filter(|&yy| yy < h) else {
                        continue;
                    };
                    let src = &image[yy * w..(yy + 1) * w];
                    for kx in 0..3 {
                        let nb = &mut neighbours[(ky * 3 + kx) * w..(ky * 3 + kx + 1) * w];
                        for (x, v) in nb.iter_mut().enumerate() {
                            if let Some(xx) = (x + kx).checked_sub(1).filter(|&xx| xx < w) {
                                *v = src[xx] * f as f32;
                            }
                        }
                    }
                }
                let (mut max, mut sum, mut acc) = (vec![0f32; w], vec![0f32; w], vec![0f32; w]);
                for j in 0..f {
                    let logits = |k: usize| {
                        let c = k * ff + i * f + j;
                        &mask[((bi * 9 * ff + c) * h + y) * w..((bi * 9 * ff + c) * h + y + 1) * w]
                    };
                    max.copy_from_slice(logits(0));
                    for k in 1..9 {
                        for (m, &v) in max.iter_mut().zip(logits(k)) {
                            *m = m.max(v);
                        }
                    }
                    sum.fill(0.0);
                    acc.fill(0.0);
                    for k in 0..9 {
                        let nb = &neighbours[k * w..(k + 1) * w];
                        for (((s, a), (&v, &m)), &n) in sum
                            .iter_mut()
                            .zip(acc.iter_mut())
                            .zip(logits(k).iter().zip(&max))
                            .zip(nb)
                        {
                            let e = fastmath::exp(v - m);
                            *s += e;
                            *a += e * n;
                        }
                    }
                    for (x, (&a, &s)) in acc.iter().zip(&sum).enumerate() {
                        dst[x * f + j] = a / s;
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((b, 1, f * h, f * w))))
    }
}

/// relu(a + b) of two tensors of one shape in one pass (a residual block's
/// end): one output instead of the sum and its ReLU.
pub fn add_relu(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !cpu_f32(a) || !cpu_f32(b) || a.dims() != b.dims() {
        return (a + b)?.relu();
    }
    a.contiguous()?.apply_op2_no_bwd(&b.contiguous()?, &AddRelu)
}

/// relu(y + shortcut) written over y's own values on the CPU. y must be a tensor no one
/// else holds (a residual branch's fresh output): its storage is overwritten.
pub fn add_relu_in_place(y: Tensor, shortcut: &Tensor) -> Result<Tensor> {
    if !cpu_f32(&y) || !cpu_f32(shortcut) || y.dims() != shortcut.dims() || !y.is_contiguous() {
        return add_relu(shortcut, &y);
    }
    y.inplace_op2(&shortcut.contiguous()?, &AddRelu)?;
    Ok(y)
}

/// relu(y + shortcut(x)) written over y's own values, where the shortcut is a 1x1 stride-1
/// convolution of x (weight (Cout, Cin, 1, 1), optional bias), instance-normalised (no
/// affine) when `instance_eps` is given: a residual block's downsample branch computed a
/// chunk of pixels at a time instead of as a map of its own. The encoders' first residual
/// block at full resolution held that map (16 channels: 390 MB for a 2964x1988 view) beside
/// its input and its other branch. y must be a tensor no one else holds. The instance norm's
/// per-channel mean and variance come from one pass (sums of z and z^2 in f64) before the
/// pass that adds; candle's composition runs elsewhere (and on other shapes).
pub fn add_conv1x1_relu_in_place(
    y: Tensor,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    instance_eps: Option<f64>,
) -> Result<Tensor> {
    let (b, cin, h, w) = x.dims4()?;
    let cout = weight.dim(0)?;
    let fused = cpu_f32(&y)
        && cpu_f32(x)
        && cpu_f32(weight)
        && y.is_contiguous()
        && weight.dims() == [cout, cin, 1, 1]
        && y.dims() == [b, cout, h, w]
        && bias.is_none_or(|t| cpu_f32(t) && t.dims() == [cout]);
    if !fused {
        let mut z = crate::conv2d(x, weight, bias, 0, 1)?;
        if let Some(eps) = instance_eps {
            z = instance_norm_composed(&z, eps)?;
        }
        return add_relu_in_place(y, &z);
    }
    let bias = match bias {
        Some(t) => t.clone(),
        None => Tensor::zeros(cout, DType::F32, x.device())?,
    };
    let packed = Tensor::cat(&[weight.flatten_all()?, bias], 0)?;
    y.inplace_op3(
        &x.contiguous()?,
        &packed,
        &AddConv1x1Relu {
            cin,
            cout,
            instance_eps,
        },
    )?;
    Ok(y)
}

/// Pixels of one chunk of [`AddConv1x1Relu`]: its Cin input rows stay in L1/L2.
const SHORTCUT_CHUNK: usize = 2048;

struct AddConv1x1Relu {
    cin: usize,
    cout: usize,
    instance_eps: Option<f64>,
}

impl AddConv1x1Relu {
    /// z = bias + sum_i w[o, i] x[i] over one chunk's pixels, output channel o at o * n.
    #[inline(always)]
    fn chunk(&self, wb: &[f32], x: &[f32], plane: usize, p0: usize, n: usize, z: &mut [f32]) {
        let (cin, cout) = (self.cin, self.cout);
        for o in 0..cout {
            let zo = &mut z[o * n..(o + 1) * n];
            zo.fill(wb[cout * cin + o]);
            for i in 0..cin {
                let wv = wb[o * cin + i];
                for (a, &v) in zo.iter_mut().zip(&x[i * plane + p0..i * plane + p0 + n]) {
                    *a += wv * v;
                }
            }
        }
    }
}

impl candle_core::InplaceOp3 for AddConv1x1Relu {
    fn name(&self) -> &'static str {
        "stereoflow-add-conv1x1-relu-in-place"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let name = "stereoflow-add-conv1x1-relu-in-place";
        let [x, wb] = f32_inputs(name, [(s2, l2), (s3, l3)])?;
        let y = f32_input_mut(name, s1, l1)?;
        let (b, _, h, w) = l2.shape().dims4()?;
        let (cin, cout, plane) = (self.cin, self.cout, h * w);
        if y.len() != b * cout * plane || x.len() != b * cin * plane {
            candle_core::bail!(
                "{name}: {} and {} values for {b} x {cout} / {cin} planes",
                y.len(),
                x.len()
            );
        }
        let chunks = plane.div_ceil(SHORTCUT_CHUNK);
        for bi in 0..b {
            let xb = &x[bi * cin * plane..(bi + 1) * cin * plane];
            // Per output channel: (shift, scale) applied to z before the add.
            let affine: Vec<(f32, f32)> = match self.instance_eps {
                None => vec![(0.0, 1.0); cout],
                Some(eps) => {
                    let sums = (0..chunks)
                        .into_par_iter()
                        .map_init(Vec::new, |z: &mut Vec<f32>, c| {
                            let (p0, n) = (
                                c * SHORTCUT_CHUNK,
                                SHORTCUT_CHUNK.min(plane - c * SHORTCUT_CHUNK),
                            );
                            z.resize(cout * n, 0.0);
                            fastmath::vectorized(
                                #[inline(always)]
                                || self.chunk(wb, xb, plane, p0, n, z),
                            );
                            z.chunks_exact(n)
                                .map(|zo| {
                                    zo.iter().fold((0f64, 0f64), |(s, q), &v| {
                                        (s + v as f64, q + (v as f64) * (v as f64))
                                    })
                                })
                                .collect::<Vec<_>>()
                        })
                        .reduce(
                            || vec![(0f64, 0f64); cout],
                            |a, b| {
                                a.iter()
                                    .zip(&b)
                                    .map(|(x, y)| (x.0 + y.0, x.1 + y.1))
                                    .collect()
                            },
                        );
                    sums.iter()
                        .map(|&(s, q)| {
                            let mean = s / plane as f64;
                            let var = (q / plane as f64 - mean * mean).max(0.0);
                            (mean as f32, (1.0 / (var + eps).sqrt()) as f32)
                        })
                        .collect()
                }
            };
            let yb = &mut y[bi * cout * plane..(bi + 1) * cout * plane];
            // One task per chunk: its rows of every output channel, gathered from y's planes.
            let rows: Vec<Vec<&mut [f32]>> = {
                let mut per_chunk: Vec<Vec<&mut [f32]>> =
                    (0..chunks).map(|_| Vec::with_capacity(cout)).collect();
                for yo in yb.chunks_exact_mut(plane) {
                    for (c, part) in yo.chunks_mut(SHORTCUT_CHUNK).enumerate() {
                        per_chunk[c].push(part);
                    }
                }
                per_chunk
            };
            rows.into_par_iter().enumerate().for_each_init(
                Vec::new,
                |z: &mut Vec<f32>, (c, ys)| {
                    let (p0, n) = (c * SHORTCUT_CHUNK, ys[0].len());
                    z.resize(cout * n, 0.0);
                    fastmath::vectorized(
                        #[inline(always)]
                        || {
                            self.chunk(wb, xb, plane, p0, n, z);
                            for ((yo, zo), &(shift, scale)) in
                                ys.into_iter().zip(z.chunks_exact(n)).zip(&affine)
                            {
                                for (d, &v) in yo.iter_mut().zip(zo) {
                                    *d = (*d + (v - shift) * scale).max(0.0);
                                }
                            }
                        },
                    );
                },
            );
        }
        Ok(())
    }
}

struct AddRelu;

impl InplaceOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "stereoflow-add-relu-in-place"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let [shortcut] = f32_inputs("stereoflow-add-relu-in-place", [(s2, l2)])?;
        let y = f32_input_mut("stereoflow-add-relu-in-place", s1, l1)?;
        if y.len() != shortcut.len() {
            candle_core::bail!(
                "stereoflow-add-relu-in-place: {} and {} values",
                y.len(),
                shortcut.len()
            );
        }
        y.par_chunks_mut(1 << 14)
            .zip(shortcut.par_chunks(1 << 14))
            .for_each(|(d, a)| {
                for (d, &a) in d.iter_mut().zip(a) {
                    *d = (a + *d).max(0.0);
                }
            });
        Ok(())
    }
}

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "stereoflow-add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [a, b] = f32_inputs("stereoflow-add-relu", [(s1, l1), (s2, l2)])?;
        const CHUNK: usize = 1 << 14;
        let out = fastmath::par_filled(a.len(), CHUNK, |i, d| {
            let (a, b) = (&a[i * CHUNK..][..d.len()], &b[i * CHUNK..][..d.len()]);
            fastmath::map2(d, a, b, |x, y| (x + y).max(0.0));
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// An element-wise activation computed with fastmath.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    GeluErf,
    Silu,
    Sigmoid,
    Tanh,
}

impl Activation {
    fn composed(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::GeluErf => x.gelu_erf(),
            Activation::Silu => x.silu(),
            Activation::Sigmoid => candle_nn::ops::sigmoid(x),
            Activation::Tanh => x.tanh(),
        }
    }
}

/// `act` applied to every value of x.
pub fn activation(x: &Tensor, act: Activation) -> Result<Tensor> {
    if !cpu_f32(x) {
        return act.composed(x);
    }
    x.contiguous()?.apply_op1_no_bwd(&ActivationOp(act))
}

struct ActivationOp(Activation);

impl candle_core::CustomOp1 for ActivationOp {
    fn name(&self) -> &'static str {
        "stereoflow-activation"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let [x] = f32_inputs("stereoflow-activation", [(s, l)])?;
        // One monomorphic loop per activation, each compiled for the CPU's vector width.
        fn run(src: &[f32], f: impl Fn(f32) -> f32 + Copy + Sync + Send) -> Vec<f32> {
            const CHUNK: usize = 1 << 14;
            fastmath::par_filled(src.len(), CHUNK, |i, d| {
                fastmath::map1(d, &src[i * CHUNK..][..d.len()], f)
            })
        }
        let out = match self.0 {
            Activation::GeluErf => run(x, fastmath::gelu_erf),
            Activation::Silu => run(x, fastmath::silu),
            Activation::Sigmoid => run(x, fastmath::sigmoid),
            Activation::Tanh => run(x, fastmath::tanh),
        };
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// The StereoDiT pixel decoder's block, x + silu(rms(x) W1) W2, with per-patch
/// weights W1 (hx, hx r) and W2 (hx r, hx) taken from `params` (N, 2 hx^2 r)
/// and L2-normalised over their input axis; x is (N, P*P, hx). One task per
/// patch does it all in cache: candle's composition writes eight tensors of
/// up to P*P*hx*r values per patch.
pub fn nerf_block(
    x: &Tensor,
    params: &Tensor,
    rms_weight: &Tensor,
    hx: usize,
    ratio: usize,
    eps: f64,
) -> Result<Tensor> {
    if !cpu_f32(x) || params.dtype() != DType::F32 {
        return nerf_block_composed(x, params, rms_weight, hx, ratio, eps);
    }
    let packed = rms_weight.to_dtype(DType::F32)?.contiguous()?;
    x.contiguous()?.apply_op3_no_bwd(
        &params.contiguous()?,
        &packed,
        &NerfBlock { hx, ratio, eps },
    )
}

/// L2-normalises w (N, I, O) over its input axis I (eps 1e-12, as F.normalize).
fn normalize_inputs(w: &Tensor) -> Result<Tensor> {
    let norm = w.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?;
    w.broadcast_div(&norm)
}

/// [`nerf_block`] as candle ops: its path off the CPU, and the reference of its tests and
/// of `examples/bench_ops.rs`.
pub fn nerf_block_composed(
    x: &Tensor,
    params: &Tensor,
    rms_weight: &Tensor,
    hx: usize,
    ratio: usize,
    eps: f64,
) -> Result<Tensor> {
    let n = hx * hx * ratio;
    let w1 = normalize_inputs(&params.narrow(1, 0, n)?.reshape(((), hx, hx * ratio))?)?;
    let w2 = normalize_inputs(&params.narrow(1, n, n)?.reshape(((), hx * ratio, hx))?)?;
    let y = rms_norm_composed(x, rms_weight, eps)?
        .matmul(&w1)?
        .silu()?
        .matmul(&w2)?;
    x + y
}

struct NerfBlock {
    hx: usize,
    ratio: usize,
    eps: f64,
}

impl candle_core::CustomOp3 for NerfBlock {
    fn name(&self) -> &'static str {
        "stereoflow-nerf-block"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [x, params, g] = f32_inputs("stereoflow-nerf-block", [(s1, l1), (s2, l2), (s3, l3)])?;
        let (hx, wide) = (self.hx, self.hx * self.ratio);
        let (patches, pixels, hx_x) = l1.shape().dims3()?;
        let n = hx * wide;
        if hx_x != hx || l2.shape().dims2()? != (patches, 2 * n) || g.len() != hx {
            candle_core::bail!(
                "stereoflow-nerf-block: shapes {:?} {:?} {:?} do not fit hx {hx}, ratio {}",
                l1.shape(),
                l2.shape(),
                l3.shape(),
                self.ratio
            );
        }
        let isa = fastmath::Isa::best();
        let out = fastmath::par_filled(x.len(), pixels * hx, |i, dst| {
            let (src, p) = (
                &x[i * pixels * hx..][..dst.len()],
                &params[i * 2 * n..][..2 * n],
            );
            nerf_patch(isa, src, &p[..n], &p[n..], g, wide, self.eps, dst);
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Column norms of w (rows x cols, row-major), as F.normalize over the rows: 1 / max(|col|, 1e-12).
fn inverse_column_norms(w: &[f32], cols: usize) -> Vec<f32> {
    let mut norms = vec![0f32; cols];
    for row in w.chunks_exact(cols) {
        for (s, &v) in norms.iter_mut().zip(row) {
            *s += v * v;
        }
    }
    norms.iter().map(|s| 1.0 / s.sqrt().max(1e-12)).collect()
}

/// One patch of [`NerfBlock`]: dst = src + silu(rms(src) W1) W2, src (pixels, hx), W1 (hx,
/// wide) and W2 (wide, hx) as the parameters hold them (normalised here); by the AVX2 tiles
/// where the CPU has them, else by two GEMMs.
#[allow(clippy::too_many_arguments)]
fn nerf_patch(
    isa: fastmath::Isa,
    src: &[f32],
    w1: &[f32],
    w2: &[f32],
    g: &[f32],
    wide: usize,
    eps: f64,
    dst: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if isa != fastmath::Isa::Portable {
        // SAFETY: the CPU has AVX2 and FMA (every Isa but Portable implies them); the slices
        // have the sizes the function states (checked by the caller's shape test).
        return unsafe { nerf_patch_avx2(src, w1, w2, g, wide, eps as f32, dst) };
    }
    let _ = isa;
    nerf_patch_gemm(src, w1, w2, g, wide, eps, dst)
}

/// [`nerf_patch`] by the gemm crate: normalised copies of the weights and of src, then
/// h = xn W1, silu, dst = src + silu(h) W2.
fn nerf_patch_gemm(
    src: &[f32],
    w1: &[f32],
    w2: &[f32],
    g: &[f32],
    wide: usize,
    eps: f64,
    dst: &mut [f32],
) {
    let hx = g.len();
    let pixels = src.len() / hx;
    let scaled = |w: &[f32], cols: usize| -> Vec<f32> {
        let inv = inverse_column_norms(w, cols);
        w.chunks_exact(cols)
            .flat_map(|row| row.iter().zip(&inv).map(|(v, s)| v * s))
            .collect()
    };
    let (w1, w2) = (scaled(w1, wide), scaled(w2, hx));
    // RMSNorm as GroupNorm's loop: the weight as scale, no shift.
    let rms = GroupNorm {
        len: hx,
        eps,
        norm: Norm::Rms,
        relu: false,
    };
    let g_affine: Vec<f32> = g
        .iter()
        .copied()
        .chain(std::iter::repeat_n(0.0, hx))
        .collect();
    let mut xn = src.to_vec();
    for row in xn.chunks_exact_mut(hx) {
        rms.normalise_here(row, &g_affine);
    }
    let mut h = vec![0f32; pixels * wide];
    dst.copy_from_slice(src);
    // SAFETY: row-major operands of the stated sizes: h (pixels x wide) = xn (pixels x
    // hx) w1 (hx x wide); then dst (pixels x hx) += silu(h) w2 (wide x hx).
    unsafe {
        matmul(
            (pixels, wide, hx),
            h.as_mut_ptr(),
            wide,
            false,
            MatRef::rows(xn.as_ptr(), hx),
            MatRef::rows(w1.as_ptr(), wide),
            Parallelism::None,
        );
    }
    let mut hs = vec![0f32; pixels * wide];
    fastmath::map1(&mut hs, &h, fastmath::silu);
    unsafe {
        matmul(
            (pixels, hx, wide),
            dst.as_mut_ptr(),
            hx,
            true,
            MatRef::rows(hs.as_ptr(), wide),
            MatRef::rows(w2.as_ptr(), hx),
            Parallelism::None,
        );
    }
}

/// Pixels per register tile of [`nerf_patch_avx2`].
const NERF_ROWS: usize = 4;
/// Columns per register tile: two AVX2 vectors, so a tile holds 4 x 2 accumulators and
/// leaves registers for the two weight loads and the broadcasts.
const NERF_COLS: usize = 16;

/// [`nerf_patch`] in register tiles. The RMS scale and the norm's weight fold into the
/// first product, h = (src diag(g) W1) / rms(src) row by row, so src is read in place; the
/// weights are copied once, normalised and padded with zero columns to whole tiles. The
/// products are small (256 x 16 x 32 for stereoflow-cpu), where the gemm crate spent as
/// long packing and dispatching as multiplying, and silu runs on each tile while it is in
/// cache. Same values as the GEMMs up to rounding: the sums in another order, the RMS sum
/// in f32 (GroupNorm's adds its lanes in f64), silu by the FMA exp.
///
/// # Safety
/// The CPU has AVX2 and FMA; src and dst hold whole rows of g.len() values, w1 is
/// g.len() x wide and w2 wide x g.len().
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn nerf_patch_avx2(
    src: &[f32],
    w1: &[f32],
    w2: &[f32],
    g: &[f32],
    wide: usize,
    eps: f32,
    dst: &mut [f32],
) {
    let hx = g.len();
    let pixels = src.len() / hx;
    let (wp, hp) = (
        wide.next_multiple_of(NERF_COLS),
        hx.next_multiple_of(NERF_COLS),
    );
    assert!(
        src.len() == pixels * hx
            && dst.len() == src.len()
            && w1.len() == hx * wide
            && w2.len() == wide * hx
    );
    let mut a = vec![0f32; hx * wp];
    let inv1 = inverse_column_norms(w1, wide);
    for ((row, src_row), &gi) in a.chunks_exact_mut(wp).zip(w1.chunks_exact(wide)).zip(g) {
        for ((d, &v), &s) in row.iter_mut().zip(src_row).zip(&inv1) {
            *d = v * s * gi;
        }
    }
    let mut b = vec![0f32; wide * hp];
    let inv2 = inverse_column_norms(w2, hx);
    for (row, src_row) in b.chunks_exact_mut(hp).zip(w2.chunks_exact(hx)) {
        for ((d, &v), &s) in row.iter_mut().zip(src_row).zip(&inv2) {
            *d = v * s;
        }
    }
    // The sums first, then 1 / sqrt in a loop of its own, which vectorizes.
    let mut inv_rms: Vec<f32> = src
        .chunks_exact(hx)
        .map(|row| sum_of_squares_avx2(row))
        .collect();
    for v in &mut inv_rms {
        *v = 1.0 / (*v / hx as f32 + eps).sqrt();
    }
    let mut h = vec![0f32; pixels * wp];
    let full = pixels - pixels % NERF_ROWS;
    for p0 in (0..full).step_by(NERF_ROWS) {
        nerf_tile_a::<NERF_ROWS>(
            &src[p0 * hx..],
            hx,
            &a,
            wp,
            &inv_rms[p0..],
            &mut h[p0 * wp..],
        );
    }
    for p0 in full..pixels {
        nerf_tile_a::<1>(
            &src[p0 * hx..],
            hx,
            &a,
            wp,
            &inv_rms[p0..],
            &mut h[p0 * wp..],
        );
    }
    for p0 in (0..full).step_by(NERF_ROWS) {
        nerf_tile_b::<NERF_ROWS>(
            &h[p0 * wp..],
            wp,
            wide,
            &b,
            hp,
            &src[p0 * hx..],
            hx,
            &mut dst[p0 * hx..],
        );
    }
    for p0 in full..pixels {
        nerf_tile_b::<1>(
            &h[p0 * wp..],
            wp,
            wide,
            &b,
            hp,
            &src[p0 * hx..],
            hx,
            &mut dst[p0 * hx..],
        );
    }
}

/// The sum of the squares of row, eight lanes at a time (a plain f32 sum is one chain of
/// dependent adds: LLVM may not reorder it).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sum_of_squares_avx2(row: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = _mm256_setzero_ps();
    let chunks = row.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().map(|v| v * v).sum();
    for c in chunks {
        // SAFETY: c holds 8 values.
        let v = _mm256_loadu_ps(c.as_ptr());
        acc = _mm256_fmadd_ps(v, v, acc);
    }
    let half = _mm_add_ps(_mm256_castps256_ps128(acc), _mm256_extractf128_ps(acc, 1));
    let pair = _mm_add_ps(half, _mm_movehl_ps(half, half));
    _mm_cvtss_f32(_mm_add_ss(pair, _mm_shuffle_ps(pair, pair, 1))) + tail
}

/// R rows of x (row stride xs, the first k values of each read) times the k x 16 block of w
/// at columns c0.. (row stride ws): the register tile both of [`nerf_patch_avx2`]'s products
/// accumulate, two vectors per row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn nerf_tile<const R: usize>(
    x: &[f32],
    xs: usize,
    k: usize,
    w: &[f32],
    ws: usize,
    c0: usize,
) -> [[std::arch::x86_64::__m256; 2]; R] {
    use std::arch::x86_64::*;
    assert!(R == 0 || x.len() >= (R - 1) * xs + k);
    assert!(c0 + NERF_COLS <= ws && w.len() >= k * ws);
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    for i in 0..k {
        // SAFETY: i < k and c0 + 16 <= ws: inside w (asserted above).
        let (w0, w1) = (
            _mm256_loadu_ps(w.as_ptr().add(i * ws + c0)),
            _mm256_loadu_ps(w.as_ptr().add(i * ws + c0 + 8)),
        );
        for (r, acc) in acc.iter_mut().enumerate() {
            let v = _mm256_set1_ps(x[r * xs + i]);
            acc[0] = _mm256_fmadd_ps(v, w0, acc[0]);
            acc[1] = _mm256_fmadd_ps(v, w1, acc[1]);
        }
    }
    acc
}

/// h (R rows of wp) = silu(inv_rms[r] * src (R rows of hx) a (hx x wp)), NERF_COLS columns at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn nerf_tile_a<const R: usize>(
    src: &[f32],
    hx: usize,
    a: &[f32],
    wp: usize,
    inv_rms: &[f32],
    h: &mut [f32],
) {
    use std::arch::x86_64::*;
    assert!(
        src.len() >= R * hx
            && a.len() == hx * wp
            && inv_rms.len() >= R
            && h.len() >= R * wp
            && wp.is_multiple_of(NERF_COLS)
    );
    for c0 in (0..wp).step_by(NERF_COLS) {
        let acc = nerf_tile::<R>(src, hx, hx, a, wp, c0);
        for (r, acc) in acc.iter().enumerate() {
            let row = &mut h[r * wp + c0..][..NERF_COLS];
            let s = _mm256_set1_ps(inv_rms[r]);
            // SAFETY: row holds 16 values.
            _mm256_storeu_ps(
                row.as_mut_ptr(),
                fastmath::silu_avx2(_mm256_mul_ps(acc[0], s)),
            );
            _mm256_storeu_ps(
                row.as_mut_ptr().add(8),
                fastmath::silu_avx2(_mm256_mul_ps(acc[1], s)),
            );
        }
    }
}

/// dst (R rows of hx) = src + h (R rows of wp, the first `wide` read) b (wide x hp), the
/// columns past hx dropped.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn nerf_tile_b<const R: usize>(
    h: &[f32],
    wp: usize,
    wide: usize,
    b: &[f32],
    hp: usize,
    src: &[f32],
    hx: usize,
    dst: &mut [f32],
) {
    use std::arch::x86_64::*;
    assert!(
        h.len() >= R * wp
            && wide <= wp
            && b.len() == wide * hp
            && hx <= hp
            && hp.is_multiple_of(NERF_COLS)
            && src.len() >= R * hx
            && dst.len() >= R * hx
    );
    for c0 in (0..hp).step_by(NERF_COLS) {
        let acc = nerf_tile::<R>(h, wp, wide, b, hp, c0);
        for (r, acc) in acc.iter().enumerate() {
            let (s, d) = (&src[r * hx..][..hx], &mut dst[r * hx..][..hx]);
            if c0 + NERF_COLS <= hx {
                // SAFETY: columns c0..c0 + 16 are inside the row of hx.
                _mm256_storeu_ps(
                    d.as_mut_ptr().add(c0),
                    _mm256_add_ps(_mm256_loadu_ps(s.as_ptr().add(c0)), acc[0]),
                );
                _mm256_storeu_ps(
                    d.as_mut_ptr().add(c0 + 8),
                    _mm256_add_ps(_mm256_loadu_ps(s.as_ptr().add(c0 + 8)), acc[1]),
                );
                continue;
            }
            let mut tile = [0f32; NERF_COLS];
            // SAFETY: tile holds 16 values.
            _mm256_storeu_ps(tile.as_mut_ptr(), acc[0]);
            _mm256_storeu_ps(tile.as_mut_ptr().add(8), acc[1]);
            for j in c0..hx {
                d[j] = s[j] + tile[j - c0];
            }
        }
    }
}

/// The StereoDiT pixel decoder's input embedding, grouped per patch: for pixel (y, x) of
/// patch q at position k inside it, channel c is
/// `sum_i xu[i, y, x] w_i[c] + cost[c, y/f, x/f] + pos[k, c]` (the sum in channel order),
/// where `xu` is (B, n, H, W) (the disparity, then the photometric channels), `cost`
/// (B, hx, H/f, W/f) the embedded cost features, and `table` (n + P*P, hx) holds w_0..w_{n-1}
/// and the position rows. Returns (B * H/P * W/P, P*P, hx), patches and their pixels
/// row-major. One pass instead of the composition's nearest upsampling, n broadcasts, a
/// permuted copy and a broadcast add.
pub fn pixel_embed(xu: &Tensor, cost: &Tensor, table: &Tensor, patch: usize) -> Result<Tensor> {
    let (b, n, h, w) = xu.dims4()?;
    let (bc, hx, hs, ws) = cost.dims4()?;
    let f = h.checked_div(hs).unwrap_or(0);
    if n == 0
        || bc != b
        || hx == 0
        || patch == 0
        || h % patch != 0
        || w % patch != 0
        || f == 0
        || hs * f != h
        || ws * f != w
        || table.dims2()? != (n + patch * patch, hx)
    {
        candle_core::bail!(
            "pixel_embed: inputs {:?} {:?} {:?} do not fit patch {patch}",
            xu.dims(),
            cost.dims(),
            table.dims()
        );
    }
    if !cpu_f32(xu) || !cpu_f32(cost) || !cpu_f32(table) {
        return pixel_embed_composed(xu, cost, table, patch);
    }
    xu.contiguous()?.apply_op3_no_bwd(
        &cost.permute((0, 2, 3, 1))?.contiguous()?,
        &table.contiguous()?,
        &PixelEmbed {
            patch,
            b,
            n,
            h,
            w,
            f,
        },
    )
}

fn pixel_embed_composed(
    xu: &Tensor,
    cost: &Tensor,
    table: &Tensor,
    patch: usize,
) -> Result<Tensor> {
    let (b, n, h, w) = xu.dims4()?;
    let hx = cost.dim(1)?;
    let column = |i: usize| table.narrow(0, i, 1)?.reshape((1, hx, 1, 1));
    let cost = super::movement::nearest_up(cost, h / cost.dim(2)?)?;
    let mut full = xu.narrow(1, 0, 1)?.broadcast_mul(&column(0)?)?;
    for i in 1..n {
        full = (full + xu.narrow(1, i, 1)?.broadcast_mul(&column(i)?)?)?;
    }
    let full = full.add(&cost)?;
    let (gh, gw) = (h / patch, w / patch);
    let grouped = full
        .reshape((b, hx, gh, patch, gw, patch))?
        .permute((0, 2, 4, 3, 5, 1))?
        .contiguous()?
        .reshape((b * gh * gw, patch * patch, hx))?;
    grouped.broadcast_add(&table.narrow(0, n, patch * patch)?)
}

struct PixelEmbed {
    patch: usize,
    b: usize,
    /// Per-pixel input channels (the disparity and the photometric ones).
    n: usize,
    h: usize,
    w: usize,
    /// The cost features' downscale factor.
    f: usize,
}

impl candle_core::CustomOp3 for PixelEmbed {
    fn name(&self) -> &'static str {
        "stereoflow-pixel-embed"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        // cost arrives channels-last: (B, H/f, W/f, hx).
        let [xu, cost, table] =
            f32_inputs("stereoflow-pixel-embed", [(s1, l1), (s2, l2), (s3, l3)])?;
        let (p, n, h, w, f) = (self.patch, self.n, self.h, self.w, self.f);
        let hx = table.len() / (n + p * p);
        let (gh, gw) = (h / p, w / p);
        let (weights, pos) = table.split_at(n * hx);
        let out = fastmath::par_filled(self.b * h * w * hx, p * p * hx, |q, dst| {
            fastmath::vectorized(
                #[inline(always)]
                || {
                    let (b, gy, gx) = (q / (gh * gw), q / gw % gh, q % gw);
                    for (k, (d, pk)) in dst
                        .chunks_exact_mut(hx)
                        .zip(pos.chunks_exact(hx))
                        .enumerate()
                    {
                        let (y, x) = (gy * p + k / p, gx * p + k % p);
                        let at = |i: usize| xu[((b * n + i) * h + y) * w + x];
                        let first = at(0);
                        d.iter_mut()
                            .zip(&weights[..hx])
                            .for_each(|(d, &wt)| *d = first * wt);
                        for i in 1..n {
                            let v = at(i);
                            d.iter_mut()
                                .zip(&weights[i * hx..(i + 1) * hx])
                                .for_each(|(d, &wt)| *d += v * wt);
                        }
                        let c0 = ((b * (h / f) + y / f) * (w / f) + x / f) * hx;
                        for ((d, &c), &pb) in d.iter_mut().zip(&cost[c0..c0 + hx]).zip(pk) {
                            *d = (*d + c) + pb;
                        }
                    }
                },
            )
        });
        Ok((
            CpuStorage::F32(out),
            Shape::from((self.b * gh * gw, p * p, hx)),
        ))
    }
}

/// The ConvGRU's gates, written over the two maps they come from. With zr =
/// convzr(cat(h, x)) (B, 2n, H, W), the context terms c = (cz | cr | cq) (B, 3n, H, W),
/// the hidden state h (B, n, H, W) and hx = cat(h, x), returns (rx, zh): rx = [r*h | x]
/// (convq's input) in hx's storage and zh = [z | h] (what [`gru_update`] reads) in zr's,
/// z = sigmoid(zr_z + cz), r = sigmoid(zr_r + cr). zr and hx must be tensors no one else
/// holds (fresh outputs): on the CPU their storage is overwritten. A fresh [r*h | x | z | h]
/// map beside them was stage 2's peak at full resolution (190 MB more at 2964x2000).
pub fn gru_gates(zr: Tensor, c: &Tensor, h: &Tensor, hx: Tensor) -> Result<(Tensor, Tensor)> {
    let n = zr.dim(1)? / 2;
    if !cpu_f32(&zr) || !cpu_f32(c) || !cpu_f32(h) || !cpu_f32(&hx) {
        let z = candle_nn::ops::sigmoid(&(zr.narrow(1, 0, n)? + c.narrow(1, 0, n)?)?)?;
        let r = candle_nn::ops::sigmoid(&(zr.narrow(1, n, n)? + c.narrow(1, n, n)?)?)?;
        let x = hx.narrow(1, n, hx.dim(1)? - n)?;
        return Ok((Tensor::cat(&[&(r * h)?, &x], 1)?, Tensor::cat(&[&z, h], 1)?));
    }
    let (c, h) = (c.contiguous()?, h.contiguous()?);
    let (zr, hx) = (zr.contiguous()?, hx.contiguous()?);
    // r first: it reads zr's r half, which the second op replaces by h.
    hx.inplace_op3(&zr, &c, &GruGate::ResetTimesHidden { n })?;
    zr.inplace_op3(&c, &h, &GruGate::UpdateAndHidden { n })?;
    Ok((hx, zr))
}

/// h' = (1 - z) h + z tanh(q + cq), with q = convq(...) (B, n, H, W), c the
/// context terms (B, 3n, H, W) and `gates` ending in [z | h] (the `zh` of [`gru_gates`]).
pub fn gru_update(q: &Tensor, c: &Tensor, gates: &Tensor) -> Result<Tensor> {
    let n = q.dim(1)?;
    if !cpu_f32(q) || !cpu_f32(c) || !cpu_f32(gates) {
        let width = gates.dim(1)?;
        let (z, h) = (
            gates.narrow(1, width - 2 * n, n)?,
            gates.narrow(1, width - n, n)?,
        );
        let qt = (q + c.narrow(1, 2 * n, n)?)?.tanh()?;
        return (z.affine(-1.0, 1.0)? * h)? + (z * qt)?;
    }
    q.contiguous()?
        .apply_op3_no_bwd(&c.contiguous()?, &gates.contiguous()?, &GruUpdate)
}

/// The two in-place halves of [`gru_gates`].
enum GruGate {
    /// On hx (B, n + cx, H, W), reading zr and c: its first n planes h become r * h.
    ResetTimesHidden { n: usize },
    /// On zr (B, 2n, H, W), reading c and h: z over its first n planes, h over the rest.
    UpdateAndHidden { n: usize },
}

impl candle_core::InplaceOp3 for GruGate {
    fn name(&self) -> &'static str {
        "stereoflow-gru-gates"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let name = self.name();
        let [a, b] = f32_inputs(name, [(s2, l2), (s3, l3)])?;
        let dst = f32_input_mut(name, s1, l1)?;
        let (bn, width, h, w) = l1.shape().dims4()?;
        let px = h * w;
        let (n, fits) = match *self {
            GruGate::ResetTimesHidden { n } => (
                n,
                width >= n && a.len() == bn * 2 * n * px && b.len() == bn * 3 * n * px,
            ),
            GruGate::UpdateAndHidden { n } => (
                n,
                width == 2 * n && a.len() == bn * 3 * n * px && b.len() == bn * n * px,
            ),
        };
        if !fits || dst.len() != bn * width * px {
            candle_core::bail!(
                "{name}: shapes {:?} {:?} {:?} do not fit",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        fn plane(t: &[f32], px: usize, channels: usize, bi: usize, k: usize) -> &[f32] {
            &t[(bi * channels + k) * px..][..px]
        }
        dst.par_chunks_mut(px.max(1))
            .enumerate()
            .for_each(|(i, d)| {
                let (bi, ch) = (i / width, i % width);
                match *self {
                    GruGate::ResetTimesHidden { .. } if ch < n => {
                        let (zr_r, cr) = (
                            plane(a, px, 2 * n, bi, n + ch),
                            plane(b, px, 3 * n, bi, n + ch),
                        );
                        fastmath::vectorized(
                            #[inline(always)]
                            || {
                                for ((d, &u), &v) in d.iter_mut().zip(zr_r).zip(cr) {
                                    *d *= fastmath::sigmoid(u + v);
                                }
                            },
                        )
                    }
                    GruGate::ResetTimesHidden { .. } => {} // x stays
                    GruGate::UpdateAndHidden { .. } if ch < n => {
                        let cz = plane(a, px, 3 * n, bi, ch);
                        fastmath::vectorized(
                            #[inline(always)]
                            || {
                                for (d, &v) in d.iter_mut().zip(cz) {
                                    *d = fastmath::sigmoid(*d + v);
                                }
                            },
                        )
                    }
                    GruGate::UpdateAndHidden { .. } => {
                        d.copy_from_slice(plane(b, px, n, bi, ch - n))
                    }
                }
            });
        Ok(())
    }
}

struct GruUpdate;

impl candle_core::CustomOp3 for GruUpdate {
    fn name(&self) -> &'static str {
        "stereoflow-gru-update"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [q, c, g] = f32_inputs("stereoflow-gru-update", [(s1, l1), (s2, l2), (s3, l3)])?;
        let (b, n, h, w) = l1.shape().dims4()?;
        let (bc, three_n, hc, wc) = l2.shape().dims4()?;
        let (bg, width, hg, wg) = l3.shape().dims4()?;
        if three_n != 3 * n
            || width < 2 * n
            || (bc, hc, wc) != (b, h, w)
            || (bg, hg, wg) != (b, h, w)
        {
            candle_core::bail!(
                "stereoflow-gru-update: shapes {:?} {:?} {:?} do not fit",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let px = h * w;
        let out = fastmath::par_filled(b * n * px, px, |i, dst| {
            let (bi, k) = (i / n, i % n);
            let qp = &q[i * px..(i + 1) * px];
            let cq = &c[(bi * 3 * n + 2 * n + k) * px..][..px];
            let z = &g[(bi * width + width - 2 * n + k) * px..][..px];
            let hp = &g[(bi * width + width - n + k) * px..][..px];
            fastmath::map4(dst, qp, cq, z, hp, |qv, cv, zv, hv| {
                (1.0 - zv) * hv + zv * fastmath::tanh(qv + cv)
            });
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tests::{max_diff, values};

    #[test]
    fn cat_channels_matches_candle() {
        let dev = candle_core::Device::Cpu;
        for (seed, &(b, h, w)) in [(2, 3, 5), (1, 1, 1), (3, 4, 7)].iter().enumerate() {
            let parts: Vec<Tensor> = [1, 4, 2]
                .iter()
                .enumerate()
                .map(|(j, &c)| {
                    Tensor::from_vec(
                        values(b * c * h * w, (seed * 10 + j) as u64),
                        (b, c, h, w),
                        &dev,
                    )
                    .unwrap()
                })
                .collect();
            assert_eq!(
                max_diff(
                    &cat_channels(&parts).unwrap(),
                    &Tensor::cat(&parts, 1).unwrap()
                ),
                0.0
            );
            // A non-contiguous part, and shapes candle must refuse.
            let t = parts[1]
                .transpose(2, 3)
                .unwrap()
                .transpose(2, 3)
                .unwrap()
                .narrow(1, 1, 2)
                .unwrap();
            assert_eq!(
                max_diff(
                    &cat_channels(&[t.clone(), parts[0].clone()]).unwrap(),
                    &Tensor::cat(&[t, parts[0].clone()], 1).unwrap()
                ),
                0.0
            );
        }
        let a = Tensor::zeros((1, 2, 3, 4), DType::F32, &dev).unwrap();
        let other = Tensor::zeros((1, 2, 3, 5), DType::F32, &dev).unwrap();
        assert!(cat_channels(&[a, other]).is_err());
    }

    #[test]
    fn pool2x_matches_the_composition_exactly() {
        let dev = candle_core::Device::Cpu;
        for (seed, &(b, c, h, w)) in [
            (1, 2, 7, 9),
            (2, 3, 8, 8),
            (1, 1, 1, 1),
            (1, 2, 2, 5),
            (1, 1, 5, 1),
        ]
        .iter()
        .enumerate()
        {
            let x = Tensor::from_vec(values(b * c * h * w, seed as u64 + 3), (b, c, h, w), &dev)
                .unwrap();
            let want = x
                .pad_with_zeros(2, 1, 1)
                .unwrap()
                .pad_with_zeros(3, 1, 1)
                .unwrap()
                .avg_pool2d_with_stride((3, 3), (2, 2))
                .unwrap();
            let got = pool2x(&x).unwrap().unwrap();
            assert_eq!(got.dims(), want.dims());
            assert_eq!(max_diff(&got, &want), 0.0, "{:?}", (b, c, h, w));
        }
    }
    use candle_core::Device;

    /// Each fused normalisation against its candle composition, over shapes
    /// with one value per group, odd sizes, offsets far from zero (where a
    /// one-pass variance would cancel) and non-contiguous inputs.
    #[test]
    fn norms_match_their_compositions() {
        let dev = Device::Cpu;
        for (i, &(b, c, h, w)) in [
            (1, 3, 5, 7),
            (2, 4, 1, 1),
            (1, 16, 33, 17),
            (3, 2, 9, 64),
            (1, 1, 1, 384),
        ]
        .iter()
        .enumerate()
        {
            let seed = 70 + 5 * i as u64;
            let offset = if i % 2 == 0 { 0.0 } else { 100.0 };
            let data: Vec<f32> = values(b * c * h * w, seed)
                .iter()
                .map(|v| v * 3.0 + offset)
                .collect();
            let x = Tensor::from_vec(data, (b, c, h, w), &dev).unwrap();
            let xt = x
                .transpose(2, 3)
                .unwrap()
                .contiguous()
                .unwrap()
                .transpose(2, 3)
                .unwrap();
            let weight = Tensor::from_vec(values(w, seed + 1), w, &dev).unwrap();
            let bias = Tensor::from_vec(values(w, seed + 2), w, &dev).unwrap();
            for input in [&x, &xt] {
                let tol = 2e-5 * (1.0 + offset / 10.0);
                let d = max_diff(
                    &instance_norm_act(input, 1e-5, false).unwrap(),
                    &instance_norm_composed(input, 1e-5).unwrap(),
                );
                assert!(d <= tol, "instance norm case {i}: {d}");
                let d = max_diff(
                    &instance_norm_act(input, 1e-5, true).unwrap(),
                    &instance_norm_composed(input, 1e-5).unwrap().relu().unwrap(),
                );
                assert!(d <= tol, "instance norm + relu case {i}: {d}");
                let d = max_diff(
                    &layer_norm(input, None, 1e-6).unwrap(),
                    &layer_norm_composed(input, None, 1e-6).unwrap(),
                );
                assert!(d <= tol, "layer norm case {i}: {d}");
                let d = max_diff(
                    &layer_norm(input, Some((&weight, &bias)), 1e-6).unwrap(),
                    &layer_norm_composed(input, Some((&weight, &bias)), 1e-6).unwrap(),
                );
                assert!(d <= tol, "affine layer norm case {i}: {d}");
                let d = max_diff(
                    &rms_norm(input, &weight, 1e-6).unwrap(),
                    &rms_norm_composed(input, &weight, 1e-6).unwrap(),
                );
                assert!(d <= 2e-5, "rms norm case {i}: {d}");
            }
        }
    }

    #[test]
    fn softmax_matches_the_composition() {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(
            values(2 * 3 * 50, 9)
                .iter()
                .map(|v| v * 30.0)
                .collect::<Vec<f32>>(),
            (2, 3, 50),
            &dev,
        )
        .unwrap();
        for dim in 0..3 {
            let d = max_diff(
                &softmax(&x, dim).unwrap(),
                &candle_nn::ops::softmax(&x, dim).unwrap(),
            );
            assert!(d <= 1e-6, "dim {dim}: {d}");
        }
        let xt = x.transpose(1, 2).unwrap();
        let d = max_diff(
            &softmax(&xt, 2).unwrap(),
            &candle_nn::ops::softmax(&xt, 2).unwrap(),
        );
        assert!(d <= 1e-6, "non-contiguous: {d}");
    }

    /// The AVX2 softmax row against the portable one: lengths around the vector width and
    /// the 4096-value sum blocks, large and spread values, a -inf entry, and (one row) a NaN.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn softmax_row_avx2_matches_the_portable_row() {
        if !fastmath::Isa::available().contains(&fastmath::Isa::Avx2) {
            return;
        }
        for (i, &len) in [1usize, 7, 8, 9, 100, 1536, 4096, 4103, 9000]
            .iter()
            .enumerate()
        {
            let mut src: Vec<f32> = values(len, 900 + i as u64)
                .iter()
                .map(|v| v * 30.0)
                .collect();
            if len > 9 {
                src[3] = f32::NEG_INFINITY;
            }
            // A NaN makes the whole row NaN on both sides: one length only.
            if len == 100 {
                src[5] = f32::NAN;
            }
            let (mut want, mut got) = (vec![0f32; len], vec![0f32; len]);
            softmax_row_by(&mut want, &src, row_max_portable, exp_shifted_sum_portable);
            // SAFETY (both closures): the CPU has AVX2 and FMA (checked above).
            softmax_row_by(
                &mut got,
                &src,
                |s| unsafe { row_max_avx2(s) },
                |d, s, m| unsafe { exp_shifted_sum_avx2(d, s, m) },
            );
            for (k, (a, b)) in got.iter().zip(&want).enumerate() {
                // Relative to the value down to the smallest normal float (the -inf entry's
                // output is about 1e-39): tiny outputs are checked too.
                assert!(
                    a.to_bits() == b.to_bits()
                        || (a - b).abs() <= 1e-6 * b.abs().max(f32::MIN_POSITIVE),
                    "len {len}, value {k}: {a} vs {b}"
                );
            }
        }
    }

    /// The fused pixel-decoder block against its candle composition, with
    /// weights generated far from unit norm and a non-contiguous input; then each patch
    /// kernel this CPU has (the AVX2 tiles, the GEMMs) on its own: stereoflow-cpu's shape
    /// (256 pixels, hx 16, ratio 2), pixels not a whole number of tiles (3, 7, 9, 18), and
    /// widths that are not whole tiles (hx 4 and 20, wide 12 and 40).
    #[test]
    fn nerf_block_matches_the_composition() {
        let dev = Device::Cpu;
        for (i, &(patches, pixels, hx, ratio)) in [
            (3, 16, 8, 2),
            (2, 256, 32, 4),
            (5, 9, 4, 3),
            (3, 256, 16, 2),
            (2, 7, 20, 2),
            (2, 18, 16, 1),
            (2, 3, 20, 2),
        ]
        .iter()
        .enumerate()
        {
            let seed = 500 + 7 * i as u64;
            let x = Tensor::from_vec(
                values(patches * pixels * hx, seed),
                (patches, pixels, hx),
                &dev,
            )
            .unwrap();
            let params: Vec<f32> = values(patches * 2 * hx * hx * ratio, seed + 1)
                .iter()
                .map(|v| v * 5.0)
                .collect();
            let params = Tensor::from_vec(params, (patches, 2 * hx * hx * ratio), &dev).unwrap();
            let g = Tensor::from_vec(values(hx, seed + 2), hx, &dev).unwrap();
            let want = nerf_block_composed(&x, &params, &g, hx, ratio, 1e-6).unwrap();
            let d = max_diff(
                &nerf_block(&x, &params, &g, hx, ratio, 1e-6).unwrap(),
                &want,
            );
            assert!(d <= 1e-5, "case {i}: {d}");
            let xt = x
                .transpose(0, 1)
                .unwrap()
                .contiguous()
                .unwrap()
                .transpose(0, 1)
                .unwrap();
            let d = max_diff(
                &nerf_block(&xt, &params, &g, hx, ratio, 1e-6).unwrap(),
                &want,
            );
            assert!(d <= 1e-5, "non-contiguous case {i}: {d}");
            let (xs, ps, gs) = (
                x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                params.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                g.to_vec1::<f32>().unwrap(),
            );
            let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let n = hx * hx * ratio;
            for isa in fastmath::Isa::available() {
                for q in 0..patches {
                    let mut got = vec![f32::NAN; pixels * hx];
                    let p = &ps[q * 2 * n..][..2 * n];
                    nerf_patch(
                        isa,
                        &xs[q * pixels * hx..][..pixels * hx],
                        &p[..n],
                        &p[n..],
                        &gs,
                        hx * ratio,
                        1e-6,
                        &mut got,
                    );
                    // A NaN (an output left unwritten, or a bad value) counts as infinitely far.
                    let d = got
                        .iter()
                        .zip(&want[q * pixels * hx..])
                        .map(|(a, b)| (a - b).abs())
                        .fold(
                            0f32,
                            |m, d| if d.is_nan() { f32::INFINITY } else { m.max(d) },
                        );
                    assert!(d <= 1e-5, "case {i}, {isa:?}, patch {q}: {d}");
                }
            }
        }
    }

    /// The fused pixel embedding against its composition: bit-identical (same operation
    /// order), over two images, factors 1 and 4, 1 to 4 per-pixel channels and a
    /// non-contiguous cost input.
    #[test]
    fn pixel_embed_matches_the_composition_exactly() {
        let dev = Device::Cpu;
        for (i, &(b, n, hx, p, f, gh, gw)) in [
            (2, 2, 8, 4, 4, 3, 5),
            (1, 2, 5, 2, 1, 4, 3),
            (1, 2, 32, 16, 4, 2, 2),
            (2, 4, 8, 4, 2, 2, 3),
            (1, 1, 3, 2, 2, 3, 2),
        ]
        .iter()
        .enumerate()
        {
            let (h, w) = (gh * p, gw * p);
            let seed = 900 + 11 * i as u64;
            let xu = Tensor::from_vec(values(b * n * h * w, seed), (b, n, h, w), &dev).unwrap();
            let cost = Tensor::from_vec(
                values(b * hx * (h / f) * (w / f), seed + 1),
                (b, h / f, w / f, hx),
                &dev,
            )
            .unwrap()
            .permute((0, 3, 1, 2))
            .unwrap();
            let table = Tensor::from_vec(values((n + p * p) * hx, seed + 2), (n + p * p, hx), &dev)
                .unwrap();
            let want = pixel_embed_composed(&xu, &cost, &table, p).unwrap();
            let got = pixel_embed(&xu, &cost, &table, p).unwrap();
            assert_eq!(got.dims(), want.dims());
            assert_eq!(max_diff(&got, &want), 0.0, "case {i}");
        }
        let xu = Tensor::zeros((1, 2, 8, 8), DType::F32, &dev).unwrap();
        let cost = Tensor::zeros((1, 4, 3, 3), DType::F32, &dev).unwrap();
        assert!(pixel_embed(
            &xu,
            &cost,
            &Tensor::zeros((18, 4), DType::F32, &dev).unwrap(),
            4
        )
        .is_err());
    }

    /// The fused GRU gates and update against the composition (two images,
    /// odd sizes, non-contiguous context narrowed from a wider tensor).
    #[test]
    fn gru_gates_and_update_match_the_composition() {
        let dev = Device::Cpu;
        let (b, n, cx, h, w) = (2, 5, 3, 7, 9);
        let t = |c: usize, seed: u64| {
            Tensor::from_vec(
                values(b * c * h * w, seed)
                    .iter()
                    .map(|v| v * 4.0)
                    .collect::<Vec<f32>>(),
                (b, c, h, w),
                &dev,
            )
            .unwrap()
        };
        let (zr, hx, q) = (t(2 * n, 1), t(n + cx, 2), t(n, 3));
        let c = t(3 * n + 2, 4).narrow(1, 1, 3 * n).unwrap();
        let hprev = hx.narrow(1, 0, n).unwrap();
        let x = hx.narrow(1, n, cx).unwrap();
        // The composition, written out as ConvGru did before the fusion.
        let z = candle_nn::ops::sigmoid(
            &(zr.narrow(1, 0, n).unwrap() + c.narrow(1, 0, n).unwrap()).unwrap(),
        )
        .unwrap();
        let r = candle_nn::ops::sigmoid(
            &(zr.narrow(1, n, n).unwrap() + c.narrow(1, n, n).unwrap()).unwrap(),
        )
        .unwrap();
        let rh = (r * &hprev).unwrap();
        let qt = (&q + c.narrow(1, 2 * n, n).unwrap())
            .unwrap()
            .tanh()
            .unwrap();
        let want_h =
            ((z.affine(-1.0, 1.0).unwrap() * &hprev).unwrap() + (&z * qt).unwrap()).unwrap();
        let want_in = Tensor::cat(&[&rh, &x], 1).unwrap();
        // On fresh copies: the two maps are written over.
        let (rx, zh) = gru_gates(zr.copy().unwrap(), &c, &hprev, hx.copy().unwrap()).unwrap();
        assert_eq!(rx.dims(), &[b, n + cx, h, w]);
        assert_eq!(zh.dims(), &[b, 2 * n, h, w]);
        assert!(max_diff(&rx, &want_in) <= 1e-6);
        assert!(max_diff(&zh.narrow(1, 0, n).unwrap(), &z) <= 1e-6);
        assert!(max_diff(&zh.narrow(1, n, n).unwrap(), &hprev) == 0.0);
        assert!(max_diff(&gru_update(&q, &c, &zh).unwrap(), &want_h) <= 1e-6);
    }

    #[test]
    fn activations_match_candle() {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(
            values(3 * 1000, 3)
                .iter()
                .map(|v| v * 12.0)
                .collect::<Vec<f32>>(),
            (3, 1000),
            &dev,
        )
        .unwrap();
        for act in [
            Activation::GeluErf,
            Activation::Silu,
            Activation::Sigmoid,
            Activation::Tanh,
        ] {
            let d = max_diff(&activation(&x, act).unwrap(), &act.composed(&x).unwrap());
            assert!(d <= 6e-6, "{act:?}: {d}");
            let d = max_diff(
                &activation(&x.t().unwrap(), act).unwrap(),
                &act.composed(&x.t().unwrap()).unwrap(),
            );
            assert!(d <= 6e-6, "{act:?} non-contiguous: {d}");
        }
    }

    #[test]
    fn add_relu_matches_the_composition() {
        let dev = Device::Cpu;
        let a = Tensor::from_vec(values(2 * 3 * 40 * 50, 11), (2, 3, 40, 50), &dev).unwrap();
        let b = Tensor::from_vec(values(2 * 3 * 40 * 50, 12), (2, 3, 40, 50), &dev).unwrap();
        let bt = b
            .transpose(2, 3)
            .unwrap()
            .contiguous()
            .unwrap()
            .transpose(2, 3)
            .unwrap();
        let want = (&a + &b).unwrap().relu().unwrap();
        assert_eq!(max_diff(&add_relu(&a, &b).unwrap(), &want), 0.0);
        assert_eq!(max_diff(&add_relu(&a, &bt).unwrap(), &want), 0.0);
        // In place: y's own storage gets relu(y + shortcut), for a strided shortcut too.
        for shortcut in [&b, &bt] {
            let y = a.copy().unwrap();
            assert_eq!(
                max_diff(&add_relu_in_place(y, shortcut).unwrap(), &want),
                0.0
            );
        }
    }

    /// The in-place instance norm writes exactly what the out-of-place one returns.
    #[test]
    fn instance_norm_in_place_matches() {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(values(2 * 5 * 30 * 70, 21), (2, 5, 30, 70), &dev).unwrap();
        let x = x.affine(3.0, 7.0).unwrap();
        for relu in [false, true] {
            let want = instance_norm_act(&x, 1e-5, relu).unwrap();
            let got = instance_norm_act_in_place(x.copy().unwrap(), 1e-5, relu).unwrap();
            assert_eq!(max_diff(&got, &want), 0.0, "relu {relu}");
            let composed = instance_norm_composed(&x, 1e-5).unwrap();
            let composed = if relu {
                composed.relu().unwrap()
            } else {
                composed
            };
            assert!(max_diff(&got, &composed) < 1e-5, "relu {relu}");
        }
    }
}
