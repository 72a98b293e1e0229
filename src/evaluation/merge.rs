//! Exact merge of the parts of an evaluation split with `eval --shard K/N`.
//!
//! Every result JSON carries, under the key `merge`, what pooling needs beyond
//! the per-image metrics already in `images`: each image's listing position and
//! its raw counts per mask (pixels, valid pixels, error sums, bad and D1 counts,
//! and the KITTI `*_est` counts), the skipped samples' positions, the shard, the
//! size of the whole listing and its notes. Merging puts the images of all parts
//! back in listing order and rebuilds the report with the same code a single run
//! uses (`scores::assemble`), so sums run in the same order and the merged JSON is
//! the unsharded run's, field for field. Per-image quantiles (ETH3D's A50-A99)
//! come from the stored per-image values; their summary is a mean over images.
//! Floats are written with the shortest round-trip form and read back exactly
//! (serde_json's float_roundtrip).

use crate::datasets::DatasetKind;
use crate::evaluation::metrics::{self, Accum, MetricSet, Protocol, ProtocolName, Region};
use crate::evaluation::report::json::FORMAT;
use crate::evaluation::scores::{self, ImageScore, Pictures, RegionScore, Report, Skipped};
use anyhow::{bail, Context, Result};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Largest part file read (a part of 100k images is far below this).
const MAX_PART_BYTES: u64 = 1 << 30;

/// One part, read and checked on its own.
struct Part {
    path: PathBuf,
    dataset: DatasetKind,
    protocol_json: Value,
    protocol: Protocol,
    shard: (usize, usize),
    listed: usize,
    split_factor: u32,
    fingerprint: String,
    listing_notes: Vec<String>,
    images: Vec<ImageScore>,
    skipped: Vec<Skipped>,
}

fn field<'a>(v: &'a Value, key: &str, path: &Path) -> Result<&'a Value> {
    v.get(key)
        .with_context(|| format!("{}: no \"{key}\" field", path.display()))
}

fn as_u64(v: &Value, what: &str, path: &Path) -> Result<u64> {
    v.as_u64()
        .with_context(|| format!("{}: {what} is not a non-negative integer", path.display()))
}

fn as_f64(v: &Value, what: &str, path: &Path) -> Result<f64> {
    v.as_f64()
        .with_context(|| format!("{}: {what} is not a number", path.display()))
}

fn accum_from(v: &Value, path: &Path, what: &str, thresholds: usize) -> Result<Accum> {
    let u = |k: &str| -> Result<u64> { as_u64(field(v, k, path)?, &format!("{what}.{k}"), path) };
    let bad = field(v, "bad", path)?
        .as_array()
        .with_context(|| format!("{}: {what}.bad is not a list", path.display()))?
        .iter()
        .map(|b| as_u64(b, &format!("{what}.bad"), path))
        .collect::<Result<Vec<u64>>>()?;
    let a = Accum {
        total: u("total")?,
        valid: u("valid")?,
        sum_abs: as_f64(field(v, "sum_abs", path)?, &format!("{what}.sum_abs"), path)?,
        sum_sq: as_f64(field(v, "sum_sq", path)?, &format!("{what}.sum_sq"), path)?,
        bad,
        d1: u("d1")?,
        bg_total: u("bg_total")?,
        bg_d1: u("bg_d1")?,
        fg_total: u("fg_total")?,
        fg_d1: u("fg_d1")?,
        errors: Vec::new(),
    };
    // Counts a scorer cannot produce would make rates past 100 % or negative counts.
    // One image has at most MAX_PIXELS pixels, so sums over any number of parts stay far below u64's range.
    let consistent = a.total <= crate::io::limits::MAX_PIXELS
        && a.valid <= a.total
        && a.bad.len() == thresholds
        && a.bad.iter().all(|&b| b <= a.valid)
        && a.d1 <= a.valid
        && a.bg_d1 <= a.bg_total
        && a.fg_d1 <= a.fg_total
        && a.bg_total
            .checked_add(a.fg_total)
            .is_some_and(|t| t <= a.total)
        && a.sum_abs.is_finite()
        && a.sum_sq.is_finite()
        && a.sum_abs >= 0.0
        && a.sum_sq >= 0.0
        && (a.valid > 0 || a.sum_abs == 0.0 && a.sum_sq == 0.0)
        // Cauchy-Schwarz: (sum |e|)^2 <= valid * sum e^2, up to rounding.
        && a.sum_abs * a.sum_abs <= a.valid as f64 * a.sum_sq * (1.0 + 1e-9) + 1e-12;
    if !consistent {
        bail!(
            "{}: {what}: inconsistent counts (edited, or not written by eval)",
            path.display()
        );
    }
    Ok(a)
}

