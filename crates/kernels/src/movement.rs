//! Data movement in parallel: strided copies (what `.contiguous()` does after a permute,
//! narrow or broadcast) and the depth stacking of the 3D convolutions. candle makes these
//! copies on the calling thread; on 2 threads the other one waited through them (perf,
//! stereoflow-cpu on Motorcycle: candle's copies and gathers were a third of the time one
//! thread ran alone). CPU f32 only; elsewhere candle's ops, which the tests compare against.

use super::common::{cpu_f32, f32_inputs};
use super::fastmath;
use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};

/// Floats one task copies (whole rows of the output's last axis).
const TASK_FLOATS: usize = 16 * 1024;

/// `x.contiguous()`, the copy split across the thread pool by rows of the last axis.
pub fn contiguous(x: &Tensor) -> Result<Tensor> {
    if x.is_contiguous() || !cpu_f32(x) || x.rank() == 0 || x.elem_count() == 0 {
        return x.contiguous();
    }
    x.apply_op1_no_bwd(&StridedCopy)
}

struct StridedCopy;

impl candle_core::CustomOp1 for StridedCopy {
    fn name(&self) -> &'static str {
        "stereoflow-contiguous"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(src) = storage else {
            candle_core::bail!("stereoflow-contiguous: f32 only");
        };
        let (dims, strides, start) = (layout.dims(), layout.stride(), layout.start_offset());
        let rank = dims.len();
        let (row, row_stride) = (dims[rank - 1], strides[rank - 1]);
        // The furthest value the view reaches must lie inside the storage (candle's layouts do;
        // checked so a bad one errors instead of reading out of bounds below).
        let last = start
            + dims
                .iter()
                .zip(strides)
                .map(|(&d, &s)| d.saturating_sub(1) * s)
                .sum::<usize>();
        if row == 0 || last >= src.len() {
            candle_core::bail!(
                "stereoflow-contiguous: view {dims:?} / {strides:?} from {start} outside {} values",
                src.len()
            );
        }
        let rows_per_task = (TASK_FLOATS / row).max(1);
        // SAFETY: each task writes every value of its rows (a whole row per iteration).
        let out = unsafe {
            fastmath::par_written(
                layout.shape().elem_count(),
                rows_per_task * row,
                |task, dst| {
                    for (k, out_row) in dst.chunks_exact_mut(row).enumerate() {
                        // Row r's first value: r's index over the leading axes, innermost first.
                        let (mut r, mut at) = (task * rows_per_task + k, start);
                        for (&d, &s) in dims[..rank - 1].iter().zip(&strides[..rank - 1]).rev() {
                            at += (r % d) * s;
                            r /= d;
                        }
                        if row_stride == 1 {
                            fastmath::write_slice(out_row, &src[at..at + row]);
                        } else {
                            for (j, v) in out_row.iter_mut().enumerate() {
                                v.write(src[at + j * row_stride]);
                            }
                        }
                    }
                },
            )
        };
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

/// Output depths of a conv3d (kernel depth k, stride s, padding p) over an input of depth d;
/// an error where the padded depth is shorter than the kernel or the stride is 0.
pub fn conv3d_depth_out(d: usize, k: usize, s: usize, p: usize) -> Result<usize> {
    if d + 2 * p < k || s == 0 {
        candle_core::bail!("conv3d: depth {d} with padding {p} is shorter than the kernel ({k})");
    }
    Ok((d + 2 * p - k) / s + 1)
}

/// The input of a conv3d (kernel depth k, stride s, padding p) at output depths `outputs`
/// (within [`conv3d_depth_out`]), run as one conv2d over depth-stacked planes: x (B, C, D,
/// H, W) -> (B * n, k * C, H, W) for n output depths, plane (b * n + i, kz * C + c) =
/// x(b, c, (outputs.start + i) * s + kz - p), zero outside the depth. One pass instead of
/// a permute, a concatenation with zeros and an index_select.
pub fn depth_taps(
    x: &Tensor,
    k: usize,
    s: usize,
    p: usize,
    outputs: std::ops::Range<usize>,
) -> Result<Tensor> {
    let (_, _, d, _, _) = x.dims5()?;
    let d_out = conv3d_depth_out(d, k, s, p)?;
    if outputs.start >= outputs.end || outputs.end > d_out {
        candle_core::bail!("conv3d: output depths {outputs:?} outside 0..{d_out}");
    }
    if !cpu_f32(x) || x.elem_count() == 0 {
        return depth_taps_composed(x, k, s, p, outputs);
    }
    x.contiguous()?.apply_op1_no_bwd(&DepthTaps {
        k,
        s,
        p,
        first: outputs.start,
        n: outputs.len(),
    })
}

/// depth_taps from candle's ops (other devices and dtypes; the parallel pass's reference).
fn depth_taps_composed(
    x: &Tensor,
    k: usize,
    s: usize,
    p: usize,
    outputs: std::ops::Range<usize>,
) -> Result<Tensor> {
    let (b, c, _, h, w) = x.dims5()?;
    let n = outputs.len();
    let by_depth = x.permute((0, 2, 1, 3, 4))?.contiguous()?;
    let padded = if p > 0 {
        let zeros = Tensor::zeros((b, p, c, h, w), x.dtype(), x.device())?;
        Tensor::cat(&[&zeros, &by_depth, &zeros], 1)?
    } else {
        by_depth
    };
    let index: Vec<u32> = outputs
        .flat_map(|od| (0..k).map(move |kz| (od * s + kz) as u32))
        .collect();
    let index = Tensor::from_vec(index, n * k, x.device())?;
    padded
        .index_select(&index, 1)?
        .reshape((b * n, k * c, h, w))
}

struct DepthTaps {
    k: usize,
    s: usize,
    p: usize,
    /// The first output depth and how many.
    first: usize,
    n: usize,
}

impl candle_core::CustomOp1 for DepthTaps {
    fn name(&self) -> &'static str {
        "stereoflow-depth-taps"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let [x] = f32_inputs("stereoflow-depth-taps", [(storage, layout)])?;
        let (b, c, d, h, w) = layout.shape().dims5()?;
        let (k, s, p, n) = (self.k, self.s, self.p, self.n);
        let plane = h * w;
        // SAFETY: each task writes its whole plane (a copy, or zeros in the depth padding).
        let out = unsafe {
            fastmath::par_written(b * n * k * c * plane, plane, |i, dst| {
                let (bo, j) = (i / (k * c), i % (k * c));
                let (bi, od, kz, ci) = (bo / n, self.first + bo % n, j / c, j % c);
                // Depth od * s + kz of the padded input.
                match (od * s + kz).checked_sub(p).filter(|&z| z < d) {
                    Some(z) => {
                        fastmath::write_slice(dst, &x[((bi * c + ci) * d + z) * plane..][..plane])
                    }
                    None => fastmath::write_fill(dst, 0.0),
                }
            })
        };
        Ok((CpuStorage::F32(out), Shape::from((b * n, k * c, h, w))))
    }
}

