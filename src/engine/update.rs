//! ConvGRU update blocks (RAFT-Stereo / DEFOM-Stereo layout, IGEV motion encoder) and the
//! iteration loop that ends in convex upsampling.

use candle_core::{Result, Tensor};

use super::config::StageSettings;
use super::layers::Conv2d;
use super::lookup::Lookup;
use super::ops::{convex_upsample, pool2x, resize_bilinear};
use super::taps::Taps;
use super::weights::Weights;
use crate::kernels::fused::{cat_channels, gru_gates, gru_update};

/// z, r, q context terms of one GRU level: (B, 3 hidden, H, W), z | r | q.
pub struct Zqr {
    pub zrq: Tensor,
}

/// The context -> (cz, cr, cq) convs of one stage.
pub struct ZqrConvs {
    convs: Vec<Conv2d>,
}

impl ZqrConvs {
    pub fn load(w: &Weights, prefix: &str, levels: usize) -> Result<Self> {
        let convs = (0..levels)
            .map(|i| Conv2d::load(w, &format!("{prefix}.{i}"), 1, 1))
            .collect::<Result<_>>()?;
        Ok(Self { convs })
    }

    pub fn forward(&self, inp: &[Tensor]) -> Result<Vec<Zqr>> {
        self.convs
            .iter()
            .zip(inp)
            .map(|(conv, x)| {
                Ok(Zqr {
                    zrq: conv.forward(x)?,
                })
            })
            .collect()
    }
}

struct ConvGru {
    /// convz and convr stacked: both read cat(h, x).
    convzr: Conv2d,
    convq: Conv2d,
}

impl ConvGru {
    fn load(w: &Weights, p: &str) -> Result<Self> {
        let (convz, convr) = (
            Conv2d::load(w, &format!("{p}.convz"), 1, 1)?,
            Conv2d::load(w, &format!("{p}.convr"), 1, 1)?,
        );
        Ok(Self {
            convzr: Conv2d::stacked(&[convz, convr])?,
            convq: Conv2d::load(w, &format!("{p}.convq"), 1, 1)?,
        })
    }

    /// Takes the inputs by value: each map is dropped as soon as its last reader is done
    /// (at the finest level each is a 128-384-channel map; holding them all to the end
    /// was a third of stage 2's peak).
    fn forward(&self, h: &Tensor, c: &Zqr, inputs: Vec<Tensor>) -> Result<Tensor> {
        let mut parts = Vec::with_capacity(inputs.len() + 1);
        parts.push(h.clone());
        parts.extend(inputs);
        let hx = crate::kernels::fused::cat_channels(&parts)?;
        drop(parts);
        let zr = self.convzr.forward(&hx)?;
        let (rx, zh) = gru_gates(zr, &c.zrq, h, hx)?; // [r*h | x], [z | h]
        let q = self.convq.forward(&rx)?;
        drop(rx);
        gru_update(&q, &c.zrq, &zh)
    }
}

/// cat(relu(conv(cat(corr feats, disp feats))), disp).
struct MotionEncoder {
    convc1: Conv2d,
    convc2: Conv2d,
    convd1: Conv2d,
    convd2: Conv2d,
    conv: Conv2d,
}

impl MotionEncoder {
    fn load(w: &Weights, p: &str) -> Result<Self> {
        Ok(Self {
            convc1: Conv2d::load(w, &format!("{p}.convc1"), 1, 0)?,
            convc2: Conv2d::load(w, &format!("{p}.convc2"), 1, 1)?,
            convd1: Conv2d::load(w, &format!("{p}.convd1"), 1, 3)?,
            convd2: Conv2d::load(w, &format!("{p}.convd2"), 1, 1)?,
            conv: Conv2d::load(w, &format!("{p}.conv"), 1, 1)?,
        })
    }

    fn forward(&self, disp: &Tensor, corr: &Tensor) -> Result<Tensor> {
        let c = self.convc2.forward_relu(&self.convc1.forward_relu(corr)?)?;
        let d = self.convd2.forward_relu(&self.convd1.forward_relu(disp)?)?;
        let out = self.conv.forward_relu(&cat_channels(&[c, d])?)?;
        cat_channels(&[out, disp.clone()])
    }
}

/// n-level ConvGRU update block; `grus[0]` is the finest (`gru08`), then `gru16`, `gru32`.
pub struct UpdateBlock {
    encoder: MotionEncoder,
    grus: Vec<ConvGru>,
    head1: Conv2d,
    head2: Conv2d,
    mask1: Conv2d,
    mask2: Conv2d,
}