fn metrics_from(v: &Value, path: &Path, what: &str) -> Result<Option<MetricSet>> {
    match v {
        Value::Null => Ok(None),
        Value::Object(m) => m
            .iter()
            .map(|(k, x)| match x {
                Value::Null => Ok((k.clone(), f64::NAN)),
                x => Ok((k.clone(), as_f64(x, &format!("{what}.{k}"), path)?)),
            })
            .collect::<Result<MetricSet>>()
            .map(Some),
        _ => bail!("{}: {what} is not an object of metrics", path.display()),
    }
}

/// The metrics of an image region as the scorer derives them from its counts; the stored
/// values must be exactly these. Values the counts cannot give (ETH3D's quantiles, the
/// spread's AUSE and correlation) are taken as stored.
fn checked_metrics(
    stored: Option<MetricSet>,
    acc: &Accum,
    est: Option<&Accum>,
    protocol: &Protocol,
    path: &Path,
    what: &str,
) -> Result<Option<MetricSet>> {
    let derived = scores::region_metrics(acc, est, &protocol.pixel_rule(), protocol);
    let (Some(stored), Some(derived)) = (&stored, &derived) else {
        if stored.is_some() != derived.is_some() {
            bail!(
                "{}: {what}: metrics do not follow from its counts (edited, or not written by eval)",
                path.display()
            );
        }
        return Ok(None);
    };
    let derived_keys: std::collections::HashMap<&str, f64> =
        derived.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    let same = |a: f64, b: f64| a == b || a.is_nan() && b.is_nan();
    let mut out = Vec::with_capacity(stored.len());
    for (k, v) in stored {
        match derived_keys.get(k.as_str()) {
            // Quantiles need the per-pixel errors, which a part does not carry.
            Some(_) if metrics::is_quantile(k) => out.push((k.clone(), *v)),
            Some(&d) if same(d, *v) => out.push((k.clone(), d)),
            Some(&d) => bail!(
                "{}: {what}: {k} = {v} does not follow from its counts ({d}; edited, or not written by eval)",
                path.display()
            ),
            None => out.push((k.clone(), *v)),
        }
    }
    if let Some((k, _)) = derived
        .iter()
        .find(|(k, _)| !stored.iter().any(|(s, _)| s == k))
    {
        bail!("{}: {what}: no {k}", path.display());
    }
    Ok(Some(out))
}

fn region_named(name: &str, path: &Path) -> Result<Region> {
    match name {
        "all" => Ok(Region::All),
        "noc" => Ok(Region::Noc),
        other => bail!("{}: unknown mask {other:?}", path.display()),
    }
}

