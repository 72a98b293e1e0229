//! Evaluation protocols: the official benchmark rules and the rules of the
//! papers' scripts (RAFT-Stereo, IGEV-Stereo, DEFOM-Stereo), per dataset.
//!
//! A protocol is data, not code: every difference between evaluators is a
//! field here, and the scorer in `metrics` reads only these fields.

use crate::datasets::DatasetKind;
use anyhow::Result;
use serde_json::{json, Value};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Region {
    /// Every pixel with ground truth.
    All,
    /// Non-occluded pixels only.
    Noc,
}

impl Region {
    pub fn name(self) -> &'static str {
        match self {
            Region::All => "all",
            Region::Noc => "noc",
        }
    }
}

/// When is a valid pixel a "D1" outlier.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum D1Rule {
    /// KITTI 2015: |e| > abs px AND |e| / |gt| > rel.
    Kitti { abs: f32, rel: f32 },
    /// Papers' scripts: |e| > abs px only.
    Abs(f32),
}

impl D1Rule {
    #[inline]
    pub fn is_outlier(self, err: f32, gt: f32) -> bool {
        match self {
            D1Rule::Kitti { abs, rel } => err > abs && err / gt.abs() > rel,
            D1Rule::Abs(abs) => err > abs,
        }
    }

    pub fn describe(self) -> String {
        match self {
            D1Rule::Kitti { abs, rel } => format!("|e| > {abs} px and |e|/|gt| > {}%", rel * 100.0),
            D1Rule::Abs(abs) => format!("|e| > {abs} px"),
        }
    }
}

/// What happens to pixels the prediction leaves invalid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InvalidPolicy {
    /// KITTI: filled by background interpolation before scoring; figures over
    /// the originally valid pixels are reported too (`*_est`), with `density`.
    FillBackground,
    /// Middlebury SDK: counted as `invalid`; `bad_N` counts valid pixels only,
    /// `totbad_N` = bad + invalid. Rates are over all evaluated pixels.
    CountAsBad,
    /// ETH3D: "not estimated", left out of every metric; lowers `coverage`.
    Exclude,
}

/// How a summary combines images.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pooling {
    /// Counts summed over all images (pixel-weighted).
    Pixel,
    /// Each image's value first, then the mean over images that have one.
    ImageMean,
}

impl Pooling {
    pub fn name(self) -> &'static str {
        match self {
            Pooling::Pixel => "pixel",
            Pooling::ImageMean => "image-mean",
        }
    }
}

/// Which predictions count as valid before scoring.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Validity {
    /// Finite values (papers, Scene Flow, folder).
    Finite,
    /// KITTI devkit: d >= 0.
    NonNegative,
    /// Middlebury SDK: anything but +inf (NaN is also treated as invalid here).
    NotInfinite,
    /// ETH3D: finite and within (-width, width].
    WithinWidth,
}

#[derive(Clone, Debug)]
pub struct Protocol {
    /// official, igev, raft or defom.
    pub name: String,
    /// The evaluator this reproduces, for the record.
    pub reproduces: String,
    pub regions: Vec<Region>,
    /// The region the protocol's published figure refers to.
    pub primary: Region,
    /// Ground truth counts only where |gt| < this.
    pub gt_max: Option<f32>,
    /// Thresholds as reported (keys bad_<t>).
    pub thresholds: Vec<f32>,
    /// Thresholds are divided by this before comparing (Middlebury official
    /// states thresholds at full resolution: 2 px at F = 1 at H = 0.5 at Q).
    pub threshold_divisor: f32,
    pub d1: Option<D1Rule>,
    pub validity: Validity,
    pub invalid: InvalidPolicy,
    /// Clamp valid predictions to [0, ndisp] (Middlebury SDK).
    pub clamp_to_ndisp: bool,
    /// Accept predictions at 1/2 or 1/4 of the ground truth's size (Middlebury SDK).
    pub upsample_lower_res: bool,
    pub error_pooling: Pooling,
    pub rate_pooling: Pooling,
    pub quantiles: bool,
    /// Middlebury SDK: round valid predictions (after clamping) when the
    /// scene's calib.txt says isint=1 (runeval passes it as rounddisp).
    pub round_if_isint: bool,
    /// KITTI 2012 devkit: a frame without any valid prediction scores 0 in
    /// its `*_est` figures and still counts in their mean over frames.
    pub empty_est_scores_zero: bool,
    /// The metric a ranking of images sorts by (the benchmark's headline figure).
    pub headline: String,
    /// Samples whose ground truth is entirely filtered out are skipped
    /// (their per-image values would be NaN).
    pub resolution_rule: String,
}

