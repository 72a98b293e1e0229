//! The engine's own CPU kernels, as candle CustomOps. Each has one entry
//! point that picks the kernel on the CPU for f32 and falls back to candle's
//! op elsewhere (CUDA, other dtypes), so call sites never choose.
//!
//! conv2d: candle 0.11 builds a column buffer per 512-pixel tile with a
//! scalar gather (about 45% of the engine's cycles, candle-notes.md). Here a
//! convolution is one GEMM per kernel tap over shifted views of the padded
//! input, accumulated in place, with no column buffer:
//! - the input is copied once into s x s zero-padded phase planes (s the
//!   stride; for s = 1 that is just the padded input), so that tap (ky, kx)
//!   reads plane (ky % s, kx % s) at a fixed offset;
//! - output pixel (oy, ox) is computed at column oy * Wq + ox of a "wide" map
//!   whose rows have the plane's width Wq, so each tap's input is a plain
//!   (Cin x Hout*Wq) matrix with unit column stride inside the plane: the
//!   GEMM reads it in place;
//! - dst (Cout x Hout*Wq) starts as the bias and each tap adds W[:, :, ky, kx] x
//!   that matrix; the Wq - Wout extra columns per row are dropped at the end.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};

/// conv2d of x (N, Cin, H, W) with w (Cout, Cin, kh, kw), square padding and
/// stride, dilation 1, one group; `bias` (Cout) is added.
pub fn conv2d(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, padding: usize, stride: usize) -> Result<Tensor> {
    let fast = x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32 && stride > 0;
    if !fast {
        let y = x.conv2d(w, padding, stride, 1, 1)?;
        return match bias {
            Some(b) => y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?),
            None => Ok(y),
        };
    }
    let cout = w.dim(0)?;
    // The bias rides along as the last row of the weight tensor's storage: one op, two inputs.
    let bias = match bias {
        Some(b) => b.to_dtype(DType::F32)?.reshape(cout)?,
        None => Tensor::zeros(cout, DType::F32, w.device())?,
    };
    let packed = Tensor::cat(&[w.flatten_all()?, bias], 0)?;
    x.contiguous()?.apply_op2_no_bwd(&packed, &TapGemmConv { padding, stride, weight_shape: w.dims4()? })
}

struct TapGemmConv {
    padding: usize,
    stride: usize,
    /// (Cout, Cin, kh, kw) of the weights packed (with the bias after them) in the second input.
    weight_shape: (usize, usize, usize, usize),
}

impl CustomOp2 for TapGemmConv {
    fn name(&self) -> &'static str {
        "stereoflow-conv2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), CpuStorage::F32(wb)) = (s1, s2) else {
            candle_core::bail!("stereoflow-conv2d: f32 only");
        };
        let (Some((x0, x1)), Some((w0, w1))) = (l1.contiguous_offsets(), l2.contiguous_offsets()) else {
            candle_core::bail!("stereoflow-conv2d: inputs must be contiguous");
        };
        let (x, wb) = (&x[x0..x1], &wb[w0..w1]);
        let (n, cin, h, wd) = l1.shape().dims4()?;
        let (cout, cin_w, kh, kw) = self.weight_shape;
        if cin_w != cin || wb.len() != cout * cin * kh * kw + cout {
            candle_core::bail!("stereoflow-conv2d: weights {:?} do not fit {cin} input channels", self.weight_shape);
        }
        let (s, p) = (self.stride, self.padding);
        let (hp, wp) = (h + 2 * p, wd + 2 * p);
        if hp < kh || wp < kw {
            candle_core::bail!("stereoflow-conv2d: kernel {kh}x{kw} larger than the padded input {hp}x{wp}");
        }
        let (hout, wout) = ((hp - kh) / s + 1, (wp - kw) / s + 1);
        // Phase planes: one extra row keeps every tap's shifted view inside its plane.
        let (hq, wq) = (hp.div_ceil(s) + 1, wp.div_ceil(s));
        let plane = hq * wq;
        let (weights, bias) = wb.split_at(cout * cin * kh * kw);
        let wide = hout * wq;
        let mut out = vec![0f32; n * cout * hout * wout];
        let mut planes = vec![0f32; s * s * cin * plane];
        let mut dst = vec![0f32; cout * wide];
        let threads = rayon::current_num_threads();
        for b in 0..n {
            let xb = &x[b * cin * h * wd..(b + 1) * cin * h * wd];
            fill_planes(&mut planes, xb, cin, h, wd, p, s, hq, wq);
            for (o, row) in dst.chunks_exact_mut(wide).enumerate() {
                row.fill(bias[o]);
            }
            for ky in 0..kh {
                for kx in 0..kw {
                    let phase = (ky % s) * s + kx % s;
                    let offset = phase * cin * plane + (ky / s) * wq + kx / s;
                    let work = cout * wide * cin;
                    let par = if work > 1 << 18 && threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
                    // SAFETY: dst is cout x wide (row stride wide); lhs reads weights[o, c, ky, kx]
                    // for o < cout, c < cin; rhs reads planes[offset + c * plane + q] for q < wide,
                    // which stays inside the phase's planes (see the extra row above).
                    unsafe {
                        gemm::gemm(
                            cout,
                            wide,
                            cin,
                            dst.as_mut_ptr(),
                            1,
                            wide as isize,
                            true,
                            weights.as_ptr().add(ky * kw + kx),
                            (kh * kw) as isize,
                            (cin * kh * kw) as isize,
                            planes.as_ptr().add(offset),
                            1,
                            plane as isize,
                            1.0,
                            1.0,
                            false,
                            false,
                            false,
                            par,
                        );
                    }
                }
            }
            let ob = &mut out[b * cout * hout * wout..(b + 1) * cout * hout * wout];
            for (o, orow) in ob.chunks_exact_mut(hout * wout).enumerate() {
                for y in 0..hout {
                    let src = &dst[o * wide + y * wq..o * wide + y * wq + wout];
                    orow[y * wout..(y + 1) * wout].copy_from_slice(src);
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((n, cout, hout, wout))))
    }
}

