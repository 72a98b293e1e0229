//! The results of an evaluation: per image and region the raw counts and their metrics, and
//! the report that pools them as the protocol says. Built by a run (`eval`) and by a merge
//! of parts alike, through [`assemble`].

use std::path::PathBuf;

use crate::datasets::DatasetKind;
use crate::evaluation::metrics::{
    self, Accum, InvalidPolicy, MetricSet, PixelRule, Pooling, Protocol, Region,
};

/// One region of one image.
#[derive(Clone, Debug)]
pub struct RegionScore {
    pub region: Region,
    pub acc: Accum,
    /// KITTI: the same counts over the originally valid predictions only.
    pub est: Option<Accum>,
    /// None when the region has no ground-truth pixel after filtering.
    pub metrics: Option<MetricSet>,
}

#[derive(Clone, Debug)]
pub struct ImageScore {
    pub id: String,
    /// Position in the dataset's listing before sharding: merged parts are put
    /// back in this order, so their sums run as in the whole run.
    pub index: usize,
    pub regions: Vec<RegionScore>,
    /// The pictures written for this image (--error-maps, --report).
    pub pictures: Option<Pictures>,
}

/// Where an image's pictures are: its left view, the error map and the colour
/// map of the prediction (absolute paths, so a merged report finds them).
#[derive(Clone, Debug, PartialEq)]
pub struct Pictures {
    pub left: PathBuf,
    pub error: PathBuf,
    pub color: PathBuf,
}

/// A sample left out of the scores, with the reason.
#[derive(Clone, Debug, PartialEq)]
pub struct Skipped {
    pub index: usize,
    pub id: String,
    pub reason: String,
}

#[derive(Clone, Debug)]
pub struct Report {
    pub dataset: DatasetKind,
    pub protocol: Protocol,
    pub notes: Vec<String>,
    pub images: Vec<ImageScore>,
    pub summary: Vec<(Region, Option<MetricSet>)>,
    /// Samples left out under --skip-missing, in listing order.
    pub skipped: Vec<Skipped>,
    /// Which part of the listing this is (None: all of it).
    pub shard: Option<(usize, usize)>,
    /// Samples in the whole listing, before sharding.
    pub listed: usize,
    /// The resolution the listing found (Middlebury: 1, 2 or 4), which the protocol depends on.
    pub split_factor: u32,
    /// [`crate::datasets::listing_fingerprint`] of the whole listing, before sharding.
    pub listing_fingerprint: String,
    /// The listing's own notes (the warnings about hidden invalid pixels are derived from the summary).
    pub listing_notes: Vec<String>,
}

impl Report {
    /// Images with no ground-truth pixel in the primary region after filtering.
    pub fn without_ground_truth(&self) -> Vec<&str> {
        self.images
            .iter()
            .filter(|im| {
                im.regions
                    .iter()
                    .any(|r| r.region == self.protocol.primary && r.metrics.is_none())
            })
            .map(|im| im.id.as_str())
            .collect()
    }
}

/// Metrics of one region from its accumulators, including the KITTI
/// `*_est` figures and density where the protocol fills invalid pixels.
pub(crate) fn region_metrics(
    acc: &Accum,
    est: Option<&Accum>,
    rule: &PixelRule,
    protocol: &Protocol,
) -> Option<MetricSet> {
    let mut m = metrics::derive(acc, rule, protocol.invalid, protocol.quantiles)?;
    if let Some(est) = est {
        // As the KITTI 2012 devkit scores it: a frame with nothing valid gets 0.
        let zero = protocol.empty_est_scores_zero && est.valid == 0;
        if let Some(e) = metrics::derive(est, rule, InvalidPolicy::Exclude, false) {
            for (k, v) in e {
                if k != "coverage" && k != "rmse" {
                    m.push((format!("{k}_est"), if zero { 0.0 } else { v }));
                }
            }
        }
        m.push((
            "density".into(),
            100.0 * est.valid as f64 / est.total as f64,
        ));
    }
    Some(m)
}