/// The evaluators a protocol reproduces: the benchmark's own, or a paper's script.
/// Also the command line's `--protocol` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum ProtocolName {
    Official,
    Igev,
    Raft,
    Defom,
}

impl ProtocolName {
    /// Every protocol's name, as `--protocol` takes them.
    pub fn names() -> Vec<&'static str> {
        <Self as clap::ValueEnum>::value_variants()
            .iter()
            .map(|p| p.name())
            .collect()
    }

    pub fn name(self) -> &'static str {
        match self {
            ProtocolName::Official => "official",
            ProtocolName::Igev => "igev",
            ProtocolName::Raft => "raft",
            ProtocolName::Defom => "defom",
        }
    }

    /// The Scene Flow TEST subset this protocol scores when none is given: RAFT-Stereo and
    /// DEFOM-Stereo evaluate a 400-image subset, IGEV the full list.
    pub fn sceneflow_subset(self) -> &'static str {
        match self {
            ProtocolName::Raft | ProtocolName::Defom => "raft400",
            ProtocolName::Official | ProtocolName::Igev => "full",
        }
    }

    /// By name (e.g. from a result JSON).
    pub fn parse(s: &str) -> Result<Self> {
        <Self as clap::ValueEnum>::from_str(s, false).map_err(|_| {
            let names: Vec<&str> = <Self as clap::ValueEnum>::value_variants()
                .iter()
                .map(|p| p.name())
                .collect();
            anyhow::anyhow!(
                "unknown protocol {s:?} (expected one of {})",
                names.join(", ")
            )
        })
    }
}

