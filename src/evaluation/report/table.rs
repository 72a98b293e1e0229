//! The summary table printed for people.

use super::metric_keys;
use crate::evaluation::scores::Report;

/// A summary table: one row per mask, one column per metric.
pub fn to_table(report: &Report) -> String {
    let p = &report.protocol;
    let mut out = format!(
        "{} | protocol {} ({}) | {} images",
        report.dataset.name(),
        p.name,
        if p.reproduces.is_empty() {
            "-"
        } else {
            &p.reproduces
        },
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
    if p.threshold_divisor != 1.0 {
        // A Q-resolution bad_2.0 is a 0.5 px test at Q: say so where the figure is read.
        out.push_str(&format!(
            "(thresholds in full-resolution pixels: bad_T counts errors above T/{} px at this split's resolution)\n",
            p.threshold_divisor
        ));
    }
    let no_gt = report.without_ground_truth();
    if !no_gt.is_empty() {
        out.push_str(&format!(
            "{} image(s) without ground truth after filtering, left out of the means\n",
            no_gt.len()
        ));
    }
    out
}
