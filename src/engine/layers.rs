//! Parameterised layers: 2D/3D (transposed) convolutions with BatchNorm folded in at load time,
//! and linear layers. 3D convolutions are built from candle's conv2d by folding depth into the
//! batch and summing one conv2d per depth tap (candle has no conv3d).

use candle_core::{Result, Tensor};

use super::weights::Weights;

const BN_EPS: f64 = 1e-5;

/// Per-output-channel (scale, shift) of an inference BatchNorm: y = x * scale + shift.
fn batchnorm_affine(w: &Weights, prefix: &str) -> Result<(Tensor, Tensor)> {
    let gamma = w.get(&format!("{prefix}.weight"))?;
    let beta = w.get(&format!("{prefix}.bias"))?;
    let mean = w.get(&format!("{prefix}.running_mean"))?;
    let var = w.get(&format!("{prefix}.running_var"))?;
    let scale = gamma.div(&(var + BN_EPS)?.sqrt()?)?;
    let shift = beta.sub(&mean.mul(&scale)?)?;
    Ok((scale, shift))
}

/// Folds y = bn(conv(x)) into the conv: the weight is scaled along `out_axis`.
fn fold_bn(
    weight: Tensor,
    bias: Option<Tensor>,
    w: &Weights,
    bn_prefix: &str,
    out_axis: usize,
) -> Result<(Tensor, Tensor)> {
    let (scale, shift) = batchnorm_affine(w, bn_prefix)?;
    let mut shape = vec![1usize; weight.rank()];
    shape[out_axis] = scale.dim(0)?;
    let weight = weight.broadcast_mul(&scale.reshape(shape)?)?;
    let bias = match bias {
        Some(b) => b.mul(&scale)?.add(&shift)?,
        None => shift,
    };
    Ok((weight, bias))
}

fn optional(w: &Weights, name: &str) -> Result<Option<Tensor>> {
    if w.contains(name) {
        Ok(Some(w.get(name)?))
    } else {
        Ok(None)
    }
}

fn add_channel_bias(x: &Tensor, bias: &Option<Tensor>, rank: usize) -> Result<Tensor> {
    match bias {
        Some(b) => {
            let mut shape = vec![1usize; rank];
            shape[1] = b.dim(0)?;
            x.broadcast_add(&b.reshape(shape)?)
        }
        None => Ok(x.clone()),
    }
}

/// Conv2d (out, in, kh, kw) with an optional bias; square stride and padding.
#[derive(Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
    /// The weights in AMX's layout for bf16 mode, made on first use.
    cache: crate::kernels::ConvCache,
}

impl Conv2d {
    /// `prefix.weight` and, if present, `prefix.bias`.
    pub fn load(w: &Weights, prefix: &str, stride: usize, padding: usize) -> Result<Self> {
        let weight = w.get(&format!("{prefix}.weight"))?;
        let bias = optional(w, &format!("{prefix}.bias"))?;
        Ok(Self {
            weight,
            bias,
            stride,
            padding,
            cache: Default::default(),
        })
    }

    /// The conv at `prefix` followed by the BatchNorm at `bn_prefix`, folded into one conv.
    pub fn load_bn(
        w: &Weights,
        prefix: &str,
        bn_prefix: &str,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let weight = w.get(&format!("{prefix}.weight"))?;
        let bias = optional(w, &format!("{prefix}.bias"))?;
        let (weight, bias) = fold_bn(weight, bias, w, bn_prefix, 0)?;
        Ok(Self {
            weight,
            bias: Some(bias),
            stride,
            padding,
            cache: Default::default(),
        })
    }

    pub fn out_channels(&self) -> usize {
        self.weight.dims()[0]
    }

    /// factor * conv(x) as one conv, its weight and bias scaled: no second map of the
    /// output's size, and the same values when the factor is a power of two.
    pub fn scaled(self, factor: f64) -> Result<Self> {
        Ok(Self {
            weight: (self.weight * factor)?,
            bias: self.bias.map(|b| b * factor).transpose()?,
            cache: Default::default(),
            ..self
        })
    }

