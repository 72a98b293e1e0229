//! `eval --report DIR`: a static HTML page to look at a run.
//!
//! DIR/index.html is self-contained (inline CSS, no script, no network); the
//! thumbnails it shows are files in DIR/thumbs/, each linking to the full-size
//! picture (the error map and prediction colour map written by the run, and the
//! dataset's left image) by a relative path. Rows are the images, worst first by
//! the protocol's headline metric on its published mask.

use super::metric_keys;
use crate::evaluation::error_map::{self, Rgb};
use crate::evaluation::metrics::Region;
use crate::evaluation::scores::{ImageScore, RegionScore, Report};
use anyhow::{Context, Result};
use rayon::prelude::*;
use std::fmt::Write as _;
use std::path::{Component, Path, PathBuf};

/// Width of the thumbnails, in pixels.
const THUMB_WIDTH: usize = 200;

const KINDS: [&str; 3] = ["left", "color", "error"];

fn thumb_path(dir: &Path, id: &str, kind: &str) -> Result<PathBuf> {
    crate::outputs::plan::output_path(&dir.join("thumbs"), id, &format!(".{kind}.png"))
}

/// Every file the report of these sample ids writes.
pub fn planned_files(dir: &Path, ids: &[&str]) -> Result<Vec<PathBuf>> {
    let mut files = vec![dir.join("index.html")];
    for id in ids {
        for kind in KINDS {
            files.push(thumb_path(dir, id, kind)?);
        }
    }
    Ok(files)
}

/// Writes the thumbnails and DIR/index.html. Returns how many images had pictures.
pub fn write(report: &Report, dir: &Path) -> Result<usize> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{}: cannot create the report folder", dir.display()))?;
    let with_pictures: Vec<bool> = report
        .images
        .par_iter()
        .map(|im| write_thumbnails(im, dir))
        .collect::<Result<_>>()?;
    let html = page(report, dir, &with_pictures)?;
    crate::io::atomic::write_bytes_atomic(&dir.join("index.html"), html.as_bytes())?;
    Ok(with_pictures.iter().filter(|&&b| b).count())
}

/// Thumbnails of an image's pictures; false when it has none (e.g. a merged
/// part scored without --error-maps, or pictures since moved).
fn write_thumbnails(im: &ImageScore, dir: &Path) -> Result<bool> {
    let Some(p) = &im.pictures else {
        return Ok(false);
    };
    if !(p.left.is_file() && p.error.is_file() && p.color.is_file()) {
        return Ok(false);
    }
    for (kind, src) in KINDS.iter().zip([&p.left, &p.color, &p.error]) {
        let full: Rgb = error_map::read_png(src)?;
        error_map::write_png(
            &thumb_path(dir, &im.id, kind)?,
            &error_map::shrink(&full, THUMB_WIDTH),
        )?;
    }
    Ok(true)
}

/// `target` relative to the folder `base`, as a URL path (segments percent-encoded).
fn link(base: &Path, target: &Path) -> String {
    let abs = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let (base, target) = (abs(base), abs(target));
    let b: Vec<Component> = base.components().collect();
    let t: Vec<Component> = target.components().collect();
    let common = b.iter().zip(&t).take_while(|(x, y)| x == y).count();
    let mut parts: Vec<String> = vec!["..".into(); b.len() - common];
    parts.extend(
        t[common..]
            .iter()
            .map(|c| percent_encode(&c.as_os_str().to_string_lossy())),
    );
    parts.join("/")
}

fn percent_encode(s: &str) -> String {
    let mut out = String::new();
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~".contains(&b) {
            out.push(b as char);
        } else {
            let _ = write!(out, "%{b:02X}");
        }
    }
    out
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn cell(v: Option<f64>) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.3}"),
        Some(_) => "n/a".into(),
        None => String::new(),
    }
}

const STYLE: &str = "body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}\
h1{font-size:1.4em}table{border-collapse:collapse;margin:0.5em 0 1.5em}\
td,th{border:1px solid #ccc;padding:3px 7px;text-align:right;font-size:0.9em}\
th{background:#f0f0f0}td.id{text-align:left;font-family:monospace}\
td.pic{padding:2px}td.pic img{display:block;width:200px}\
.notes{color:#a33}dl{display:grid;grid-template-columns:max-content auto;gap:2px 12px;font-size:0.9em}\
dt{font-weight:600}dd{margin:0}.scale span{display:inline-block;padding:2px 6px;font-size:0.8em}";