/// Replicate padding of x (B, C, H, W) by [top, bottom, left, right], one task per output
/// row; None off the CPU or in another dtype (ops::pad_replicate's composition).
pub fn pad_replicate(x: &Tensor, [top, bottom, left, right]: [usize; 4]) -> Result<Option<Tensor>> {
    let (b, c, h, w) = x.dims4()?;
    if !cpu_f32(x) || b * c * h * w == 0 {
        return Ok(None);
    }
    let op = PadReplicate {
        top,
        bottom,
        left,
        right,
    };
    Ok(Some(x.contiguous()?.apply_op1_no_bwd(&op)?))
}

struct PadReplicate {
    top: usize,
    bottom: usize,
    left: usize,
    right: usize,
}

impl candle_core::CustomOp1 for PadReplicate {
    fn name(&self) -> &'static str {
        "stereoflow-pad-replicate"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let [x] = f32_inputs("stereoflow-pad-replicate", [(storage, layout)])?;
        let (b, c, h, w) = layout.shape().dims4()?;
        let (ho, wo) = (h + self.top + self.bottom, w + self.left + self.right);
        // SAFETY: each task writes its whole row (left padding, the input row, right padding).
        let out = unsafe {
            fastmath::par_written(b * c * ho * wo, wo, |row, dst| {
                let (plane, oy) = (row / ho, row % ho);
                let iy = oy.saturating_sub(self.top).min(h - 1);
                let src = &x[(plane * h + iy) * w..][..w];
                fastmath::write_fill(&mut dst[..self.left], src[0]);
                fastmath::write_slice(&mut dst[self.left..self.left + w], src);
                fastmath::write_fill(&mut dst[self.left + w..], src[w - 1]);
            })
        };
        Ok((CpuStorage::F32(out), Shape::from((b, c, ho, wo))))
    }
}