impl UpdateBlock {
    pub fn load(w: &Weights, p: &str, levels: usize) -> Result<Self> {
        let names = ["gru08", "gru16", "gru32"];
        let grus = names[..levels]
            .iter()
            .map(|n| ConvGru::load(w, &format!("{p}.{n}")))
            .collect::<Result<_>>()?;
        Ok(Self {
            encoder: MotionEncoder::load(w, &format!("{p}.encoder"))?,
            grus,
            head1: Conv2d::load(w, &format!("{p}.disp_head.conv1"), 1, 1)?,
            head2: Conv2d::load(w, &format!("{p}.disp_head.conv2"), 1, 1)?,
            mask1: Conv2d::load(w, &format!("{p}.mask.0"), 1, 1)?,
            // The mask's 0.25 folded into its last conv: at full resolution the scaled copy
            // of the mask (222 MB at 2964x2000) was each stage's peak.
            mask2: Conv2d::load(w, &format!("{p}.mask.2"), 1, 0)?.scaled(0.25)?,
        })
    }

    /// One iteration, coarsest level first. Returns the disparity update.
    fn step(
        &self,
        net: &mut [Tensor],
        zqr: &[Zqr],
        corr: &Tensor,
        disp: &Tensor,
    ) -> Result<Tensor> {
        let n = self.grus.len();
        let size = |t: &Tensor| -> Result<(usize, usize)> { Ok((t.dim(2)?, t.dim(3)?)) };
        if n > 2 {
            net[2] = self.grus[2].forward(&net[2], &zqr[2], vec![pool2x(&net[1])?])?;
        }
        if n > 1 {
            let mut inputs = vec![pool2x(&net[0])?];
            if n > 2 {
                let (h, w) = size(&net[1])?;
                inputs.push(resize_bilinear(&net[2], h, w)?);
            }
            net[1] = self.grus[1].forward(&net[1], &zqr[1], inputs)?;
        }
        let mut inputs = vec![self.encoder.forward(disp, corr)?];
        if n > 1 {
            let (h, w) = size(&net[0])?;
            inputs.push(resize_bilinear(&net[1], h, w)?);
        }
        net[0] = self.grus[0].forward(&net[0], &zqr[0], inputs)?;
        self.head2.forward(&self.head1.forward_relu(&net[0])?)
    }

    /// Convex-upsampling mask of the finest hidden state: 0.25 * mask.2(relu(mask.0(net))),
    /// the factor in `mask2`'s weights.
    fn mask(&self, net0: &Tensor) -> Result<Tensor> {
        self.mask2.forward(&self.mask1.forward_relu(net0)?)
    }
}

/// Runs `iters` GRU iterations from `disp` and convex-upsamples the result (mask from the last
/// iteration only). Taps `<prefix>iter<k>.disp`, `<prefix>iter<k>.net`, `<prefix>mask`,
/// `<prefix>prior`. Returns (disp at the stage scale, full-resolution prior).
#[allow(clippy::too_many_arguments)]
pub fn refine(
    block: &UpdateBlock,
    mut net: Vec<Tensor>,
    zqr: &[Zqr],
    lookup: &Lookup,
    mut disp: Tensor,
    iters: usize,
    stage: &StageSettings,
    taps: &mut Taps,
    prefix: &str,
) -> Result<(Tensor, Tensor)> {
    if iters == 0 {
        candle_core::bail!(
            "{prefix}: at least one GRU iteration is needed (the mask comes from the last)"
        );
    }
    let clip = stage.clip();
    for it in 0..iters {
        let corr = lookup.sample(&disp)?;
        let mut delta = block.step(&mut net, zqr, &corr, &disp)?;
        if let Some(c) = clip {
            delta = delta.clamp(-c, c)?;
        }
        disp = (disp + delta)?;
        taps.put(&format!("{prefix}iter{it}.disp"), &disp);
        taps.put(&format!("{prefix}iter{it}.net"), &net[0]);
    }
    let mask = block.mask(&net[0])?;
    taps.put(&format!("{prefix}mask"), &mask);
    let prior = convex_upsample(&disp, &mask, stage.scale)?;
    taps.put(&format!("{prefix}prior"), &prior);
    Ok((disp, prior))
}
