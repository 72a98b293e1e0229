//! Model configuration, mirroring `weights-spec/configs/*.json`.
//!
//! Only the fields inference reads are required; training-only sections (`repa`, `loss`) are
//! accepted and ignored.

use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
pub struct Config {
    pub name: String,
    pub norm_mean: [f64; 3],
    pub norm_std: [f64; 3],
    pub pad_multiple: usize,
    pub max_disp: usize,
    pub iters: [usize; 2],
    pub s_d: f64,
    pub sampler: SamplerConfig,
    pub encoder: EncoderConfig,
    pub hidden_dims: Vec<usize>,
    pub context_dims: Vec<usize>,
    pub motion_encoder: MotionEncoderConfig,
    pub stage1: Stage1Config,
    pub stage2: Stage2Config,
    pub dit: DitConfig,
    pub depth_model: Option<DepthModelConfig>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct SamplerConfig {
    pub steps: usize,
    pub sigma_min: f64,
    pub sigma_max: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormKind {
    Batch,
    Instance,
    None,
}

#[derive(Debug, Clone, Deserialize)]
pub struct EncoderConfig {
    pub stem_dim: usize,
    pub layer_dims: [usize; 3],
    pub level_dim: usize,
    pub cnet_norm: NormKind,
    pub fnet_norm: NormKind,
    pub fnet_dim: usize,
}

#[derive(Debug, Clone, Deserialize)]
pub struct MotionEncoderConfig {
    pub corr_dims: [usize; 2],
    pub disp_dims: [usize; 2],
    pub out_dim: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Guidance {
    Dpt,
    Cnet,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Stage1Config {
    pub scale: usize,
    pub match_dim: usize,
    pub groups: usize,
    pub concat_dim: usize,
    pub volume_dim: usize,
    pub hourglass_dims: [usize; 3],
    pub guidance: Guidance,
    pub gru_levels: usize,
    pub corr_radius: usize,
    pub corr_levels: usize,
    pub clip_update: bool,
    pub disp_head_hidden: usize,
    pub mask_hidden: usize,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Stage2Config {
    pub scale: usize,
    pub gru_levels: usize,
    pub corr_radius: usize,
    pub corr_levels: usize,
    pub clip_update: bool,
    pub disp_head_hidden: usize,
    pub mask_hidden: usize,
}

#[derive(Debug, Clone, Deserialize)]
pub struct DitConfig {
    pub patch_size: usize,
    pub hidden: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub enc_depth: [usize; 2],
    pub dec_depth: [usize; 2],
    pub dec_hidden: usize,
    pub dec_ratio: usize,
    pub dec_pos_freqs: usize,
    pub t_freq_dim: usize,
    pub t_scale: f64,
    pub rope_theta: f64,
    pub ln_eps: f64,
    pub rms_eps: f64,
    /// What the decoder reads as U (reference ops.photometric_features).
    #[serde(default)]
    pub photometric: Photometric,
}

/// The StereoDiT's photometric input.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Photometric {
    /// U = mean over RGB of |I_l - warp(I_r, d)| (the paper's; one channel).
    #[default]
    Abs,
    /// U, then a Lucas-Kanade step along x on locally normalised images and its confidence.
    Lk,
}

impl Photometric {
    pub fn channels(self) -> usize {
        match self {
            Photometric::Abs => 1,
            Photometric::Lk => 3,
        }
    }
}

fn default_offset() -> f64 {
    0.1
}
fn default_mlp_ratio() -> f64 {
    4.0
}
fn default_ln_eps() -> f64 {
    1e-6
}
fn default_true() -> bool {
    true
}

#[derive(Debug, Clone, Deserialize)]
pub struct DepthModelConfig {
    pub patch_size: usize,
    pub pos_grid: usize,
    #[serde(default = "default_offset")]
    pub pos_interp_offset: f64,
    #[serde(default = "default_mlp_ratio")]
    pub mlp_ratio: f64,
    #[serde(default = "default_ln_eps")]
    pub ln_eps: f64,
    #[serde(default = "default_true")]
    pub layerscale: bool,
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub intermediate_layers: Vec<usize>,
    pub dpt_features: usize,
    pub dpt_out_channels: [usize; 4],
}

/// Settings shared by the two refinement stages (GRU + lookup + sampler).
#[derive(Debug, Clone, Copy)]
pub struct StageSettings {
    pub scale: usize,
    pub gru_levels: usize,
    pub corr_radius: usize,
    pub corr_levels: usize,
    pub clip_update: bool,
    pub disp_head_hidden: usize,
    pub mask_hidden: usize,
}

impl StageSettings {
    /// The update clip, +-2^(levels-1)*radius, when the stage clips.
    pub fn clip(&self) -> Option<f64> {
        self.clip_update.then(|| {
            2f64.powi(self.corr_levels.saturating_sub(1).min(64) as i32) * self.corr_radius as f64
        })
    }
}

impl Config {
    pub fn from_json(text: &str) -> serde_json::Result<Self> {
        serde_json::from_str(text)
    }

    pub fn stage1_settings(&self) -> StageSettings {
        let s = &self.stage1;
        StageSettings {
            scale: s.scale,
            gru_levels: s.gru_levels,
            corr_radius: s.corr_radius,
            corr_levels: s.corr_levels,
            clip_update: s.clip_update,
            disp_head_hidden: s.disp_head_hidden,
            mask_hidden: s.mask_hidden,
        }
    }

    pub fn stage2_settings(&self) -> StageSettings {
        let s = &self.stage2;
        StageSettings {
            scale: s.scale,
            gru_levels: s.gru_levels,
            corr_radius: s.corr_radius,
            corr_levels: s.corr_levels,
            clip_update: s.clip_update,
            disp_head_hidden: s.disp_head_hidden,
            mask_hidden: s.mask_hidden,
        }
    }

    /// Checks the structural constraints the engine relies on (level counts, divisibility).
    pub fn validate(&self) -> Result<(), String> {
        let o = self.stage1_level_offset();
        let levels = self.hidden_dims.len().min(self.context_dims.len());
        if levels < 3 {
            return Err(format!(
                "hidden_dims/context_dims need 3 levels (1/4, 1/8, 1/16), found {levels}"
            ));
        }
        if self.stage1.gru_levels == 0 || o + self.stage1.gru_levels > 3 {
            return Err(format!(
                "stage1.gru_levels {} does not fit from scale 1/{}",
                self.stage1.gru_levels, self.stage1.scale
            ));
        }
        if self.stage2.gru_levels == 0 || self.stage2.gru_levels > 3 {
            return Err(format!(
                "stage2.gru_levels {} is not 1..=3",
                self.stage2.gru_levels
            ));
        }
        if self.stage1.corr_levels == 0 || self.stage2.corr_levels == 0 {
            return Err("corr_levels must be at least 1".into());
        }
        // Each level halves the cost signal; past 8 levels nothing is left of it.
        if self.stage1.corr_levels > 8
            || self.stage2.corr_levels > 8
            || self.stage1.corr_radius > 64
            || self.stage2.corr_radius > 64
        {
            return Err("corr_levels must be at most 8 and corr_radius at most 64".into());
        }
        if self.stage1.groups == 0 || !self.stage1.match_dim.is_multiple_of(self.stage1.groups) {
            return Err(format!(
                "stage1.match_dim {} is not a multiple of groups {}",
                self.stage1.match_dim, self.stage1.groups
            ));
        }
        if self.stage1_candidates() == 0 {
            return Err(format!(
                "max_disp {} gives no stage-1 candidate",
                self.max_disp
            ));
        }
        if self.pad_multiple == 0
            || !self.pad_multiple.is_multiple_of(self.dit.patch_size)
            || !self.pad_multiple.is_multiple_of(64)
        {
            return Err(format!(
                "pad_multiple {} must be a multiple of 64 (the hourglass depth) and of dit.patch_size {}",
                self.pad_multiple, self.dit.patch_size
            ));
        }
        if self.dit.num_heads == 0 || !self.dit.hidden.is_multiple_of(4 * self.dit.num_heads) {
            return Err(format!(
                "dit.hidden {} must split into heads of a multiple of 4 (2D RoPE)",
                self.dit.hidden
            ));
        }
        if let Some(dm) = &self.depth_model {
            if dm.intermediate_layers.len() != 4
                || dm.intermediate_layers.iter().any(|&i| i >= dm.depth)
            {
                return Err(format!(
                    "depth_model.intermediate_layers {:?} must be 4 blocks below depth {}",
                    dm.intermediate_layers, dm.depth
                ));
            }
        } else if self.stage1.guidance == Guidance::Dpt {
            return Err("stage1.guidance `dpt` needs a depth_model".into());
        }
        Ok(())
    }

    /// Index of the first cnet level (1/4, 1/8, 1/16) that stage 1 uses.
    pub fn stage1_level_offset(&self) -> usize {
        match self.stage1.scale {
            4 => 0,
            8 => 1,
            _ => 2,
        }
    }

    /// Number of disparity candidates of the stage-1 volume.
    pub fn stage1_candidates(&self) -> usize {
        self.max_disp / self.stage1.scale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every shipped config parses and passes the engine's checks.
    #[test]
    fn shipped_configs_parse_and_validate() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights-spec/configs");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "json") {
                let cfg = Config::from_json(&std::fs::read_to_string(&path).unwrap()).unwrap();
                cfg.validate()
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 5, "only {n} configs in {}", dir.display());
    }
}
