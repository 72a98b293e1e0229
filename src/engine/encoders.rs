//! Context encoder `cnet` (BatchNorm, folded into the convs) and matching encoder `fnet`
//! (InstanceNorm without affine). DEFOM-Stereo layout and names.

use candle_core::{Result, Tensor};

use super::config::{Config, NormKind};
use super::layers::Conv2d;
use super::weights::Weights;
use crate::kernels::fused::{
    add_conv1x1_relu_in_place, add_relu_in_place, instance_norm_act_in_place,
};

const INSTANCE_EPS: f64 = 1e-5;

/// The images' normalisation, (x - mean) / std per channel ((1, 3, 1, 1) each). Each trunk
/// applies it just before its stem, so that a view's normalised copy lives only as long as
/// the stem reads it (at 2964x2000 a view is 74 MB).
pub struct ImageNorm {
    pub mean: Tensor,
    pub std: Tensor,
}

impl ImageNorm {
    /// x: a padded image (B, 3, H, W), 0..255.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        x.broadcast_sub(&self.mean)?.broadcast_div(&self.std)
    }
}

/// A conv followed by the encoder's norm: BatchNorm is folded into the conv at load time,
/// InstanceNorm is applied after it.
pub struct NormConv {
    conv: Conv2d,
    instance: bool,
}

impl NormConv {
    pub fn load(
        w: &Weights,
        conv: &str,
        norm: &str,
        kind: NormKind,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let conv = match kind {
            NormKind::Batch => Conv2d::load_bn(w, conv, norm, stride, padding)?,
            _ => Conv2d::load(w, conv, stride, padding)?,
        };
        Ok(Self {
            conv,
            instance: kind == NormKind::Instance,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv.forward(x)?;
        if self.instance {
            // The conv's output is ours alone: normalised where it lies.
            instance_norm_act_in_place(y, INSTANCE_EPS, false)
        } else {
            Ok(y)
        }
    }

    /// relu(forward(x)), the ReLU fused into the last op.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        if self.instance {
            instance_norm_act_in_place(self.conv.forward(x)?, INSTANCE_EPS, true)
        } else {
            self.conv.forward_relu(x)
        }
    }

    /// relu(y + forward(x)) written over y (a residual block's other branch, held by no one
    /// else); a 1x1 stride-1 conv never makes its map (kernels::fused::add_conv1x1_relu_in_place).
    fn add_relu_in_place(&self, y: Tensor, x: &Tensor) -> Result<Tensor> {
        match self.conv.pointwise() {
            Some((w, b)) => {
                add_conv1x1_relu_in_place(y, x, w, b, self.instance.then_some(INSTANCE_EPS))
            }
            None => add_relu_in_place(y, &self.forward(x)?),
        }
    }

    /// forward_relu written over x where the conv keeps its shape: x must be a map no one
    /// else holds.
    fn forward_relu_in_place(&self, x: Tensor) -> Result<Tensor> {
        if self.instance {
            instance_norm_act_in_place(self.conv.forward_in_place(x, false)?, INSTANCE_EPS, true)
        } else {
            self.conv.forward_in_place(x, true)
        }
    }
}

/// relu(x' + relu(n2(c2(relu(n1(c1(x))))))), x' = n(conv1x1 stride s)(x) when the shape changes.
pub struct ResidualBlock {
    conv1: NormConv,
    conv2: NormConv,
    downsample: Option<NormConv>,
}

impl ResidualBlock {
    pub fn load(w: &Weights, p: &str, kind: NormKind, stride: usize) -> Result<Self> {
        let conv1 = NormConv::load(
            w,
            &format!("{p}.conv1"),
            &format!("{p}.norm1"),
            kind,
            stride,
            1,
        )?;
        let conv2 = NormConv::load(w, &format!("{p}.conv2"), &format!("{p}.norm2"), kind, 1, 1)?;
        let downsample = if w.contains(&format!("{p}.downsample.0.weight")) {
            Some(NormConv::load(
                w,
                &format!("{p}.downsample.0"),
                &format!("{p}.downsample.1"),
                kind,
                stride,
                0,
            )?)
        } else {
            None
        };
        Ok(Self {
            conv1,
            conv2,
            downsample,
        })
    }

