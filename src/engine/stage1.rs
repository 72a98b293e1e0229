//! Stage 1 (1/8): matching features, the combined group-wise + concatenation volume, the
//! IGEV hourglass (the GEV) and the soft-argmin initial disparity.

use candle_core::{Result, Tensor};

use super::config::{Config, Guidance, NormKind};
use super::encoders::{ContextFeatures, ConvBlock, DepthFeatures};
use super::layers::{Conv2d, Conv3d, ConvTranspose3d};
use super::ops::{avg_pool, combined_volume, leaky_relu, sigmoid, softmax};
use super::taps::Taps;
use super::weights::Weights;

const LEAKY_SLOPE: f64 = 0.01;

/// IGEV BasicConv (3D): conv (or transposed conv), folded BatchNorm, LeakyReLU(0.01).
enum BasicConv3d {
    Conv(Conv3d),
    Deconv(ConvTranspose3d),
}

impl BasicConv3d {
    fn conv(w: &Weights, p: &str, stride: usize, padding: usize) -> Result<Self> {
        Ok(Self::Conv(Conv3d::load_bn(
            w,
            &format!("{p}.conv"),
            &format!("{p}.bn"),
            stride,
            padding,
        )?))
    }

    fn deconv(w: &Weights, p: &str) -> Result<Self> {
        Ok(Self::Deconv(ConvTranspose3d::load_bn(
            w,
            &format!("{p}.conv"),
            &format!("{p}.bn"),
            2,
            1,
        )?))
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = match self {
            Self::Conv(c) => c.forward(x)?,
            Self::Deconv(c) => c.forward(x)?,
        };
        leaky_relu(&y, LEAKY_SLOPE)
    }
}

fn sequence(blocks: &[BasicConv3d], x: &Tensor) -> Result<Tensor> {
    let mut x = x.clone();
    for b in blocks {
        x = b.forward(&x)?;
    }
    Ok(x)
}

/// cv * sigmoid(conv1x1(BasicConv2d 1x1(feat))), broadcast over D.
struct FeatureAtt {
    reduce: Conv2d,
    expand: Conv2d,
}

impl FeatureAtt {
    fn load(w: &Weights, p: &str) -> Result<Self> {
        Ok(Self {
            reduce: Conv2d::load_bn(
                w,
                &format!("{p}.feat_att.0.conv"),
                &format!("{p}.feat_att.0.bn"),
                1,
                0,
            )?,
            expand: Conv2d::load(w, &format!("{p}.feat_att.1"), 1, 0)?,
        })
    }

    fn forward(&self, cv: &Tensor, feat: &Tensor) -> Result<Tensor> {
        let att = self
            .expand
            .forward(&leaky_relu(&self.reduce.forward(feat)?, LEAKY_SLOPE)?)?;
        sigmoid(&att)?.unsqueeze(2)?.broadcast_mul(cv)
    }
}

/// IGEV hourglass on the 1/8 volume; guidance g = [1/8, 1/16, 1/32, 1/64].
struct Hourglass {
    conv1: Vec<BasicConv3d>,
    conv2: Vec<BasicConv3d>,
    conv3: Vec<BasicConv3d>,
    conv3_up: BasicConv3d,
    conv2_up: BasicConv3d,
    conv1_up: ConvTranspose3d,
    agg0: Vec<BasicConv3d>,
    agg1: Vec<BasicConv3d>,
    att8: FeatureAtt,
    att16: FeatureAtt,
    att32: FeatureAtt,
    att_up16: FeatureAtt,
    att_up8: FeatureAtt,
}

impl Hourglass {
    fn load(w: &Weights, p: &str) -> Result<Self> {
        let down = |name: &str| -> Result<Vec<BasicConv3d>> {
            Ok(vec![
                BasicConv3d::conv(w, &format!("{p}.{name}.0"), 2, 1)?,
                BasicConv3d::conv(w, &format!("{p}.{name}.1"), 1, 1)?,
            ])
        };
        let agg = |name: &str| -> Result<Vec<BasicConv3d>> {
            Ok(vec![
                BasicConv3d::conv(w, &format!("{p}.{name}.0"), 1, 0)?,
                BasicConv3d::conv(w, &format!("{p}.{name}.1"), 1, 1)?,
                BasicConv3d::conv(w, &format!("{p}.{name}.2"), 1, 1)?,
            ])
        };
        let att = |name: &str| FeatureAtt::load(w, &format!("{p}.{name}"));
        Ok(Self {
            conv1: down("conv1")?,
            conv2: down("conv2")?,
            conv3: down("conv3")?,
            conv3_up: BasicConv3d::deconv(w, &format!("{p}.conv3_up"))?,
            conv2_up: BasicConv3d::deconv(w, &format!("{p}.conv2_up"))?,
            conv1_up: ConvTranspose3d::load(w, &format!("{p}.conv1_up.conv"), 2, 1)?,
            agg0: agg("agg_0")?,
            agg1: agg("agg_1")?,
            att8: att("feature_att_8")?,
            att16: att("feature_att_16")?,
            att32: att("feature_att_32")?,
            att_up16: att("feature_att_up_16")?,
            att_up8: att("feature_att_up_8")?,
        })
    }

