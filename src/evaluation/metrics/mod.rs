//! Per-pixel error accumulation and the metric definitions of the benchmarks.
//!
//! One mechanism serves every benchmark: a prediction is first *prepared*
//! (resized, clamped, invalid pixels filled or marked, per the protocol),
//! then each region's ground truth is scored pixel by pixel into an
//! [`Accum`], and the accumulators are turned into named metrics either per
//! image or pooled over images.

pub mod kitti;
pub mod middlebury;
pub mod protocol;
pub mod quantile;
pub mod uncertainty;

pub use protocol::{
    threshold_key, D1Rule, InvalidPolicy, PixelRule, Pooling, Protocol, ProtocolName, Region,
};

use crate::io::DisparityMap;

/// Ordered list of named metric values (rates in percent, errors in pixels).
pub type MetricSet = Vec<(String, f64)>;

/// Counts over the ground-truth pixels of one region of one or more images.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Accum {
    /// Ground-truth pixels evaluated.
    pub total: u64,
    /// Of those, pixels whose prediction is valid.
    pub valid: u64,
    /// Sum of |error| and of error^2 over valid pixels.
    pub sum_abs: f64,
    pub sum_sq: f64,
    /// Valid pixels whose error is strictly above each threshold.
    pub bad: Vec<u64>,
    /// Valid pixels that are D1 outliers (per the protocol's rule).
    pub d1: u64,
    /// Background (obj_map == 0) and foreground pixel counts and outliers.
    pub bg_total: u64,
    pub bg_d1: u64,
    pub fg_total: u64,
    pub fg_d1: u64,
    /// Errors of valid pixels, kept only when quantiles are wanted.
    pub errors: Vec<f32>,
}

impl Accum {
    pub fn new(n_thresholds: usize) -> Self {
        Self {
            bad: vec![0; n_thresholds],
            ..Default::default()
        }
    }

    /// Adds the counts of `other` (errors are concatenated).
    pub fn merge(&mut self, other: &Accum) {
        self.total += other.total;
        self.valid += other.valid;
        self.sum_abs += other.sum_abs;
        self.sum_sq += other.sum_sq;
        if self.bad.len() < other.bad.len() {
            self.bad.resize(other.bad.len(), 0);
        }
        for (a, b) in self.bad.iter_mut().zip(&other.bad) {
            *a += b;
        }
        self.d1 += other.d1;
        self.bg_total += other.bg_total;
        self.bg_d1 += other.bg_d1;
        self.fg_total += other.fg_total;
        self.fg_d1 += other.fg_d1;
        self.errors.extend_from_slice(&other.errors);
    }
}

/// A prediction made ready for scoring: values plus which pixels are valid.
#[derive(Clone, Debug)]
pub struct Prepared {
    pub values: DisparityMap,
    pub valid: Vec<bool>,
}

/// Scores every pixel where `gt` is finite (and passes the filter) into an
/// accumulator. `obj_map` splits pixels into background (0) and foreground.
pub fn score(
    gt: &DisparityMap,
    pred: &Prepared,
    obj_map: Option<&[u8]>,
    rule: &PixelRule,
) -> Accum {
    let mut acc = Accum::new(rule.thresholds.len());
    for i in 0..gt.data.len() {
        let g = gt.data[i];
        if !g.is_finite() {
            continue;
        }
        if let Some(m) = rule.gt_max {
            if g.abs() >= m {
                continue;
            }
        }
        acc.total += 1;
        let fg = obj_map.map(|o| o[i] > 0);
        match fg {
            Some(true) => acc.fg_total += 1,
            Some(false) => acc.bg_total += 1,
            None => {}
        }
        if !pred.valid[i] {
            continue;
        }
        acc.valid += 1;
        // f32 arithmetic as in the official C++ evaluators, so boundary
        // cases (e.g. exactly 5%) fall the same way.
        let err = (pred.values.data[i] - g).abs();
        acc.sum_abs += err as f64;
        acc.sum_sq += (err as f64) * (err as f64);
        for (count, &t) in acc.bad.iter_mut().zip(&rule.thresholds) {
            if err > t {
                *count += 1;
            }
        }
        if let Some(d1) = rule.d1 {
            if d1.is_outlier(err, g) {
                acc.d1 += 1;
                match fg {
                    Some(true) => acc.fg_d1 += 1,
                    Some(false) => acc.bg_d1 += 1,
                    None => {}
                }
            }
        }
        if rule.keep_errors {
            acc.errors.push(err);
        }
    }
    acc
}