    /// One conv computing `parts`' outputs, stacked in order along channels: convs that
    /// read the same input become one larger GEMM. All must share stride and padding.
    pub fn stacked(parts: &[Conv2d]) -> Result<Self> {
        let first = parts
            .first()
            .ok_or_else(|| candle_core::Error::Msg("Conv2d::stacked: no convs".into()))?;
        if parts.iter().any(|c| {
            c.stride != first.stride
                || c.padding != first.padding
                || c.weight.dims()[1..] != first.weight.dims()[1..]
        }) {
            candle_core::bail!(
                "Conv2d::stacked: the convs differ in stride, padding or kernel shape"
            );
        }
        let weight = Tensor::cat(
            &parts.iter().map(|c| c.weight.clone()).collect::<Vec<_>>(),
            0,
        )?;
        let bias = match parts.iter().any(|c| c.bias.is_some()) {
            true => {
                let b: Vec<Tensor> = parts
                    .iter()
                    .map(|c| {
                        c.bias.clone().map_or_else(
                            || Tensor::zeros(c.out_channels(), c.weight.dtype(), c.weight.device()),
                            Ok,
                        )
                    })
                    .collect::<Result<_>>()?;
                Some(Tensor::cat(&b, 0)?)
            }
            false => None,
        };
        Ok(Self {
            weight,
            bias,
            stride: first.stride,
            padding: first.padding,
            cache: Default::default(),
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::kernels::conv2d_with(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.padding,
            self.stride,
            false,
            Some(&self.cache),
        )
    }

    /// The weight and bias of a 1x1 stride-1 convolution without padding (a pixel-wise
    /// linear map over the channels); None for any other.
    pub fn pointwise(&self) -> Option<(&Tensor, Option<&Tensor>)> {
        let (kh, kw) = (self.weight.dims().get(2)?, self.weight.dims().get(3)?);
        ((*kh, *kw, self.stride, self.padding) == (1, 1, 1, 0))
            .then_some((&self.weight, self.bias.as_ref()))
    }

    /// relu(conv(x)), the ReLU fused into the convolution's output.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        crate::kernels::conv2d_with(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.padding,
            self.stride,
            true,
            Some(&self.cache),
        )
    }

    /// conv(x), then ReLU when `relu`, written over x when the conv keeps its shape (see
    /// kernels::conv2d_in_place): x must be a map no one else holds.
    pub fn forward_in_place(&self, x: Tensor, relu: bool) -> Result<Tensor> {
        if self.stride != 1 {
            return crate::kernels::conv2d_with(
                &x,
                &self.weight,
                self.bias.as_ref(),
                self.padding,
                self.stride,
                relu,
                Some(&self.cache),
            );
        }
        crate::kernels::conv2d_in_place(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.padding,
            relu,
            Some(&self.cache),
        )
    }
}

/// ConvTranspose2d (in, out, kh, kw) with bias; no output padding.
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
}