fn read_part(path: &Path) -> Result<Part> {
    let len = crate::io::limits::regular_file(path)?;
    if len > MAX_PART_BYTES {
        bail!(
            "{}: {len} bytes is larger than any result part ({} bytes at most)",
            path.display(),
            MAX_PART_BYTES
        );
    }
    let text = crate::io::limits::read_text(path, MAX_PART_BYTES)?;
    let doc: Value = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a JSON result of eval", path.display()))?;
    let m = doc.get("merge").filter(|m| m.is_object()).with_context(|| {
        format!("{}: no \"merge\" data (written by `eval --json` of an older version, or not by eval)", path.display())
    })?;
    let format = as_u64(field(m, "format", path)?, "merge.format", path)?;
    if format != FORMAT {
        bail!(
            "{}: merge data of format {format}; this version reads format {FORMAT}",
            path.display()
        );
    }
    let dataset = DatasetKind::parse(field(&doc, "dataset", path)?.as_str().unwrap_or_default())
        .with_context(|| format!("{}: dataset", path.display()))?;
    let protocol_json = field(&doc, "protocol", path)?.clone();
    let name = field(&protocol_json, "name", path)?
        .as_str()
        .unwrap_or_default();
    let thresholds = field(&protocol_json, "thresholds", path)?
        .as_array()
        .with_context(|| format!("{}: protocol.thresholds is not a list", path.display()))?
        .iter()
        .map(|t| as_f64(t, "protocol.thresholds", path).map(|t| t as f32))
        .collect::<Result<Vec<f32>>>()?;
    let split_factor = u32::try_from(as_u64(
        field(m, "split_factor", path)?,
        "merge.split_factor",
        path,
    )?)
    .ok()
    .with_context(|| format!("{}: merge.split_factor is out of range", path.display()))?;
    let fingerprint = field(m, "listing_fingerprint", path)?
        .as_str()
        .with_context(|| format!("{}: merge.listing_fingerprint is not text", path.display()))?
        .to_string();
    let which =
        ProtocolName::parse(name).with_context(|| format!("{}: protocol", path.display()))?;
    let protocol = Protocol::new(dataset, which, split_factor)
        .with_context(|| format!("{}: protocol", path.display()))?
        .with_thresholds(thresholds);
    if let Some(key) = first_difference(&protocol.describe(), &protocol_json) {
        bail!(
            "{}: its protocol description differs from this version's {} {} protocol at \"{key}\" (written by another version?)",
            path.display(),
            dataset.name(),
            name
        );
    }
    let shard = match field(m, "shard", path)? {
        Value::Null => (0, 1),
        Value::Array(kn) if kn.len() == 2 => (
            as_u64(&kn[0], "merge.shard", path)? as usize,
            as_u64(&kn[1], "merge.shard", path)? as usize,
        ),
        _ => bail!("{}: merge.shard is not [K, N]", path.display()),
    };
    if shard.1 == 0 || shard.0 >= shard.1 {
        bail!(
            "{}: shard {}/{} is not a shard",
            path.display(),
            shard.0,
            shard.1
        );
    }
    let listed = as_u64(field(m, "listed", path)?, "merge.listed", path)? as usize;
    let listing_notes: Vec<String> =
        serde_json::from_value(field(m, "listing_notes", path)?.clone())
            .with_context(|| format!("{}: merge.listing_notes", path.display()))?;

    let shown = field(&doc, "images", path)?
        .as_array()
        .with_context(|| format!("{}: images is not a list", path.display()))?;
    let counted = field(m, "images", path)?
        .as_array()
        .with_context(|| format!("{}: merge.images is not a list", path.display()))?;
    if shown.len() != counted.len() {
        bail!(
            "{}: {} images but merge data for {}",
            path.display(),
            shown.len(),
            counted.len()
        );
    }
    let mut images = Vec::with_capacity(shown.len());
    for (im, c) in shown.iter().zip(counted) {
        let id = field(im, "id", path)?
            .as_str()
            .with_context(|| format!("{}: an image id is not text", path.display()))?;
        let index = as_u64(field(c, "index", path)?, "merge.images.index", path)? as usize;
        if index >= listed || index % shard.1 != shard.0 {
            bail!(
                "{}: image {id} at listing position {index} is not in shard {}/{} of {listed}",
                path.display(),
                shard.0,
                shard.1
            );
        }
        let counts = field(c, "regions", path)?
            .as_object()
            .with_context(|| format!("{}: merge.images.regions", path.display()))?;
        let mut regions = Vec::new();
        for (key, value) in im
            .as_object()
            .into_iter()
            .flatten()
            .filter(|(k, _)| k.as_str() != "id")
        {
            let what = format!("image {id} mask {key}");
            let region = region_named(key, path)?;
            let rc = counts
                .get(key)
                .with_context(|| format!("{}: {what}: no counts", path.display()))?;
            let est = match field(rc, "est", path)? {
                Value::Null => None,
                e => Some(accum_from(
                    e,
                    path,
                    &format!("{what} est"),
                    protocol.thresholds.len(),
                )?),
            };
            regions.push(RegionScore {
                region,
                acc: accum_from(
                    field(rc, "counts", path)?,
                    path,
                    &what,
                    protocol.thresholds.len(),
                )?,
                est,
                metrics: None,
            });
            let r = regions.last_mut().context("a region was just added")?;
            r.metrics = checked_metrics(
                metrics_from(value, path, &what)?,
                &r.acc,
                r.est.as_ref(),
                &protocol,
                path,
                &what,
            )?;
        }
        let pictures = match field(c, "pictures", path)? {
            Value::Null => None,
            p => {
                let get = |k: &str| -> Result<PathBuf> {
                    Ok(PathBuf::from(field(p, k, path)?.as_str().with_context(
                        || format!("{}: pictures.{k}", path.display()),
                    )?))
                };
                Some(Pictures {
                    left: get("left")?,
                    error: get("error")?,
                    color: get("color")?,
                })
            }
        };
        images.push(ImageScore {
            id: id.to_string(),
            index,
            regions,
            pictures,
        });
    }
    let skipped_shown = field(&doc, "skipped", path)?
        .as_array()
        .with_context(|| format!("{}: skipped is not a list", path.display()))?;
    let skipped_at = field(m, "skipped", path)?
        .as_array()
        .with_context(|| format!("{}: merge.skipped is not a list", path.display()))?;
    if skipped_shown.len() != skipped_at.len() {
        bail!(
            "{}: {} skipped samples but merge data for {}",
            path.display(),
            skipped_shown.len(),
            skipped_at.len()
        );
    }
    let mut skipped = Vec::new();
    for (s, at) in skipped_shown.iter().zip(skipped_at) {
        let text = |k: &str| field(s, k, path).map(|v| v.as_str().unwrap_or_default().to_string());
        let index = as_u64(at, "merge.skipped", path)? as usize;
        let id = text("id")?;
        if index >= listed || index % shard.1 != shard.0 {
            bail!(
                "{}: skipped sample {id} at listing position {index} is not in shard {}/{} of {listed}",
                path.display(),
                shard.0,
                shard.1
            );
        }
        skipped.push(Skipped {
            index,
            id,
            reason: text("reason")?,
        });
    }
    Ok(Part {
        path: path.to_path_buf(),
        dataset,
        protocol_json,
        protocol,
        shard,
        listed,
        split_factor,
        fingerprint,
        listing_notes,
        images,
        skipped,
    })
}

