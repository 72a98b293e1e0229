//! The CSV result: one row per image and mask.

use super::metric_keys;
use crate::evaluation::scores::Report;

/// One row per image and region; columns are the union of metric keys.
pub fn to_csv(report: &Report) -> String {
    let keys = metric_keys(
        report
            .images
            .iter()
            .flat_map(|im| im.regions.iter().filter_map(|r| r.metrics.as_ref())),
    );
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
                if let Some(v) = r
                    .metrics
                    .iter()
                    .flatten()
                    .find(|(kk, _)| kk == k)
                    .map(|(_, v)| *v)
                {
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
