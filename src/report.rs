//! Presenting an evaluation: a table for people, JSON and CSV for scripts.

use crate::eval::Report;
use crate::metrics::MetricSet;
use serde_json::{json, Map, Value};

fn number(v: f64) -> Value {
    // JSON has no NaN or infinity: an undefined metric is null.
    if v.is_finite() {
        json!(v)
    } else {
        Value::Null
    }
}

fn metric_object(m: &Option<MetricSet>) -> Value {
    match m {
        None => Value::Null,
        Some(set) => Value::Object(set.iter().map(|(k, v)| (k.clone(), number(*v))).collect::<Map<_, _>>()),
    }
}

/// The JSON document described in README.md ("Results schema").
pub fn to_json(report: &Report) -> Value {
    let summary: Map<String, Value> =
        report.summary.iter().map(|(r, m)| (r.name().to_string(), metric_object(m))).collect();
    let images: Vec<Value> = report
        .images
        .iter()
        .map(|im| {
            let mut o = Map::new();
            o.insert("id".into(), json!(im.id));
            for r in &im.regions {
                o.insert(r.region.name().into(), metric_object(&r.metrics));
            }
            Value::Object(o)
        })
        .collect();
    let skipped: Vec<Value> = report.skipped.iter().map(|s| json!({"id": s.id, "reason": s.reason})).collect();
    json!({
        "dataset": report.dataset.name(),
        "protocol": report.protocol.describe(),
        "notes": report.notes,
        "count": report.images.len(),
        "skipped": skipped,
        "without_ground_truth": report.without_ground_truth(),
        "summary": summary,
        "images": images,
        "merge": crate::merge::merge_data(report),
    })
}

/// The metric keys of `sets`, each once, in the order they first appear: the columns
/// of a table over several metric sets.
pub fn metric_keys<'a>(sets: impl IntoIterator<Item = &'a MetricSet>) -> Vec<String> {
    let mut keys: Vec<String> = Vec::new();
    for (k, _) in sets.into_iter().flatten() {
        if !keys.contains(k) {
            keys.push(k.clone());
        }
    }
    keys
}

/// One row per image and region; columns are the union of metric keys.
pub fn to_csv(report: &Report) -> String {
    let keys = metric_keys(report.images.iter().flat_map(|im| im.regions.iter().filter_map(|r| r.metrics.as_ref())));
    let mut out = String::from("id,mask");
    for k in &keys {
        out.push(',');
        out.push_str(k);
    }
    out.push('\n');
    for im in &report.images {
        for r in &im.regions {
            out.push_str(&csv_field(&im.id));
            out.push(',');
            out.push_str(r.region.name());
            for k in &keys {
                out.push(',');
                if let Some(v) = r.metrics.iter().flatten().find(|(kk, _)| kk == k).map(|(_, v)| *v) {
                    if v.is_finite() {
                        out.push_str(&format!("{v}"));
                    }
                }
            }
            out.push('\n');
        }
    }
    out
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// A summary table: one row per mask, one column per metric.
pub fn to_table(report: &Report) -> String {
    let p = &report.protocol;
    let mut out = format!(
        "{} | protocol {} ({}) | {} images",
        report.dataset.name(),
        p.name,
        if p.reproduces.is_empty() { "-" } else { &p.reproduces },
        report.images.len()
    );
    if !report.skipped.is_empty() {
        out.push_str(&format!(", {} skipped", report.skipped.len()));
    }
    if let Some((k, n)) = report.shard {
        out.push_str(&format!(" | shard {k}/{n} of {} listed", report.listed));
    }
    out.push('\n');
    for n in &report.notes {
        out.push_str(&format!("  {n}\n"));
    }
    let keys = metric_keys(report.summary.iter().filter_map(|(_, m)| m.as_ref()));
    let width = keys.iter().map(|k| k.len().max(8)).collect::<Vec<_>>();
    out.push_str(&format!("{:<5}", "mask"));
    for (k, w) in keys.iter().zip(&width) {
        out.push_str(&format!(" {:>w$}", k, w = w));
    }
    out.push('\n');
    for (region, m) in &report.summary {
        let marker = if *region == p.primary { "*" } else { "" };
        out.push_str(&format!("{:<5}", format!("{}{marker}", region.name())));
        for (k, w) in keys.iter().zip(&width) {
            let v = m.iter().flatten().find(|(kk, _)| kk == k).map(|(_, v)| *v);
            let cell = match v {
                Some(v) if v.is_finite() => format!("{v:.4}"),
                Some(_) => "n/a".to_string(),
                None => "".to_string(),
            };
            out.push_str(&format!(" {:>w$}", cell, w = w));
        }
        out.push('\n');
    }
    out.push_str(&format!(
        "(* = the protocol's published mask; pooling: errors {}, rates {}; rates in %, errors in px)\n",
        p.error_pooling.name(),
        p.rate_pooling.name()
    ));
    let no_gt = report.without_ground_truth();
    if !no_gt.is_empty() {
        out.push_str(&format!("{} image(s) without ground truth after filtering, left out of the means\n", no_gt.len()));
    }
    out
}