impl Protocol {
    /// The protocol `which` for `dataset`. `split_factor` is the Middlebury
    /// resolution (1 = F, 2 = H, 4 = Q), 1 elsewhere.
    pub fn new(dataset: DatasetKind, which: ProtocolName, split_factor: u32) -> Result<Protocol> {
        use DatasetKind as D;
        use Pooling::*;
        use Region::*;
        let name = which.name();
        let paper = which != ProtocolName::Official;
        let paper_src = match which {
            ProtocolName::Igev => "IGEV-Stereo evaluate_stereo.py",
            ProtocolName::Raft => "RAFT-Stereo evaluate_stereo.py",
            ProtocolName::Defom => "DEFOM-Stereo evaluate_stereo.py",
            ProtocolName::Official => "",
        };
        // Defaults shared by the papers' scripts: finite predictions, invalid
        // ones counted as wrong, EPE averaged per image, no resolution rule.
        let mut p = Protocol {
            name: name.to_string(),
            reproduces: paper_src.to_string(),
            regions: vec![All, Noc],
            primary: All,
            gt_max: None,
            thresholds: vec![1.0, 2.0, 3.0],
            threshold_divisor: 1.0,
            d1: None,
            validity: Validity::Finite,
            invalid: InvalidPolicy::CountAsBad,
            clamp_to_ndisp: false,
            upsample_lower_res: false,
            error_pooling: ImageMean,
            rate_pooling: ImageMean,
            quantiles: false,
            round_if_isint: false,
            empty_est_scores_zero: false,
            headline: String::new(),
            resolution_rule: "ground truth's own resolution".into(),
        };
        match (dataset, paper) {
            (D::Kitti2015, false) => {
                p.reproduces = "KITTI 2015 devkit (evaluate_scene_flow.cpp)".into();
                p.thresholds = vec![2.0, 3.0, 4.0, 5.0];
                p.d1 = Some(D1Rule::Kitti {
                    abs: 3.0,
                    rel: 0.05,
                });
                p.validity = Validity::NonNegative;
                p.invalid = InvalidPolicy::FillBackground;
                p.error_pooling = Pixel;
                p.rate_pooling = Pixel;
            }
            (D::Kitti2012, false) => {
                p.reproduces = "KITTI 2012 devkit (evaluate_stereo.cpp)".into();
                p.primary = Noc;
                p.thresholds = vec![1.0, 2.0, 3.0, 4.0, 5.0];
                p.validity = Validity::NonNegative;
                p.invalid = InvalidPolicy::FillBackground;
                p.empty_est_scores_zero = true;
                p.headline = "bad_3.0".into();
            }
            (D::Kitti2015 | D::Kitti2012, true) => {
                // All three scripts: disp_occ, |e| > 3 px, D1 pooled over pixels,
                // EPE per image; IGEV also keeps gt < 192.
                p.thresholds = vec![3.0];
                p.d1 = Some(D1Rule::Abs(3.0));
                p.rate_pooling = Pixel;
                if name == "igev" {
                    p.gt_max = Some(192.0);
                }
            }
            (D::Middlebury, false) => {
                p.reproduces = "Middlebury MiddEval3 SDK (evaldisp)".into();
                p.thresholds = vec![0.5, 1.0, 2.0, 4.0];
                p.threshold_divisor = split_factor as f32;
                p.validity = Validity::NotInfinite;
                p.clamp_to_ndisp = true;
                p.round_if_isint = true;
                p.upsample_lower_res = true;
                p.primary = Noc;
                p.resolution_rule = format!(
                    "thresholds stated at full resolution, compared at 1/{split_factor} of their value \
                     (the split's resolution); predictions at 1/2 or 1/4 of the ground truth are \
                     nearest-upsampled and scaled; errors in ground-truth pixels"
                );
            }
            (D::Middlebury, true) => {
                p.thresholds = vec![2.0];
                if name == "igev" {
                    // IGEV: non-occluded, gt < 192.
                    p.gt_max = Some(192.0);
                    p.primary = Noc;
                } else {
                    // RAFT's and DEFOM's masks keep every finite pixel (gt < 1000).
                    p.gt_max = Some(1000.0);
                }
            }
            (D::Eth3d, false) => {
                p.reproduces = "ETH3D two-view evaluation (two-view-evaluation main.cc)".into();
                p.thresholds = vec![0.5, 1.0, 2.0, 4.0];
                p.validity = Validity::WithinWidth;
                p.invalid = InvalidPolicy::Exclude;
                p.quantiles = true;
                p.primary = Noc;
            }
            (D::Eth3d, true) => {
                p.thresholds = vec![1.0];
                match name {
                    "igev" => {
                        p.gt_max = Some(512.0);
                        p.primary = Noc;
                    }
                    "raft" => p.gt_max = Some(512.0),
                    _ => p.gt_max = Some(1024.0),
                }
            }
            (D::SceneFlow, false) => {
                p.reproduces = "no official server: every finite ground-truth pixel, pooled".into();
                p.regions = vec![All];
                p.error_pooling = Pixel;
                p.rate_pooling = Pixel;
            }
            (D::SceneFlow, true) => {
                p.regions = vec![All];
                p.gt_max = Some(192.0);
                p.rate_pooling = Pixel;
                if name == "igev" {
                    p.thresholds = vec![1.0, 3.0];
                    p.d1 = Some(D1Rule::Abs(3.0));
                } else {
                    p.thresholds = vec![1.0];
                    p.d1 = Some(D1Rule::Abs(1.0));
                }
            }
            (D::Folder, false) => {
                p.reproduces = "generic: every finite ground-truth pixel, pooled".into();
                p.d1 = Some(D1Rule::Kitti {
                    abs: 3.0,
                    rel: 0.05,
                });
                p.error_pooling = Pixel;
                p.rate_pooling = Pixel;
            }
            (D::Folder, true) => {
                p.gt_max = Some(192.0);
                p.d1 = Some(D1Rule::Abs(3.0));
            }
        }
        if p.headline.is_empty() {
            p.headline = p.default_headline();
        }
        Ok(p)
    }