impl ConvTranspose2d {
    pub fn load(w: &Weights, prefix: &str, stride: usize, padding: usize) -> Result<Self> {
        Ok(Self {
            weight: w.get(&format!("{prefix}.weight"))?,
            bias: optional(w, &format!("{prefix}.bias"))?,
            stride,
            padding,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::kernels::conv_transpose2d(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.padding,
            self.stride,
        )
    }
}

/// Folds (B, C, D, H, W) into (B*D, C, H, W).
fn fold_depth(x: &Tensor) -> Result<(Tensor, usize, usize)> {
    let (b, c, d, h, w) = x.dims5()?;
    let folded = crate::kernels::movement::contiguous(&x.permute((0, 2, 1, 3, 4))?)?.reshape((
        b * d,
        c,
        h,
        w,
    ))?;
    Ok((folded, b, d))
}

/// A 5-D convolution kernel split into one 2D kernel per depth tap, with its bias (or
/// folded BN) and its cubic stride and padding: what Conv3d and ConvTranspose3d share.
struct DepthTaps {
    taps: Vec<Tensor>,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
}

impl DepthTaps {
    /// `bn`: (BN prefix, the kernel axis holding the output channel: 0 for a conv, 1 for a
    /// transposed conv) to fold a BatchNorm in.
    fn load(
        w: &Weights,
        prefix: &str,
        bn: Option<(&str, usize)>,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let weight = w.get(&format!("{prefix}.weight"))?;
        let bias = optional(w, &format!("{prefix}.bias"))?;
        let (weight, bias) = match bn {
            Some((bn_prefix, axis)) => {
                let (wt, b) = fold_bn(weight, bias, w, bn_prefix, axis)?;
                (wt, Some(b))
            }
            None => (weight, bias),
        };
        let kd = weight.dim(2)?;
        let taps = (0..kd)
            .map(|k| weight.narrow(2, k, 1)?.squeeze(2)?.contiguous())
            .collect::<Result<_>>()?;
        Ok(Self {
            taps,
            bias,
            stride,
            padding,
        })
    }
}

/// Largest depth-stacked input a [`Conv3d`] makes at once: k copies of the input's planes
/// for all output depths were three times stage 1's volume (665 MB at 2964x1988, the start
/// of stage 1's peak); at Motorcycle's size every layer stays one chunk.
const CONV3D_STACK_BYTES: usize = 64 << 20;

/// Conv3d (out, in, kd, kh, kw), cubic stride and padding, optional bias (or folded BN),
/// as one 2D convolution: each output depth reads the kd input slices it needs, stacked
/// along channels, against the kernel reshaped to (out, kd * in, kh, kw). One GEMM with
/// the whole reduction, nothing computed for slices a stride skips, no sums of partial
/// outputs; the stacked input is kd / stride times the input, made [`CONV3D_STACK_BYTES`]
/// at most at a time.
pub struct Conv3d {
    /// (out, kd * in, kh, kw), depth tap major.
    weight: Tensor,
    bias: Option<Tensor>,
    depth: usize,
    stride: usize,
    padding: usize,
    /// The 2D kernel in AMX's layout for bf16 mode, made on first use.
    cache: crate::kernels::ConvCache,
}

impl Conv3d {
    pub fn load(w: &Weights, prefix: &str, stride: usize, padding: usize) -> Result<Self> {
        let weight = w.get(&format!("{prefix}.weight"))?;
        let bias = optional(w, &format!("{prefix}.bias"))?;
        Self::new(weight, bias, stride, padding)
    }

    pub fn load_bn(
        w: &Weights,
        prefix: &str,
        bn_prefix: &str,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let weight = w.get(&format!("{prefix}.weight"))?;
        let bias = optional(w, &format!("{prefix}.bias"))?;
        let (weight, bias) = fold_bn(weight, bias, w, bn_prefix, 0)?;
        Self::new(weight, Some(bias), stride, padding)
    }

    /// From a (out, in, kd, kh, kw) kernel.
    pub fn new(
        weight: Tensor,
        bias: Option<Tensor>,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let (o, c, kd, kh, kw) = weight.dims5()?;
        let weight = weight
            .permute((0, 2, 1, 3, 4))?
            .contiguous()?
            .reshape((o, kd * c, kh, kw))?;
        Ok(Self {
            weight,
            bias,
            depth: kd,
            stride,
            padding,
            cache: Default::default(),
        })
    }

    /// x (B, C, D, H, W) -> (B, O, D', H', W').
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_in_chunks(x, CONV3D_STACK_BYTES)
    }

    /// [`Conv3d::forward`] with the depth-stacked input at most `stack_bytes` at a time (at
    /// least one output depth).
    fn forward_in_chunks(&self, x: &Tensor, stack_bytes: usize) -> Result<Tensor> {
        let (b, c, d, h, w) = x.dims5()?;
        let (s, p, k) = (self.stride, self.padding, self.depth);
        let d_out = crate::kernels::movement::conv3d_depth_out(d, k, s, p)?;
        let per_output = b * k * c * h * w * x.dtype().size_in_bytes();
        let n = (stack_bytes / per_output.max(1)).clamp(1, d_out);
        let mut parts = Vec::with_capacity(d_out.div_ceil(n));
        for first in (0..d_out).step_by(n) {
            let outputs = first..(first + n).min(d_out);
            let len = outputs.len();
            // (B * len, k * C, H, W), then one conv2d over its planes.
            let stacked = crate::kernels::movement::depth_taps(x, k, s, p, outputs)?;
            let y = crate::kernels::conv2d_with(
                &stacked,
                &self.weight,
                self.bias.as_ref(),
                p,
                s,
                false,
                Some(&self.cache),
            )?;
            let (_, o, ho, wo) = y.dims4()?;
            parts.push(y.reshape((b, len, o, ho, wo))?);
        }
        // (cat of a single part is that part, not a copy)
        let y = Tensor::cat(&parts, 1)?;
        crate::kernels::movement::contiguous(&y.permute((0, 2, 1, 3, 4))?)
    }
}

/// ConvTranspose3d (in, out, kd, kh, kw), cubic stride and padding, optional folded BN.
pub struct ConvTranspose3d(DepthTaps);

impl ConvTranspose3d {
    pub fn load(w: &Weights, prefix: &str, stride: usize, padding: usize) -> Result<Self> {
        Ok(Self(DepthTaps::load(w, prefix, None, stride, padding)?))
    }