/// Copies one image (cin, h, w) into the s x s zero-padded phase planes
/// (each cin x hq x wq): padded pixel (y, x) goes to plane (y % s, x % s) at (y / s, x / s).
#[allow(clippy::too_many_arguments)]
fn fill_planes(planes: &mut [f32], x: &[f32], cin: usize, h: usize, w: usize, p: usize, s: usize, hq: usize, wq: usize) {
    planes.fill(0.0);
    let plane = hq * wq;
    for c in 0..cin {
        for iy in 0..h {
            let y = iy + p;
            let row = &x[(c * h + iy) * w..(c * h + iy + 1) * w];
            for px in 0..s {
                let base = ((y % s) * s + px) * cin * plane + c * plane + (y / s) * wq;
                // Input columns ix with (ix + p) % s == px land at (ix + p) / s.
                let first = (px + s - p % s) % s;
                let mut ix = first;
                while ix < w {
                    planes[base + (ix + p) / s] = row[ix];
                    ix += s;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// A small deterministic pseudo-random generator (no dependency needed).
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((state >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn matches_candle_conv2d_over_random_shapes() {
        let dev = Device::Cpu;
        let mut seed = 1;
        // (n, cin, cout, h, w, kh, kw, padding, stride): the model's shapes and odd ones.
        let cases = [
            (1, 3, 8, 17, 23, 7, 7, 3, 2),
            (2, 5, 4, 9, 11, 3, 3, 1, 1),
            (1, 8, 16, 13, 6, 3, 3, 1, 2),
            (1, 4, 6, 7, 9, 1, 1, 0, 1),
            (1, 6, 3, 10, 12, 1, 5, 2, 1),
            (1, 6, 3, 12, 10, 5, 1, 2, 1),
            (3, 2, 2, 5, 5, 3, 3, 0, 1),
            (1, 7, 5, 8, 8, 4, 4, 1, 2),
            (1, 3, 2, 9, 14, 3, 3, 2, 3),
            (1, 130, 70, 20, 30, 3, 3, 1, 1),
        ];
        for &(n, cin, cout, h, w, kh, kw, p, s) in &cases {
            seed += 1;
            let x = Tensor::from_vec(values(n * cin * h * w, seed), (n, cin, h, w), &dev).unwrap();
            let wt = Tensor::from_vec(values(cout * cin * kh * kw, seed + 100), (cout, cin, kh, kw), &dev).unwrap();
            let b = Tensor::from_vec(values(cout, seed + 200), cout, &dev).unwrap();
            let want = x.conv2d(&wt, p, s, 1, 1).unwrap().broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap()).unwrap();
            // A non-contiguous input too (a transposed view made square-compatible).
            let xt = x.transpose(2, 3).unwrap().contiguous().unwrap().transpose(2, 3).unwrap();
            for input in [&x, &xt] {
                let got = conv2d(input, &wt, Some(&b), p, s).unwrap();
                assert_eq!(got.dims(), want.dims(), "case {:?}", (n, cin, cout, h, w, kh, kw, p, s));
                let diff = (got - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
                let scale = want.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
                assert!(diff <= 1e-5 * scale.max(1.0), "case {:?}: max diff {diff}", (n, cin, cout, h, w, kh, kw, p, s));
            }
            let no_bias = conv2d(&x, &wt, None, p, s).unwrap();
            let want_nb = x.conv2d(&wt, p, s, 1, 1).unwrap();
            let diff = (no_bias - want_nb).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(diff <= 1e-4, "no-bias case: {diff}");
        }
    }
}