    /// At full resolution these maps are the engine's largest: conv2 is written over conv1's
    /// output and the sum over conv2's, so a block holds its input and one map.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self
            .conv2
            .forward_relu_in_place(self.conv1.forward_relu(x)?)?;
        match &self.downsample {
            Some(d) => d.add_relu_in_place(y, x),
            None => add_relu_in_place(y, x),
        }
    }
}

/// relu(norm1(conv3x3(x))): DEFOM's DPT injection block (and stage 1's match_conv).
pub struct ConvBlock {
    conv: NormConv,
}

impl ConvBlock {
    pub fn load(w: &Weights, p: &str, kind: NormKind, stride: usize) -> Result<Self> {
        Ok(Self {
            conv: NormConv::load(
                w,
                &format!("{p}.conv"),
                &format!("{p}.norm1"),
                kind,
                stride,
                1,
            )?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward_relu(x)
    }
}

/// Two residual blocks, the first with the stride.
struct Layer {
    blocks: [ResidualBlock; 2],
}

impl Layer {
    fn load(w: &Weights, p: &str, kind: NormKind, stride: usize) -> Result<Self> {
        Ok(Self {
            blocks: [
                ResidualBlock::load(w, &format!("{p}.0"), kind, stride)?,
                ResidualBlock::load(w, &format!("{p}.1"), kind, 1)?,
            ],
        })
    }

    /// Takes the input by value so that it is freed once the first block has read it.
    fn forward(&self, x: Tensor) -> Result<Tensor> {
        let y = self.blocks[0].forward(&x)?;
        drop(x);
        self.blocks[1].forward(&y)
    }
}

/// 7x7 stride-1 stem, layer1 (1/1), layer2 (1/2), layer3 (1/4).
struct Trunk {
    stem: NormConv,
    layers: [Layer; 3],
}

impl Trunk {
    fn load(w: &Weights, p: &str, kind: NormKind) -> Result<Self> {
        Ok(Self {
            stem: NormConv::load(w, &format!("{p}.conv1"), &format!("{p}.norm1"), kind, 1, 3)?,
            layers: [
                Layer::load(w, &format!("{p}.layer1"), kind, 1)?,
                Layer::load(w, &format!("{p}.layer2"), kind, 2)?,
                Layer::load(w, &format!("{p}.layer3"), kind, 2)?,
            ],
        })
    }

    /// x: a padded image, 0..255, normalised here by `norm`.
    fn forward(&self, x: &Tensor, norm: &ImageNorm) -> Result<Tensor> {
        let mut x = self.stem.forward_relu(&norm.apply(x)?)?;
        for layer in &self.layers {
            x = layer.forward(x)?;
        }
        Ok(x)
    }
}

/// A cnet head: ResidualBlock then Conv3x3 (levels 1/4, 1/8), or only the conv (1/16).
struct Head {
    block: Option<ResidualBlock>,
    conv: Conv2d,
}

impl Head {
    fn load(w: &Weights, p: &str, kind: NormKind, with_block: bool) -> Result<Self> {
        if with_block {
            Ok(Self {
                block: Some(ResidualBlock::load(w, &format!("{p}.0"), kind, 1)?),
                conv: Conv2d::load(w, &format!("{p}.1"), 1, 1)?,
            })
        } else {
            Ok(Self {
                block: None,
                conv: Conv2d::load(w, p, 1, 1)?,
            })
        }
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.block {
            Some(b) => self.conv.forward(&b.forward(x)?),
            None => self.conv.forward(x),
        }
    }
}

/// cnet outputs per level (1/4, 1/8, 1/16).
pub struct ContextFeatures {
    /// Initial GRU hidden states, tanh of head 0.
    pub net: Vec<Tensor>,
    /// GRU context, relu of head 1.
    pub inp: Vec<Tensor>,
    /// Level features after the DPT injection (if any).
    pub feat: Vec<Tensor>,
}

/// The DPT maps cnet and fnet read when the config has a depth model.
pub struct DepthFeatures {
    pub l1: Tensor,
    pub l2: Tensor,
    pub l3: Tensor,
    pub l4: Tensor,
    /// Finest fused map for the pair (left first), (2B, F, H/4, W/4).
    pub path1: Tensor,
}

/// Context encoder (DEFOM `MultiBasicEncoder`).
pub struct ContextEncoder {
    trunk: Trunk,
    layer4: Layer,
    layer5: Layer,
    /// conv08, conv16, conv32 DPT injections.
    inject: Option<[ConvBlock; 3]>,
    /// [hidden, context] heads for each level.
    heads: [[Head; 2]; 3],
}

impl ContextEncoder {
    pub fn load(w: &Weights, cfg: &Config) -> Result<Self> {
        let kind = cfg.encoder.cnet_norm;
        let inject = if cfg.depth_model.is_some() {
            Some([
                ConvBlock::load(w, "cnet.conv08", kind, 1)?,
                ConvBlock::load(w, "cnet.conv16", kind, 1)?,
                ConvBlock::load(w, "cnet.conv32", kind, 1)?,
            ])
        } else {
            None
        };
        let head = |level: &str, j: usize, with_block: bool| {
            Head::load(w, &format!("cnet.{level}.{j}"), kind, with_block)
        };
        Ok(Self {
            trunk: Trunk::load(w, "cnet", kind)?,
            layer4: Layer::load(w, "cnet.layer4", kind, 2)?,
            layer5: Layer::load(w, "cnet.layer5", kind, 2)?,
            inject,
            heads: [
                [head("outputs08", 0, true)?, head("outputs08", 1, true)?],
                [head("outputs16", 0, true)?, head("outputs16", 1, true)?],
                [head("outputs32", 0, false)?, head("outputs32", 1, false)?],
            ],
        })
    }

    /// x: the padded left image (B, 3, H, W), 0..255.
    pub fn forward(
        &self,
        x: &Tensor,
        norm: &ImageNorm,
        depth: Option<&DepthFeatures>,
    ) -> Result<ContextFeatures> {
        let x = self.trunk.forward(x, norm)?;
        // Level 1/8 is computed from the trunk output before the injection (as in DEFOM).
        let y = self.layer4.forward(x.clone())?;
        let z = self.layer5.forward(y.clone())?;
        let feat = match (&self.inject, depth) {
            (Some(inj), Some(d)) => {
                vec![
                    (x + inj[0].forward(&d.l1)?)?,
                    (y + inj[1].forward(&d.l2)?)?,
                    (z + inj[2].forward(&d.l3)?)?,
                ]
            }
            (None, _) => vec![x, y, z],
            (Some(_), None) => {
                candle_core::bail!("cnet: the config has a depth model but no DPT maps were given")
            }
        };
        let mut net = Vec::new();
        let mut inp = Vec::new();
        for (f, heads) in feat.iter().zip(&self.heads) {
            net.push(crate::kernels::fused::activation(
                &heads[0].forward(f)?,
                crate::kernels::fused::Activation::Tanh,
            )?);
            inp.push(heads[1].forward(f)?.relu()?);
        }
        Ok(ContextFeatures { net, inp, feat })
    }
}

/// Matching encoder (DEFOM `BasicEncoder`) on the pair.
pub struct MatchingEncoder {
    trunk: Trunk,
    inject: Option<ConvBlock>,
    out: Conv2d,
}

impl MatchingEncoder {
    pub fn load(w: &Weights, cfg: &Config) -> Result<Self> {
        let kind = cfg.encoder.fnet_norm;
        let inject = match cfg.depth_model {
            Some(_) => Some(ConvBlock::load(w, "fnet.convd", kind, 1)?),
            None => None,
        };
        Ok(Self {
            trunk: Trunk::load(w, "fnet", kind)?,
            inject,
            out: Conv2d::load(w, "fnet.conv2", 1, 0)?,
        })
    }

    /// Returns (fmap_l, fmap_r) at 1/4 of the padded images (0..255).
    pub fn forward(
        &self,
        left: &Tensor,
        right: &Tensor,
        norm: &ImageNorm,
        path1: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor)> {
        let b = left.dim(0)?;
        // One view at a time through the trunk: its full-resolution maps are the engine's
        // largest, and per-image norms make this the same as running the pair as a batch.
        let x = Tensor::cat(
            &[
                self.trunk.forward(left, norm)?,
                self.trunk.forward(right, norm)?,
            ],
            0,
        )?;
        let x = match (&self.inject, path1) {
            (Some(inj), Some(p)) => (x + inj.forward(p)?)?,
            (None, _) => x,
            (Some(_), None) => {
                candle_core::bail!("fnet: the config has a depth model but no path1 was given")
            }
        };
        let x = self.out.forward(&x)?;
        Ok((x.narrow(0, 0, b)?, x.narrow(0, b, b)?))
    }
}