    fn forward(&self, x: &Tensor, g: &[Tensor; 4]) -> Result<Tensor> {
        let c1 = self.att8.forward(&sequence(&self.conv1, x)?, &g[1])?;
        let c2 = self.att16.forward(&sequence(&self.conv2, &c1)?, &g[2])?;
        let c3 = self.att32.forward(&sequence(&self.conv3, &c2)?, &g[3])?;
        let c2 = sequence(
            &self.agg0,
            &Tensor::cat(&[self.conv3_up.forward(&c3)?, c2], 1)?,
        )?;
        let c2 = self.att_up16.forward(&c2, &g[2])?;
        let c1 = sequence(
            &self.agg1,
            &Tensor::cat(&[self.conv2_up.forward(&c2)?, c1], 1)?,
        )?;
        let c1 = self.att_up8.forward(&c1, &g[1])?;
        self.conv1_up.forward(&c1)
    }
}

/// Guidance maps of the hourglass at 1/8, 1/16, 1/32, 1/64.
pub fn guidance_maps(
    cfg: &Config,
    depth: Option<&DepthFeatures>,
    ctx: &ContextFeatures,
) -> Result<[Tensor; 4]> {
    match (cfg.stage1.guidance, depth) {
        (Guidance::Dpt, Some(d)) => Ok([
            d.l2.clone(),
            d.l3.clone(),
            d.l4.clone(),
            avg_pool(&d.l4, 2)?,
        ]),
        (Guidance::Dpt, None) => candle_core::bail!("stage 1: `dpt` guidance needs a depth model"),
        (Guidance::Cnet, _) => {
            let (f8, f16) = (&ctx.feat[1], &ctx.feat[2]);
            Ok([
                f8.clone(),
                f16.clone(),
                avg_pool(f16, 2)?,
                avg_pool(f16, 4)?,
            ])
        }
    }
}

/// What stage 1 hands to its GRU and lookup. The combined volume is not kept: at
/// 2964x1988 it is 220 MB, needed only by the hourglass's stem (it is tapped there).
pub struct Stage1Output {
    pub match_l: Tensor,
    pub match_r: Tensor,
    pub gev: Tensor,
    pub init_disp: Tensor,
}

pub struct Stage1Volume {
    match_conv: ConvBlock,
    match_desc: Conv2d,
    concat_proj: Conv2d,
    corr_stem: BasicConv3d,
    corr_att: FeatureAtt,
    cost_agg: Hourglass,
    classifier: Conv3d,
    groups: usize,
    candidates: usize,
}

impl Stage1Volume {
    pub fn load(w: &Weights, cfg: &Config) -> Result<Self> {
        Ok(Self {
            match_conv: ConvBlock::load(w, "stage1.match_conv", NormKind::Instance, 2)?,
            match_desc: Conv2d::load(w, "stage1.match_desc", 1, 0)?,
            concat_proj: Conv2d::load(w, "stage1.concat_proj", 1, 0)?,
            corr_stem: BasicConv3d::conv(w, "stage1.corr_stem", 1, 1)?,
            corr_att: FeatureAtt::load(w, "stage1.corr_feature_att")?,
            cost_agg: Hourglass::load(w, "stage1.cost_agg")?,
            classifier: Conv3d::load(w, "stage1.classifier", 1, 1)?,
            groups: cfg.stage1.groups,
            candidates: cfg.stage1_candidates(),
        })
    }

    pub fn forward(
        &self,
        fl: &Tensor,
        fr: &Tensor,
        guide: &[Tensor; 4],
        taps: &mut Taps,
    ) -> Result<Stage1Output> {
        let b = fl.dim(0)?;
        // One view at a time (the norm is per image): batching them first copied both
        // 1/4-scale feature maps (150 MB at 2964x1988) where the 1/8 outputs are a quarter.
        let matching = |f: &Tensor| self.match_desc.forward(&self.match_conv.forward(f)?);
        let m = Tensor::cat(&[matching(fl)?, matching(fr)?], 0)?;
        let (ml, mr) = (m.narrow(0, 0, b)?, m.narrow(0, b, b)?);
        let p = self.concat_proj.forward(&m)?;
        let volume = combined_volume(&m, &p, self.candidates, self.groups)?;
        drop(p);
        taps.put("stage1.volume", &volume);
        let stem = self.corr_stem.forward(&volume)?;
        drop(volume);
        let x = self.corr_att.forward(&stem, &guide[0])?;
        drop(stem);
        let gev = self.cost_agg.forward(&x, guide)?;
        let prob = softmax(&self.classifier.forward(&gev)?.squeeze(1)?, 1)?;
        let d = prob.dim(1)?;
        let dvals = Tensor::arange(0f32, d as f32, prob.device())?.reshape((1, d, 1, 1))?;
        let init_disp = prob.broadcast_mul(&dvals)?.sum_keepdim(1)?;
        Ok(Stage1Output {
            match_l: ml,
            match_r: mr,
            gev,
            init_disp,
        })
    }
}