/// Summary of one region over all images, taking each metric from the
/// pooling the protocol prescribes for its kind (errors or rates).
pub fn summarize(images: &[ImageScore], region: Region, protocol: &Protocol) -> Option<MetricSet> {
    let rule = protocol.pixel_rule();
    let scores: Vec<&RegionScore> = images
        .iter()
        .flat_map(|im| im.regions.iter().filter(|r| r.region == region))
        .collect();
    if scores.is_empty() {
        return None;
    }
    let mut total = Accum::new(rule.thresholds.len());
    let mut total_est: Option<Accum> = None;
    for s in &scores {
        total.merge(&s.acc);
        if let Some(e) = &s.est {
            total_est
                .get_or_insert_with(|| Accum::new(rule.thresholds.len()))
                .merge(e);
        }
    }
    let pooled = region_metrics(&total, total_est.as_ref(), &rule, protocol);
    let mean = metrics::mean_over_images(scores.iter().filter_map(|s| s.metrics.as_ref()));
    let template = mean.as_ref().or(pooled.as_ref())?;
    let pick = |key: &str| -> Option<f64> {
        let error = metrics::is_error_metric(key);
        let pooling = if error {
            protocol.error_pooling
        } else {
            protocol.rate_pooling
        };
        let from = match pooling {
            Pooling::Pixel => pooled
                .as_ref()
                .filter(|p| p.iter().any(|(k, _)| k == key))
                .or(mean.as_ref()),
            Pooling::ImageMean => mean.as_ref(),
        };
        from.and_then(|set| set.iter().find(|(k, _)| k == key).map(|(_, v)| *v))
    };
    Some(
        template
            .iter()
            .filter_map(|(k, _)| pick(k).map(|v| (k.clone(), v)))
            .collect(),
    )
}

/// The report of scored images: skipped samples in listing order, the summaries
/// pooled as the protocol says, and the notes. The one place a report is made,
/// for a run and for a merge of parts alike.
#[allow(clippy::too_many_arguments)]
pub fn assemble(
    dataset: DatasetKind,
    protocol: Protocol,
    listing_notes: Vec<String>,
    images: Vec<ImageScore>,
    mut skipped: Vec<Skipped>,
    shard: Option<(usize, usize)>,
    listed: usize,
    split_factor: u32,
    listing_fingerprint: String,
) -> Report {
    skipped.sort_by_key(|s| s.index);
    let summary: Vec<(Region, Option<MetricSet>)> = protocol
        .regions
        .iter()
        .map(|&r| (r, summarize(&images, r, &protocol)))
        .filter(|(_, m)| m.is_some())
        .collect();
    let mut notes = listing_notes.clone();
    notes.extend(hidden_invalid_warnings(&summary, &protocol));
    Report {
        dataset,
        protocol,
        notes,
        images,
        summary,
        skipped,
        shard,
        listed,
        split_factor,
        listing_fingerprint,
        listing_notes,
    }
}

/// A warning for each summary whose epe/bad/d1 leave out pixels without a valid
/// prediction (an all-NaN prediction would otherwise read as d1 = 0): the protocols
/// that count them only in `invalid`, and ETH3D's, which reports `coverage`.
fn hidden_invalid_warnings(
    summary: &[(Region, Option<MetricSet>)],
    protocol: &Protocol,
) -> Vec<String> {
    let get = |m: &MetricSet, k: &str| m.iter().find(|(key, _)| key == k).map(|(_, v)| *v);
    summary
        .iter()
        .filter_map(|(region, m)| {
            let m = m.as_ref()?;
            let missing = match protocol.invalid {
                InvalidPolicy::CountAsBad => get(m, "invalid")?,
                InvalidPolicy::Exclude => 100.0 - get(m, "coverage")?,
                InvalidPolicy::FillBackground => return None,
            };
            (missing > 0.0).then(|| {
                format!(
                    "warning: {}: {missing:.2}% of the ground-truth pixels have no valid prediction; the {} protocol leaves them out of epe, bad and d1 (see {})",
                    region.name(),
                    protocol.name,
                    if protocol.invalid == InvalidPolicy::Exclude { "coverage" } else { "invalid and totbad" }
                )
            })
        })
        .collect()
}
