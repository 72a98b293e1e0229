//! The JSON result (docs/results-schema.md), including the raw counts `eval --merge` reads.

use crate::evaluation::metrics::{Accum, MetricSet};
use crate::evaluation::scores::Report;
use serde_json::{json, Map, Value};

/// Version of the `merge` data; parts of another version are refused.
pub const FORMAT: u64 = 2;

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
        Some(set) => Value::Object(
            set.iter()
                .map(|(k, v)| (k.clone(), number(*v)))
                .collect::<Map<_, _>>(),
        ),
    }
}

/// The JSON document described in docs/results-schema.md.
pub fn to_json(report: &Report) -> Value {
    let summary: Map<String, Value> = report
        .summary
        .iter()
        .map(|(r, m)| (r.name().to_string(), metric_object(m)))
        .collect();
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
    let skipped: Vec<Value> = report
        .skipped
        .iter()
        .map(|s| json!({"id": s.id, "reason": s.reason}))
        .collect();
    json!({
        "dataset": report.dataset.name(),
        "protocol": report.protocol.describe(),
        "notes": report.notes,
        "count": report.images.len(),
        "skipped": skipped,
        "without_ground_truth": report.without_ground_truth(),
        "summary": summary,
        "images": images,
        "merge": merge_data(report),
    })
}

pub(crate) fn accum_json(a: &Accum) -> Value {
    json!({
        "total": a.total, "valid": a.valid, "sum_abs": a.sum_abs, "sum_sq": a.sum_sq,
        "bad": a.bad, "d1": a.d1,
        "bg_total": a.bg_total, "bg_d1": a.bg_d1, "fg_total": a.fg_total, "fg_d1": a.fg_d1,
    })
}

/// The `merge` object of a report's JSON.
pub fn merge_data(report: &Report) -> Value {
    let images: Vec<Value> = report
        .images
        .iter()
        .map(|im| {
            let regions: Map<String, Value> = im
                .regions
                .iter()
                .map(|r| {
                    let est = r.est.as_ref().map(accum_json).unwrap_or(Value::Null);
                    (
                        r.region.name().to_string(),
                        json!({"counts": accum_json(&r.acc), "est": est}),
                    )
                })
                .collect();
            let pictures = match &im.pictures {
                Some(p) => json!({"left": p.left, "error": p.error, "color": p.color}),
                None => Value::Null,
            };
            json!({"index": im.index, "regions": regions, "pictures": pictures})
        })
        .collect();
    json!({
        "format": FORMAT,
        "shard": report.shard.map(|(k, n)| json!([k, n])).unwrap_or(Value::Null),
        "listed": report.listed,
        "split_factor": report.split_factor,
        "listing_fingerprint": report.listing_fingerprint,
        "listing_notes": report.listing_notes,
        "images": images,
        "skipped": report.skipped.iter().map(|s| s.index).collect::<Vec<_>>(),
    })
}