/// The first key (dotted path) at which two JSON values differ, if any.
fn first_difference(a: &Value, b: &Value) -> Option<String> {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for k in x.keys().chain(y.keys()) {
                match (x.get(k), y.get(k)) {
                    (Some(va), Some(vb)) => {
                        if let Some(inner) = first_difference(va, vb) {
                            return Some(if inner.is_empty() {
                                k.clone()
                            } else {
                                format!("{k}.{inner}")
                            });
                        }
                    }
                    _ => return Some(k.clone()),
                }
            }
            None
        }
        _ if a == b => None,
        _ => Some(String::new()),
    }
}

/// Each listing position and each id is one sample of one part: scored or skipped, once.
fn check_one_sample_each(parts: &[Part]) -> Result<()> {
    let mut at: Vec<(usize, &str, &Path)> = parts
        .iter()
        .flat_map(|p| {
            let scored = p.images.iter().map(|im| (im.index, im.id.as_str()));
            let skipped = p.skipped.iter().map(|s| (s.index, s.id.as_str()));
            scored
                .chain(skipped)
                .map(|(i, id)| (i, id, p.path.as_path()))
        })
        .collect();
    at.sort_unstable_by_key(|&(i, _, _)| i);
    if let Some(w) = at.windows(2).find(|w| w[0].0 == w[1].0) {
        bail!(
            "{}: samples {} ({}) and {} share listing position {} (edited, or not written by eval)",
            w[1].2.display(),
            w[0].1,
            w[0].2.display(),
            w[1].1,
            w[0].0
        );
    }
    at.sort_unstable_by_key(|&(_, id, _)| id);
    if let Some(w) = at.windows(2).find(|w| w[0].1 == w[1].1) {
        bail!(
            "{}: sample {} appears twice (also in {}; edited, or not written by eval)",
            w[1].2.display(),
            w[0].1,
            w[0].2.display()
        );
    }
    Ok(())
}