fn pct(n: u64, d: u64) -> f64 {
    100.0 * n as f64 / d as f64
}

/// Turns an accumulator into named metrics under `policy`. Returns `None`
/// when no ground-truth pixel was evaluated (e.g. all filtered out).
pub fn derive(
    acc: &Accum,
    rule: &PixelRule,
    policy: InvalidPolicy,
    quantiles: bool,
) -> Option<MetricSet> {
    if acc.total == 0 {
        return None;
    }
    let mut m: MetricSet = Vec::new();
    let invalid = acc.total - acc.valid;
    // Error statistics are over valid pixels; rates over the policy's denominator.
    let (epe, rmse) = if acc.valid > 0 {
        (
            acc.sum_abs / acc.valid as f64,
            (acc.sum_sq / acc.valid as f64).sqrt(),
        )
    } else {
        (f64::NAN, f64::NAN)
    };
    m.push(("epe".into(), epe));
    m.push(("rmse".into(), rmse));
    let denom = match policy {
        InvalidPolicy::Exclude => acc.valid,
        _ => acc.total,
    };
    for (i, &t) in rule.labels.iter().enumerate() {
        let v = if denom > 0 {
            pct(acc.bad[i], denom)
        } else {
            f64::NAN
        };
        m.push((threshold_key("bad", t), v));
    }
    if rule.d1.is_some() {
        m.push((
            "d1".into(),
            if denom > 0 {
                pct(acc.d1, denom)
            } else {
                f64::NAN
            },
        ));
        if acc.bg_total + acc.fg_total > 0 {
            m.push((
                "d1_bg".into(),
                if acc.bg_total > 0 {
                    pct(acc.bg_d1, acc.bg_total)
                } else {
                    f64::NAN
                },
            ));
            m.push((
                "d1_fg".into(),
                if acc.fg_total > 0 {
                    pct(acc.fg_d1, acc.fg_total)
                } else {
                    f64::NAN
                },
            ));
        }
    }
    match policy {
        InvalidPolicy::CountAsBad => {
            m.push(("invalid".into(), pct(invalid, acc.total)));
            for (i, &t) in rule.labels.iter().enumerate() {
                m.push((
                    threshold_key("totbad", t),
                    pct(acc.bad[i] + invalid, acc.total),
                ));
            }
        }
        InvalidPolicy::Exclude => m.push(("coverage".into(), pct(acc.valid, acc.total))),
        InvalidPolicy::FillBackground => {}
    }
    if quantiles {
        for (name, q) in quantile::ACCURACY_QUANTILES {
            m.push((name.to_string(), quantile::quantile(&acc.errors, q)));
        }
    }
    Some(m)
}

/// Whether a metric is an error statistic (pooled by the protocol's error
/// pooling) or a rate (pooled by its rate pooling).
pub fn is_error_metric(key: &str) -> bool {
    let key = key.strip_suffix("_est").unwrap_or(key);
    matches!(key, "epe" | "rmse")
        || key.starts_with('a') && key[1..].chars().all(|c| c.is_ascii_digit())
}

/// Whether a metric is one of ETH3D's accuracy quantiles (a50 ... a99), which need each
/// pixel's error rather than the counts.
pub fn is_quantile(key: &str) -> bool {
    key.len() > 1 && key.starts_with('a') && key[1..].chars().all(|c| c.is_ascii_digit())
}

/// Mean of each metric over the images that have it (a NaN value, e.g. D1-fg
/// of an image without foreground, is left out of that metric's mean).
pub fn mean_over_images<'a>(sets: impl Iterator<Item = &'a MetricSet>) -> Option<MetricSet> {
    let mut keys: Vec<String> = Vec::new();
    let mut sums: Vec<(f64, u64)> = Vec::new();
    for set in sets {
        for (k, v) in set {
            let idx = match keys.iter().position(|x| x == k) {
                Some(i) => i,
                None => {
                    keys.push(k.clone());
                    sums.push((0.0, 0));
                    keys.len() - 1
                }
            };
            if v.is_finite() {
                sums[idx].0 += v;
                sums[idx].1 += 1;
            }
        }
    }
    if keys.is_empty() {
        return None;
    }
    Some(
        keys.into_iter()
            .zip(sums)
            .map(|(k, (s, n))| (k, if n > 0 { s / n as f64 } else { f64::NAN }))
            .collect(),
    )
}