    pub fn load_bn(
        w: &Weights,
        prefix: &str,
        bn_prefix: &str,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        // Transposed-conv weights hold the output channel on axis 1.
        Ok(Self(DepthTaps::load(
            w,
            prefix,
            Some((bn_prefix, 1)),
            stride,
            padding,
        )?))
    }

    /// x (B, C, D, H, W) -> (B, O, (D-1)*s - 2p + k, ...).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let DepthTaps {
            taps,
            bias,
            stride,
            padding,
        } = &self.0;
        let (folded, b, d) = fold_depth(x)?;
        let (s, p, k) = (*stride, *padding, taps.len());
        let d_out = (d - 1) * s + k - 2 * p;
        let mut per_depth: Vec<Option<Tensor>> = vec![None; d_out];
        for (kz, kernel) in taps.iter().enumerate() {
            let y = crate::kernels::conv_transpose2d(&folded, kernel, None, p, s)?;
            let (_, o, ho, wo) = y.dims4()?;
            let y = y.reshape((b, d, o, ho, wo))?;
            // Input depth id scatters into output depth id*s + kz - p.
            for id in 0..d {
                let od = (id * s + kz) as isize - p as isize;
                if od < 0 || od as usize >= d_out {
                    continue;
                }
                let slice = y.narrow(1, id, 1)?;
                let slot = &mut per_depth[od as usize];
                *slot = Some(match slot.take() {
                    Some(a) => (a + slice)?,
                    None => slice,
                });
            }
        }
        let slices = per_depth
            .into_iter()
            .map(|t| {
                t.ok_or_else(|| {
                    candle_core::Error::Msg("conv_transpose3d: empty output depth".into())
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let out = crate::kernels::movement::contiguous(
            &Tensor::cat(&slices, 1)?.permute((0, 2, 1, 3, 4))?,
        )?;
        add_channel_bias(&out, bias, 5)
    }
}

/// Linear (out, in) with an optional bias, applied on the last axis.
#[derive(Clone)]
pub struct Linear {
    weight_t: Tensor,
    bias: Option<Tensor>,
    /// weight_t packed for the bf16 kernel, on its first use.
    packed: crate::kernels::PackedWeights,
}

impl Linear {
    pub fn load(w: &Weights, prefix: &str) -> Result<Self> {
        Ok(Self {
            // Transposed once, in parallel (candle's copy runs on one thread: an eighth of
            // stereoflow-s's load).
            weight_t: crate::kernels::movement::contiguous(
                &w.get(&format!("{prefix}.weight"))?.t()?,
            )?,
            bias: optional(w, &format!("{prefix}.bias"))?,
            packed: Default::default(),
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::kernels::linear(x, &self.weight_t, self.bias.as_ref(), &self.packed)
    }
}

/// LayerNorm over the last axis, with optional affine (weight, bias).
pub struct LayerNorm {
    affine: Option<(Tensor, Tensor)>,
    eps: f64,
}

impl LayerNorm {
    pub fn plain(eps: f64) -> Self {
        Self { affine: None, eps }
    }

    pub fn load(w: &Weights, prefix: &str, eps: f64) -> Result<Self> {
        let weight = w.get(&format!("{prefix}.weight"))?;
        let bias = w.get(&format!("{prefix}.bias"))?;
        Ok(Self {
            affine: Some((weight, bias)),
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::kernels::fused::layer_norm(x, self.affine.as_ref().map(|(w, b)| (w, b)), self.eps)
    }
}

/// RMSNorm over the last axis: x / sqrt(mean(x^2) + eps) * weight.
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn load(w: &Weights, prefix: &str, eps: f64) -> Result<Self> {
        Ok(Self {
            weight: w.get(&format!("{prefix}.weight"))?,
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::kernels::fused::rms_norm(x, &self.weight, self.eps)
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn eps(&self) -> f64 {
        self.eps
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::values;
    use candle_core::Device;

    /// Conv3d by its definition: six nested loops, zero padding, cubic stride.
    #[allow(clippy::too_many_arguments)]
    fn naive_conv3d(
        x: &[f32],
        (b, c, d, h, w): (usize, usize, usize, usize, usize),
        k: &[f32],
        (o, kd, kh, kw): (usize, usize, usize, usize),
        bias: &[f32],
        s: usize,
        p: usize,
    ) -> (Vec<f32>, [usize; 3]) {
        let out = |n: usize, kk: usize| (n + 2 * p - kk) / s + 1;
        let (dd, hh, ww) = (out(d, kd), out(h, kh), out(w, kw));
        let mut y = vec![0f32; b * o * dd * hh * ww];
        for bi in 0..b {
            for oi in 0..o {
                for (zo, yo, xo) in (0..dd)
                    .flat_map(|z| (0..hh).flat_map(move |yy| (0..ww).map(move |xx| (z, yy, xx))))
                {
                    let mut acc = bias[oi] as f64;
                    for ci in 0..c {
                        for (dz, dy, dx) in (0..kd).flat_map(|a| {
                            (0..kh).flat_map(move |bb| (0..kw).map(move |cc| (a, bb, cc)))
                        }) {
                            let (zi, yi, xi) = (
                                (zo * s + dz) as isize - p as isize,
                                (yo * s + dy) as isize - p as isize,
                                (xo * s + dx) as isize - p as isize,
                            );
                            if zi < 0
                                || yi < 0
                                || xi < 0
                                || zi as usize >= d
                                || yi as usize >= h
                                || xi as usize >= w
                            {
                                continue;
                            }
                            let xv = x[(((bi * c + ci) * d + zi as usize) * h + yi as usize) * w
                                + xi as usize];
                            let kv = k[(((oi * c + ci) * kd + dz) * kh + dy) * kw + dx];
                            acc += (xv * kv) as f64;
                        }
                    }
                    y[(((bi * o + oi) * dd + zo) * hh + yo) * ww + xo] = acc as f32;
                }
            }
        }
        (y, [dd, hh, ww])
    }

    #[test]
    fn conv3d_matches_its_definition_over_random_shapes() {
        let dev = Device::Cpu;
        // (b, c, d, h, w, o, k, stride, padding): the hourglass' k3 s1 p1 and k3 s2 p1,
        // a kernel without padding, odd sizes, one input channel, depth 1.
        let cases = [
            (1, 8, 12, 9, 14, 16, 3, 1, 1),
            (2, 5, 7, 6, 11, 4, 3, 2, 1),
            (1, 3, 5, 5, 5, 2, 3, 1, 0),
            (1, 1, 4, 3, 7, 3, 1, 1, 0),
            (1, 4, 1, 6, 5, 6, 3, 1, 1),
        ];
        for (seed, &(b, c, d, h, w, o, k, s, p)) in cases.iter().enumerate() {
            let x = values(b * c * d * h * w, seed as u64 + 1);
            let kern = values(o * c * k * k * k, seed as u64 + 100);
            let bias = values(o, seed as u64 + 200);
            let (want, [dd, hh, ww]) =
                naive_conv3d(&x, (b, c, d, h, w), &kern, (o, k, k, k), &bias, s, p);
            let conv = Conv3d::new(
                Tensor::from_vec(kern, (o, c, k, k, k), &dev).unwrap(),
                Some(Tensor::from_vec(bias, o, &dev).unwrap()),
                s,
                p,
            )
            .unwrap();
            // A non-contiguous input: the transpose of a (B, C, D, W, H) tensor.
            let xt = Tensor::from_vec(x, (b, c, d, h, w), &dev)
                .unwrap()
                .transpose(3, 4)
                .unwrap()
                .contiguous()
                .unwrap()
                .transpose(3, 4)
                .unwrap();
            let got = conv.forward(&xt).unwrap();
            assert_eq!(got.dims(), [b, o, dd, hh, ww]);
            let got = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let worst = got
                .iter()
                .zip(&want)
                .map(|(g, w)| (g - w).abs())
                .fold(0f32, f32::max);
            assert!(worst <= 1e-4, "case {:?}: max error {worst}", cases[seed]);
            // The same layer over chunks of output depths (one, two, three at a time) gives
            // the one-call result exactly.
            let whole = conv.forward_in_chunks(&xt, usize::MAX).unwrap();
            let one_depth = b * k * c * h * w * 4;
            for n in 1..=3 {
                let chunked = conv.forward_in_chunks(&xt, n * one_depth).unwrap();
                assert_eq!(
                    crate::kernels::testing::max_diff(&chunked, &whole),
                    0.0,
                    "case {:?}, {n} output depths per chunk",
                    cases[seed]
                );
            }
        }
    }
}