/// Merges the parts at `paths` into the report the unsharded run gives.
pub fn merge(paths: &[PathBuf]) -> Result<Report> {
    if paths.is_empty() {
        bail!("--merge needs at least one part");
    }
    let parts: Vec<Part> = paths.iter().map(|p| read_part(p)).collect::<Result<_>>()?;
    let first = &parts[0];
    let n = first.shard.1;
    let mut owner: BTreeMap<usize, &Path> = BTreeMap::new();
    for p in &parts {
        let (a, b) = (first.path.display(), p.path.display());
        if p.dataset != first.dataset {
            bail!(
                "{b} is a {} result, {a} a {} one: parts of different datasets",
                p.dataset.name(),
                first.dataset.name()
            );
        }
        if let Some(key) = first_difference(&p.protocol_json, &first.protocol_json) {
            bail!("{b} and {a} differ in their protocol at \"{key}\" (protocol or thresholds): parts of different runs");
        }
        if p.shard.1 != n {
            bail!(
                "{b} is shard {}/{}, {a} shard {}/{n}: parts of runs split differently",
                p.shard.0,
                p.shard.1,
                first.shard.0
            );
        }
        if p.listed != first.listed
            || p.split_factor != first.split_factor
            || p.fingerprint != first.fingerprint
            || p.listing_notes != first.listing_notes
        {
            bail!("{b} and {a} were made from different listings ({} and {} samples): parts of different datasets", p.listed, first.listed);
        }
        if let Some(other) = owner.insert(p.shard.0, &p.path) {
            bail!(
                "{} and {b} are both shard {}/{n}: overlapping parts",
                other.display(),
                p.shard.0
            );
        }
    }
    if owner.len() < n {
        // N comes from the files: name a few missing shards, never list them all.
        let missing: Vec<String> = (0..n)
            .filter(|k| !owner.contains_key(k))
            .take(8)
            .map(|k| format!("{k}/{n}"))
            .collect();
        let more = if n - owner.len() > missing.len() {
            format!(" and {} more", n - owner.len() - missing.len())
        } else {
            String::new()
        };
        bail!(
            "shard(s) {}{more} missing: give every part of the run",
            missing.join(", ")
        );
    }
    let protocol = first.protocol.clone();
    let (dataset, listed, split_factor, notes) = (
        first.dataset,
        first.listed,
        first.split_factor,
        first.listing_notes.clone(),
    );
    let first_fingerprint = first.fingerprint.clone();
    check_one_sample_each(&parts)?;
    let mut images: Vec<ImageScore> = Vec::new();
    let mut skipped: Vec<Skipped> = Vec::new();
    for p in parts {
        images.extend(p.images);
        skipped.extend(p.skipped);
    }
    images.sort_by_key(|im| im.index);
    if images.is_empty() {
        bail!("the parts hold no scored image");
    }
    Ok(scores::assemble(
        dataset,
        protocol,
        notes,
        images,
        skipped,
        None,
        listed,
        split_factor,
        first_fingerprint,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::report::json::accum_json;
    use serde_json::json;

    #[test]
    fn differences_are_named_by_path() {
        let a = json!({"name": "official", "pooling": {"errors": "pixel", "rates": "pixel"}});
        let b = json!({"name": "official", "pooling": {"errors": "pixel", "rates": "image-mean"}});
        assert_eq!(first_difference(&a, &b).as_deref(), Some("pooling.rates"));
        assert_eq!(first_difference(&a, &a), None);
        assert_eq!(
            first_difference(&a, &json!({"name": "official"})).as_deref(),
            Some("pooling")
        );
    }

    #[test]
    fn counts_round_trip_exactly() {
        let a = Accum {
            total: 7,
            valid: 5,
            sum_abs: 0.1 + 0.2,
            sum_sq: 1.0 / 3.0,
            bad: vec![1, 2],
            d1: 1,
            bg_total: 4,
            bg_d1: 1,
            fg_total: 3,
            fg_d1: 0,
            errors: vec![],
        };
        let text = serde_json::to_string(&accum_json(&a)).unwrap();
        let back = accum_from(
            &serde_json::from_str(&text).unwrap(),
            Path::new("x"),
            "t",
            2,
        )
        .unwrap();
        assert!(
            accum_from(
                &serde_json::from_str(&text).unwrap(),
                Path::new("x"),
                "t",
                3
            )
            .is_err(),
            "a count per threshold"
        );
        assert_eq!(back, a);
    }
}