/// The concatenation volume (B, 2C, D, H, W) of pl, pr (B, C, H, W): [pl(x); pr(x - d)],
/// zero where x < d (both halves), one task per output plane; None off the CPU or in
/// another dtype (ops::concat_volume's composition).
pub fn concat_volume(pl: &Tensor, pr: &Tensor, max_disp: usize) -> Result<Option<Tensor>> {
    let (b, c, h, w) = pl.dims4()?;
    if !cpu_f32(pl) || !cpu_f32(pr) || pr.dims() != pl.dims() || b * c * h * w * max_disp == 0 {
        return Ok(None);
    }
    Ok(Some(pl.contiguous()?.apply_op2_no_bwd(
        &pr.contiguous()?,
        &ConcatVolume { max_disp },
    )?))
}

struct ConcatVolume {
    max_disp: usize,
}

impl candle_core::CustomOp2 for ConcatVolume {
    fn name(&self) -> &'static str {
        "stereoflow-concat-volume"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [pl, pr] = f32_inputs("stereoflow-concat-volume", [(s1, l1), (s2, l2)])?;
        let (b, c, h, w) = l1.shape().dims4()?;
        let dmax = self.max_disp;
        let plane = h * w;
        let out = fastmath::par_filled(b * 2 * c * dmax * plane, plane, |i, dst| {
            let (bc, d) = (i / dmax, i % dmax);
            let (bi, ch) = (bc / (2 * c), bc % (2 * c));
            let (src, half) = if ch < c {
                (&pl[(bi * c + ch) * plane..][..plane], Half::Left)
            } else {
                (&pr[(bi * c + ch - c) * plane..][..plane], Half::Right)
            };
            concat_plane(dst, src, w, d, half);
        });
        Ok((CpuStorage::F32(out), Shape::from((b, 2 * c, dmax, h, w))))
    }
}

/// Which half of a concatenation volume a plane belongs to.
#[derive(Clone, Copy)]
pub(crate) enum Half {
    /// pl(x): the left view's features at the pixel itself.
    Left,
    /// pr(x - d): the right view's features d pixels to the left.
    Right,
}

/// One plane of the concatenation volume [pl(x); pr(x - d)] at disparity d into `dst`
/// (h x w, zeroed): `src` is the feature plane (h x w) of `half`'s view; columns x < d
/// stay zero in both halves.
pub(crate) fn concat_plane(dst: &mut [f32], src: &[f32], w: usize, d: usize, half: Half) {
    if d >= w {
        return;
    }
    let shift = match half {
        Half::Left => d,
        Half::Right => 0,
    };
    for (row, src_row) in dst.chunks_exact_mut(w).zip(src.chunks_exact(w)) {
        row[d..].copy_from_slice(&src_row[shift..shift + w - d]);
    }
}