fn page(report: &Report, dir: &Path, with_pictures: &[bool]) -> Result<String> {
    let p = &report.protocol;
    let mut h = String::new();
    let title = format!(
        "{} · protocol {} · {} images",
        report.dataset.name(),
        p.name,
        report.images.len()
    );
    let _ = write!(h, "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title><style>{STYLE}</style></head><body>\n", escape(&title));
    let _ = writeln!(h, "<h1>{}</h1>", escape(&title));
    if !report.skipped.is_empty() {
        let _ = writeln!(h, "<p>{} sample(s) skipped.</p>", report.skipped.len());
    }
    if !report.notes.is_empty() {
        let _ = writeln!(h, "<ul class=\"notes\">");
        for n in &report.notes {
            let _ = writeln!(h, "<li>{}</li>", escape(n));
        }
        let _ = writeln!(h, "</ul>");
    }
    // Summary: one row per mask.
    let keys = metric_keys(report.summary.iter().filter_map(|(_, m)| m.as_ref()));
    let _ = writeln!(h, "<h2>Summary</h2><table><tr><th>mask</th>");
    for k in &keys {
        let _ = write!(h, "<th>{}</th>", escape(k));
    }
    let _ = writeln!(h, "</tr>");
    for (region, m) in &report.summary {
        let marker = if *region == p.primary {
            " (published)"
        } else {
            ""
        };
        let _ = write!(h, "<tr><td class=\"id\">{}{marker}</td>", region.name());
        for k in &keys {
            let v = m.iter().flatten().find(|(kk, _)| kk == k).map(|(_, v)| *v);
            let _ = write!(h, "<td>{}</td>", cell(v));
        }
        let _ = writeln!(h, "</tr>");
    }
    let _ = writeln!(
        h,
        "</table><p>Pooling: errors {}, rates {}; rates in %, errors in px.</p>",
        p.error_pooling.name(),
        p.rate_pooling.name()
    );

    // Images, worst first.
    fn primary_of(im: &ImageScore, region: Region) -> Option<&RegionScore> {
        im.regions
            .iter()
            .find(|r| r.region == region)
            .or(im.regions.first())
    }
    let region = p.primary;
    let headline = |im: &ImageScore| -> f64 {
        primary_of(im, region)
            .and_then(|r| r.metrics.as_ref())
            .and_then(|m| m.iter().find(|(k, _)| *k == p.headline).map(|(_, v)| *v))
            .filter(|v| v.is_finite())
            .unwrap_or(f64::NEG_INFINITY)
    };
    let mut order: Vec<usize> = (0..report.images.len()).collect();
    order.sort_by(|&a, &b| headline(&report.images[b]).total_cmp(&headline(&report.images[a])));
    let image_keys = metric_keys(
        report
            .images
            .iter()
            .filter_map(|im| primary_of(im, region).and_then(|r| r.metrics.as_ref())),
    );
    let mask_name = report
        .images
        .first()
        .and_then(|im| primary_of(im, region))
        .map_or(Region::All, |r| r.region)
        .name();
    let _ = writeln!(
        h,
        "<h2>Images, worst first by {} ({mask_name})</h2>\n<p class=\"scale\">Error map (KITTI devkit colours, error relative to the 3 px / 5 % rule; dark: no ground truth, half bright: occluded, grey: no valid prediction): {}</p>",
        escape(&p.headline),
        legend()
    );
    let _ = write!(
        h,
        "<table><tr><th>#</th><th>id</th><th>left</th><th>prediction</th><th>error</th>"
    );
    for k in &image_keys {
        let _ = write!(h, "<th>{}</th>", escape(k));
    }
    let _ = writeln!(h, "</tr>");
    for (rank, &i) in order.iter().enumerate() {
        let im = &report.images[i];
        let _ = write!(
            h,
            "<tr><td>{}</td><td class=\"id\">{}</td>",
            rank + 1,
            escape(&im.id)
        );
        match (&im.pictures, with_pictures[i]) {
            (Some(pics), true) => {
                for (kind, full) in KINDS.iter().zip([&pics.left, &pics.color, &pics.error]) {
                    let thumb = link(dir, &thumb_path(dir, &im.id, kind)?);
                    let _ = write!(
                        h,
                        "<td class=\"pic\"><a href=\"{}\"><img src=\"{}\" alt=\"{kind} of {}\" loading=\"lazy\"></a></td>",
                        escape(&link(dir, full)),
                        escape(&thumb),
                        escape(&im.id)
                    );
                }
            }
            _ => {
                let _ = write!(h, "<td colspan=\"3\">no pictures</td>");
            }
        }
        let m = primary_of(im, region).and_then(|r| r.metrics.as_ref());
        for k in &image_keys {
            let v = m.and_then(|m| m.iter().find(|(kk, _)| kk == k).map(|(_, v)| *v));
            let _ = write!(h, "<td>{}</td>", cell(v));
        }
        let _ = writeln!(h, "</tr>");
    }
    let _ = writeln!(h, "</table>");
    // The protocol, as stored in the JSON.
    let _ = writeln!(h, "<h2>Protocol</h2><dl>");
    if let serde_json::Value::Object(m) = p.describe() {
        for (k, v) in m {
            let text = match v {
                serde_json::Value::String(s) => s,
                serde_json::Value::Null => "none".into(),
                other => other.to_string(),
            };
            let _ = writeln!(h, "<dt>{}</dt><dd>{}</dd>", escape(&k), escape(&text));
        }
    }
    let _ = writeln!(h, "</dl>");

    let _ = writeln!(
        h,
        "<p>Written by stereoflow {}.</p></body></html>",
        env!("CARGO_PKG_VERSION")
    );
    Ok(h)
}

/// The error scale as coloured boxes, each labelled with its lower bound.
fn legend() -> String {
    let bins = [
        ("0", [49, 54, 149]),
        ("1/16", [69, 117, 180]),
        ("1/8", [116, 173, 209]),
        ("1/4", [171, 217, 233]),
        ("1/2", [224, 243, 248]),
        ("1", [254, 224, 144]),
        ("2", [253, 174, 97]),
        ("4", [244, 109, 67]),
        ("8", [215, 48, 39]),
        ("16+", [165, 0, 38]),
    ];
    bins.iter()
        .enumerate()
        .map(|(i, (label, [r, g, b]))| {
            let fg = if !(3..=7).contains(&i) {
                "#fff"
            } else {
                "#000"
            };
            format!("<span style=\"background:rgb({r},{g},{b});color:{fg}\">{label}</span>")
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn links_are_relative_and_encoded() {
        assert_eq!(
            link(Path::new("/r/report"), Path::new("/r/report/thumbs/a.png")),
            "thumbs/a.png"
        );
        assert_eq!(
            link(Path::new("/r/report"), Path::new("/data/kitti/x y#1.png")),
            "../../data/kitti/x%20y%231.png"
        );
    }
}