    /// D1 where the protocol has it, else bad at its 2 px threshold (Middlebury,
    /// or the nearest one), else the EPE.
    fn default_headline(&self) -> String {
        if self.d1.is_some() {
            return "d1".into();
        }
        let near_two = self
            .thresholds
            .iter()
            .copied()
            .min_by(|a, b| (a - 2.0).abs().total_cmp(&(b - 2.0).abs()));
        match near_two {
            Some(t) => threshold_key("bad", t),
            None => "epe".into(),
        }
    }

    /// Replaces the reported thresholds (e.g. from `--thresholds`).
    pub fn with_thresholds(mut self, thresholds: Vec<f32>) -> Self {
        self.thresholds = thresholds;
        let still_reported = self
            .thresholds
            .iter()
            .any(|&t| threshold_key("bad", t) == self.headline);
        if self.headline.starts_with("bad_") && !still_reported {
            self.headline = self.default_headline();
        }
        self
    }

    pub fn pixel_rule(&self) -> PixelRule {
        PixelRule {
            thresholds: self
                .thresholds
                .iter()
                .map(|t| t / self.threshold_divisor)
                .collect(),
            labels: self.thresholds.clone(),
            d1: self.d1,
            gt_max: self.gt_max,
            keep_errors: self.quantiles,
        }
    }

    /// The machine-readable description stored in every JSON result.
    pub fn describe(&self) -> Value {
        let masks: Vec<&str> = self.regions.iter().map(|r| r.name()).collect();
        json!({
            "name": self.name,
            "reproduces": self.reproduces,
            "masks": masks,
            "primary_mask": self.primary.name(),
            "disparity_filter": match self.gt_max {
                Some(m) => format!("finite gt with |gt| < {m}"),
                None => "finite gt".to_string(),
            },
            "valid_prediction": match self.validity {
                Validity::Finite => "finite",
                Validity::NonNegative => "d >= 0 (KITTI devkit)",
                Validity::NotInfinite => "not infinite (NaN also invalid); clamped to [0, ndisp]",
                Validity::WithinWidth => "finite and -width <= d <= width (ETH3D)",
            },
            "invalid_predictions": match self.invalid {
                InvalidPolicy::FillBackground => "filled by background interpolation; *_est over originally valid pixels",
                InvalidPolicy::CountAsBad => "counted in 'invalid' and 'totbad_N', excluded from epe/rmse/bad_N",
                InvalidPolicy::Exclude => "not estimated: excluded from every metric, lowers 'coverage'",
            },
            "d1": self.d1.map(|d| d.describe()),
            "pooling": {"errors": self.error_pooling.name(), "rates": self.rate_pooling.name()},
            "thresholds": self.thresholds,
            "comparison": "error strictly greater than threshold",
            "resolution_rule": self.resolution_rule,
            "rounding": if self.round_if_isint {
                "predictions rounded to integers (after clamping) where calib.txt says isint=1, as the SDK's runeval does"
            } else {
                "none"
            },
            "empty_frames": if self.empty_est_scores_zero {
                "a frame without any valid prediction scores 0 in every *_est figure and still counts in their mean (as the KITTI 2012 devkit does)"
            } else {
                "no special case"
            },
            "headline": self.headline,
        })
    }
}

/// What the scorer needs to know per pixel, derived from a [`Protocol`] by [`Protocol::pixel_rule`].
#[derive(Clone, Debug)]
pub struct PixelRule {
    /// Error thresholds compared against (strictly greater counts as bad).
    pub thresholds: Vec<f32>,
    /// The name each threshold is reported under (differs from the compared
    /// value only where a protocol states thresholds at another resolution).
    pub labels: Vec<f32>,
    pub d1: Option<D1Rule>,
    /// Ground truth counts only where |gt| < this (papers' 192 filter).
    pub gt_max: Option<f32>,
    pub keep_errors: bool,
}

/// Formats a threshold as a metric key: 2 -> "bad_2.0", 0.5 -> "bad_0.5".
pub fn threshold_key(prefix: &str, t: f32) -> String {
    let s = if t.fract() == 0.0 {
        format!("{t:.1}")
    } else {
        format!("{t}")
    };
    format!("{prefix}_{s}")
}
