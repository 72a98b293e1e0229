//! DPT feature stack (DEFOM's `depth_feat`, Depth-Anything-V2 layout) and the front end that
//! runs the ViT on the resized pair.

use candle_core::{Result, Tensor};

use super::config::DepthModelConfig;
use super::encoders::DepthFeatures;
use super::layers::{Conv2d, ConvTranspose2d};
use super::ops::resize_bilinear;
use super::taps::Taps;
use super::vit::DinoVit;
use super::weights::Weights;

/// RCU(x) = conv2(relu(conv1(relu(x)))) + x.
struct ResidualConvUnit {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl ResidualConvUnit {
    fn load(w: &Weights, p: &str) -> Result<Self> {
        Ok(Self {
            conv1: Conv2d::load(w, &format!("{p}.conv1"), 1, 1)?,
            conv2: Conv2d::load(w, &format!("{p}.conv2"), 1, 1)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv2.forward(&self.conv1.forward_relu(&x.relu()?)?)? + x
    }
}

/// out_conv(resize(rcu2(x0 + rcu1(x1)))); refinenet4 has no skip input and no rcu1.
struct FusionBlock {
    rcu1: Option<ResidualConvUnit>,
    rcu2: ResidualConvUnit,
    out_conv: Conv2d,
}

impl FusionBlock {
    fn load(w: &Weights, p: &str, has_skip: bool) -> Result<Self> {
        Ok(Self {
            rcu1: if has_skip {
                Some(ResidualConvUnit::load(w, &format!("{p}.resConfUnit1"))?)
            } else {
                None
            },
            rcu2: ResidualConvUnit::load(w, &format!("{p}.resConfUnit2"))?,
            out_conv: Conv2d::load(w, &format!("{p}.out_conv"), 1, 0)?,
        })
    }

    fn forward(&self, x0: &Tensor, x1: Option<&Tensor>, size: (usize, usize)) -> Result<Tensor> {
        let mut out = x0.clone();
        if let (Some(rcu1), Some(x1)) = (&self.rcu1, x1) {
            out = (out + rcu1.forward(x1)?)?;
        }
        let out = resize_bilinear(&self.rcu2.forward(&out)?, size.0, size.1)?;
        self.out_conv.forward(&out)
    }
}

/// resize_layers: transposed conv k4 s4, transposed conv k2 s2, identity, conv k3 s2 p1.
enum Resize {
    Up(ConvTranspose2d),
    Identity,
    Down(Conv2d),
}

impl Resize {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Up(c) => c.forward(x),
            Self::Identity => Ok(x.clone()),
            Self::Down(c) => c.forward(x),
        }
    }
}

pub struct DptFeat {
    projects: Vec<Conv2d>,
    resize: Vec<Resize>,
    layer_rn: Vec<Conv2d>,
    /// refinenet1..4.
    refine: Vec<FusionBlock>,
}

impl DptFeat {
    pub fn load(w: &Weights, p: &str) -> Result<Self> {
        let projects = (0..4)
            .map(|i| Conv2d::load(w, &format!("{p}.projects.{i}"), 1, 0))
            .collect::<Result<_>>()?;
        let resize = vec![
            Resize::Up(ConvTranspose2d::load(
                w,
                &format!("{p}.resize_layers.0"),
                4,
                0,
            )?),
            Resize::Up(ConvTranspose2d::load(
                w,
                &format!("{p}.resize_layers.1"),
                2,
                0,
            )?),
            Resize::Identity,
            Resize::Down(Conv2d::load(w, &format!("{p}.resize_layers.3"), 2, 1)?),
        ];
        let layer_rn = (1..=4)
            .map(|k| Conv2d::load(w, &format!("{p}.scratch.layer{k}_rn"), 1, 1))
            .collect::<Result<_>>()?;
        let refine = (1..=4)
            .map(|k| FusionBlock::load(w, &format!("{p}.scratch.refinenet{k}"), k != 4))
            .collect::<Result<_>>()?;
        Ok(Self {
            projects,
            resize,
            layer_rn,
            refine,
        })
    }

    /// feats: 4 maps (2B, C, H/16, W/16), left images first; (h, w) the padded input size.
    pub fn forward(&self, feats: &[Tensor], h: usize, w: usize) -> Result<[Tensor; 5]> {
        let mut l = Vec::with_capacity(4);
        for (i, x) in feats.iter().enumerate() {
            let y = self.resize[i].forward(&self.projects[i].forward(x)?)?;
            let s = 4 << i; // 1/4, 1/8, 1/16, 1/32
            l.push(resize_bilinear(
                &self.layer_rn[i].forward(&y)?,
                h / s,
                w / s,
            )?);
        }
        let size = |t: &Tensor| -> Result<(usize, usize)> { Ok((t.dim(2)?, t.dim(3)?)) };
        let p4 = self.refine[3].forward(&l[3], None, size(&l[2])?)?;
        let p3 = self.refine[2].forward(&p4, Some(&l[2]), size(&l[1])?)?;
        let p2 = self.refine[1].forward(&p3, Some(&l[1]), size(&l[0])?)?;
        let p1 = self.refine[0].forward(&p2, Some(&l[0]), size(&l[0])?)?;
        Ok([l[0].clone(), l[1].clone(), l[2].clone(), l[3].clone(), p1])
    }
}

/// Depth-model front end: resize the normalised pair to 14*ceil(H/16) x 14*ceil(W/16)
/// (bilinear, align_corners=True), ViT on the pair, then the DPT stack.
pub struct DepthFrontEnd {
    vit: DinoVit,
    dpt: DptFeat,
    patch: usize,
}

impl DepthFrontEnd {
    pub fn load(w: &Weights, dm: &DepthModelConfig) -> Result<Self> {
        let root = "defomencoder.depth_anything";
        Ok(Self {
            vit: DinoVit::load(w, &format!("{root}.pretrained"), dm)?,
            dpt: DptFeat::load(w, &format!("{root}.depth_feat"))?,
            patch: dm.patch_size,
        })
    }

    /// left/right: normalised padded images (B, 3, H, W). Taps `vit.*` and `dpt.*`.
    pub fn forward(&self, left: &Tensor, right: &Tensor, taps: &mut Taps) -> Result<DepthFeatures> {
        let (b, _, h, w) = left.dims4()?;
        let (ih, iw) = (self.patch * h.div_ceil(16), self.patch * w.div_ceil(16));
        let x = resize_bilinear(&Tensor::cat(&[left, right], 0)?, ih, iw)?;
        taps.put("vit.input", &x);
        let feats = self.vit.forward(&x, taps)?;
        if feats.len() != 4 {
            candle_core::bail!(
                "the DPT stack needs 4 intermediate ViT layers, the config gives {}",
                feats.len()
            );
        }
        let [l1, l2, l3, l4, path1] = self.dpt.forward(&feats, h, w)?;
        let left_half = |t: &Tensor| t.narrow(0, 0, b);
        let out = DepthFeatures {
            l1: left_half(&l1)?,
            l2: left_half(&l2)?,
            l3: left_half(&l3)?,
            l4: left_half(&l4)?,
            path1,
        };
        taps.put("dpt.l1", &out.l1);
        taps.put("dpt.l2", &out.l2);
        taps.put("dpt.l3", &out.l3);
        taps.put("dpt.l4", &out.l4);
        taps.put("dpt.path1", &out.path1);
        Ok(out)
    }
}
