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

/// A text cell. One that a spreadsheet would run as a formula (starting with `=`, `+`, `-`,
/// `@`, a tab or a carriage return) gets a leading `'`, which spreadsheets show as text.
fn csv_field(s: &str) -> String {
    let s = if s.starts_with(['=', '+', '-', '@', '\t', '\r']) {
        format!("'{s}")
    } else {
        s.to_string()
    };
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::csv_field;

    #[test]
    fn text_cells_are_never_formulas() {
        assert_eq!(csv_field("training/000000_10"), "training/000000_10");
        assert_eq!(csv_field("=HYPERLINK(\"x\")"), "\"'=HYPERLINK(\"\"x\"\")\"");
        assert_eq!(csv_field("+1"), "'+1");
        assert_eq!(csv_field("-2"), "'-2");
        assert_eq!(csv_field("@SUM(A1)"), "'@SUM(A1)");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
    }
}