/// Nearest upsampling by an integer factor (each pixel repeated f x f).
pub fn nearest_up(x: &Tensor, f: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    contiguous(
        &x.reshape((b, c, h, 1, w, 1))?
            .broadcast_as((b, c, h, f, w, f))?,
    )?
    .reshape((b, c, h * f, w * f))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tests::{max_diff, values};
    use candle_core::DType;

    #[test]
    fn contiguous_matches_candle_on_permutes_narrows_and_broadcasts() {
        let dev = candle_core::Device::Cpu;
        let x = Tensor::from_vec(values(2 * 3 * 5 * 7, 11), (2, 3, 5, 7), &dev).unwrap();
        let views = [
            x.permute((0, 2, 3, 1)).unwrap(),
            x.permute((0, 2, 1, 3)).unwrap(),
            x.permute((3, 1, 0, 2)).unwrap(),
            x.narrow(3, 2, 4).unwrap(),
            x.narrow(1, 1, 1)
                .unwrap()
                .narrow(2, 3, 2)
                .unwrap()
                .transpose(2, 3)
                .unwrap(),
            x.narrow(0, 1, 1)
                .unwrap()
                .reshape((3, 5, 1, 7))
                .unwrap()
                .broadcast_as((3, 5, 4, 7))
                .unwrap(),
            x.reshape((2, 3, 5, 7, 1))
                .unwrap()
                .broadcast_as((2, 3, 5, 7, 3))
                .unwrap()
                .permute((0, 1, 2, 4, 3))
                .unwrap(),
            x.flatten_all()
                .unwrap()
                .narrow(0, 5, 100)
                .unwrap()
                .reshape((10, 10))
                .unwrap()
                .t()
                .unwrap(),
        ];
        for (i, v) in views.iter().enumerate() {
            assert!(!v.is_contiguous(), "view {i} should be strided");
            let got = contiguous(v).unwrap();
            assert!(got.is_contiguous());
            assert_eq!(got.dims(), v.dims());
            assert_eq!(max_diff(&got, &v.contiguous().unwrap()), 0.0, "view {i}");
        }
        // Larger than one task, odd row lengths.
        let big = Tensor::from_vec(values(3 * 97 * 211, 5), (3, 97, 211), &dev).unwrap();
        for v in [
            big.transpose(1, 2).unwrap(),
            big.narrow(2, 1, 209).unwrap(),
            big.permute((2, 0, 1)).unwrap(),
        ] {
            assert_eq!(
                max_diff(&contiguous(&v).unwrap(), &v.contiguous().unwrap()),
                0.0
            );
        }
        // Contiguous and empty inputs come back as they are.
        assert_eq!(max_diff(&contiguous(&x).unwrap(), &x), 0.0);
        let empty = Tensor::zeros((2, 0, 3), DType::F32, &dev)
            .unwrap()
            .transpose(0, 2)
            .unwrap();
        assert_eq!(contiguous(&empty).unwrap().dims(), &[3, 0, 2]);
    }

    #[test]
    fn depth_taps_match_the_composition() {
        let dev = candle_core::Device::Cpu;
        for (seed, &((b, c, d, h, w), k, s, p)) in [
            ((1, 2, 5, 3, 4), 3, 1, 1),
            ((2, 3, 6, 2, 5), 3, 2, 1),
            ((1, 1, 3, 1, 1), 3, 1, 0),
            ((1, 4, 4, 3, 3), 1, 1, 0),
            ((2, 2, 7, 4, 2), 3, 2, 2),
            ((1, 2, 1, 2, 2), 3, 1, 1),
        ]
        .iter()
        .enumerate()
        {
            let x = Tensor::from_vec(
                values(b * c * d * h * w, seed as u64 + 21),
                (b, c, d, h, w),
                &dev,
            )
            .unwrap();
            let d_out = conv3d_depth_out(d, k, s, p).unwrap();
            let xt = x
                .transpose(3, 4)
                .unwrap()
                .contiguous()
                .unwrap()
                .transpose(3, 4)
                .unwrap();
            // Every output depth at once, then each single one and a middle run of them.
            let mut ranges: Vec<std::ops::Range<usize>> = std::iter::once(0..d_out)
                .chain((0..d_out).map(|od| od..od + 1))
                .collect();
            if d_out > 2 {
                ranges.push(1..d_out - 1);
            }
            for outputs in ranges {
                let got = depth_taps(&x, k, s, p, outputs.clone()).unwrap();
                let want = depth_taps_composed(&x, k, s, p, outputs.clone()).unwrap();
                let case = (b, c, d, h, w, k, s, p, outputs.clone());
                assert_eq!(got.dims(), want.dims(), "{case:?}");
                assert_eq!(max_diff(&got, &want), 0.0, "{case:?}");
                // A strided input (made contiguous first).
                let strided = depth_taps(&xt, k, s, p, outputs).unwrap();
                assert_eq!(max_diff(&strided, &want), 0.0, "{case:?}");
            }
        }
        let x = Tensor::zeros((1, 1, 1, 2, 2), DType::F32, &dev).unwrap();
        assert!(depth_taps(&x, 3, 1, 0, 0..1).is_err());
        let x = Tensor::zeros((1, 1, 4, 2, 2), DType::F32, &dev).unwrap();
        assert!(depth_taps(&x, 3, 1, 1, 2..5).is_err());
        assert!(depth_taps(&x, 3, 1, 1, 2..2).is_err());
    }
}
