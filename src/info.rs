//! `stereoflow info`: what a file or a dataset folder holds.

use crate::datasets::{self, DatasetKind, DatasetSpec};
use crate::io;
use anyhow::{bail, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

fn describe_safetensors(path: &Path) -> Result<String> {
    let h = crate::weights::manifest::read_safetensors_header(path)?;
    let mut out = String::new();
    // The header check bounds every tensor by the file's size, so these sums cannot overflow.
    let params: u64 = h
        .tensors
        .values()
        .map(|(_, s)| crate::io::limits::checked_product(s).unwrap_or(u64::MAX))
        .fold(0, u64::saturating_add);
    let mut dtypes: BTreeMap<&str, usize> = BTreeMap::new();
    for (d, _) in h.tensors.values() {
        *dtypes.entry(d.as_str()).or_default() += 1;
    }
    writeln!(out, "{}: safetensors weights", path.display())?;
    writeln!(out, "  tensors:    {}", h.tensors.len())?;
    writeln!(out, "  parameters: {params}")?;
    writeln!(out, "  data:       {:.2} MB", h.data_bytes as f64 / 1e6)?;
    writeln!(
        out,
        "  dtypes:     {}",
        dtypes
            .iter()
            .map(|(d, n)| format!("{d} x{n}"))
            .collect::<Vec<_>>()
            .join(", ")
    )?;
    match h.metadata.get("config") {
        Some(cfg) => {
            let name = serde_json::from_str::<serde_json::Value>(cfg)
                .ok()
                .and_then(|v| v.get("name").and_then(|n| n.as_str()).map(String::from))
                .unwrap_or_else(|| "(unnamed)".into());
            writeln!(out, "  config:     {name}")?;
        }
        None => writeln!(
            out,
            "  config:     none stored (not converted by stereoflow)"
        )?,
    }
    for (k, v) in h.metadata.iter().filter(|(k, _)| k.as_str() != "config") {
        writeln!(out, "  meta {k}: {}", summarized(v))?;
    }
    Ok(out)
}

/// A metadata value as one short line: a JSON object of many entries (the provenance of
/// every tensor) becomes its entry count and how often each value occurs.
fn summarized(value: &str) -> String {
    let Ok(serde_json::Value::Object(map)) = serde_json::from_str::<serde_json::Value>(value)
    else {
        return value.to_string();
    };
    if map.len() <= 8 {
        return value.to_string();
    }
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for v in map.values() {
        let shown = v.as_str().map_or_else(|| v.to_string(), String::from);
        *counts.entry(shown).or_default() += 1;
    }
    let parts: Vec<String> = counts.iter().map(|(v, n)| format!("{v} x{n}")).collect();
    format!("{} entries: {}", map.len(), parts.join(", "))
}

/// What a map file holds, from the name `infer` gives it: `<id>.depth.<ext>` is depth in
/// metres, `<id>.std.<ext>` the spread of samples, anything else a disparity.
fn map_kind(path: &Path) -> (&'static str, &'static str) {
    let stem = path.file_stem().unwrap_or_default().to_string_lossy();
    if stem.ends_with(".depth") {
        ("depth map", "m")
    } else if stem.ends_with(".std") {
        ("spread map (std over samples)", "px")
    } else {
        ("disparity map", "px")
    }
}

/// A PLY point cloud: its header, and for the layout `infer` writes the depth range.
fn describe_ply(path: &Path) -> Result<String> {
    let len = crate::io::limits::regular_file(path)?;
    let bytes =
        crate::io::limits::read_file(path, len.min(crate::io::limits::MAX_PIXELS * 15 + 4096))?;
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .filter(|_| bytes.starts_with(b"ply\n"))
        .ok_or_else(|| {
            anyhow::anyhow!("{}: not a PLY file (no ply ... end_header)", path.display())
        })?;
    let header = String::from_utf8_lossy(&bytes[..end]);
    let mut out = String::new();
    let format = header
        .lines()
        .find_map(|l| l.strip_prefix("format "))
        .unwrap_or("unknown");
    let vertices: u64 = header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or(0);
    let props: Vec<&str> = header
        .lines()
        .filter_map(|l| l.strip_prefix("property "))
        .collect();
    writeln!(out, "{}: point cloud (PLY, {format})", path.display())?;
    writeln!(out, "  vertices:   {vertices}")?;
    writeln!(out, "  properties: {}", props.join(", "))?;
    let ours = [
        "float x",
        "float y",
        "float z",
        "uchar red",
        "uchar green",
        "uchar blue",
    ];
    let body = &bytes[end + 11..];
    if format.starts_with("binary_little_endian") && props == ours {
        if body.len() as u64 != vertices * 15 {
            bail!(
                "{}: {} bytes of vertex data for {vertices} vertices of 15 bytes (truncated?)",
                path.display(),
                body.len()
            );
        }
        let z = body
            .chunks_exact(15)
            .map(|v| f32::from_le_bytes([v[8], v[9], v[10], v[11]]));
        let (lo, hi) = z.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), z| {
            (a.min(z), b.max(z))
        });
        if vertices > 0 {
            writeln!(out, "  depth (z):  {lo} .. {hi} m")?;
        }
    }
    Ok(out)
}

fn describe_disparity(path: &Path) -> Result<String> {
    let m = io::read_disparity(path)?;
    let finite: Vec<f32> = m.data.iter().copied().filter(|v| v.is_finite()).collect();
    let (kind, unit) = map_kind(path);
    let mut out = format!("{}: {kind} {}x{}\n", path.display(), m.width, m.height);
    writeln!(out, "  finite pixels: {} of {}", finite.len(), m.data.len())?;
    if !finite.is_empty() {
        let min = finite.iter().copied().fold(f32::INFINITY, f32::min);
        let max = finite.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mean = finite.iter().map(|&v| v as f64).sum::<f64>() / finite.len() as f64;
        writeln!(out, "  range: {min} .. {max} {unit}, mean {mean:.4}")?;
    }
    Ok(out)
}

fn describe_dataset(path: &Path, kind: Option<DatasetKind>, spec: &DatasetSpec) -> Result<String> {
    let mut spec = spec.clone();
    spec.root = path.to_path_buf();
    let kinds: Vec<DatasetKind> = match kind {
        Some(k) => vec![k],
        None => vec![
            DatasetKind::Kitti2015,
            DatasetKind::Kitti2012,
            DatasetKind::Middlebury,
            DatasetKind::Eth3d,
            DatasetKind::SceneFlow,
        ],
    };
    let mut last_err = None;
    for k in kinds {
        match datasets::list(k, &spec) {
            Ok(listing) => {
                let missing = listing
                    .samples
                    .iter()
                    .filter(|s| s.first_missing_file().is_some())
                    .count();
                let mut out = format!(
                    "{}: {} dataset, {} samples\n",
                    path.display(),
                    k.name(),
                    listing.samples.len()
                );
                for n in &listing.notes {
                    writeln!(out, "  {n}")?;
                }
                if let Some(first) = listing.samples.first() {
                    writeln!(out, "  first sample id: {}", first.id)?;
                }
                writeln!(out, "  samples with a missing file: {missing}")?;
                return Ok(out);
            }
            Err(e) => last_err = Some(e),
        }
    }
    match (kind.or_else(|| guess_kind(path)), last_err) {
        (Some(k), Some(e)) if kind.is_none() => {
            // The folder has the marks of one layout: its reader's reason is the useful one.
            let e = datasets::list(k, &spec).err().unwrap_or(e);
            Err(e.context(format!("{}: looks like {}", path.display(), k.name())))
        }
        (Some(_), Some(e)) => Err(e),
        _ => bail!(
            "{}: no known dataset layout found (give --dataset to see why)",
            path.display()
        ),
    }
}

/// The layout whose folder names `path` shows (one or two levels down), if any.
fn guess_kind(path: &Path) -> Option<DatasetKind> {
    let has = |rel: &str| path.join(rel).is_dir();
    let any_split = |inner: &str| {
        ["", "training", "testing"]
            .iter()
            .any(|s| has(&format!("{s}/{inner}")))
    };
    if any_split("image_2") {
        Some(DatasetKind::Kitti2015)
    } else if any_split("colored_0") {
        Some(DatasetKind::Kitti2012)
    } else if [
        "trainingF",
        "trainingH",
        "trainingQ",
        "testF",
        "testH",
        "testQ",
    ]
    .iter()
    .any(|s| has(s))
    {
        Some(DatasetKind::Middlebury)
    } else if has("two_view_training") || has("two_view_test") {
        Some(DatasetKind::Eth3d)
    } else if has("frames_finalpass") || has("frames_cleanpass") || has("FlyingThings3D") {
        Some(DatasetKind::SceneFlow)
    } else {
        None
    }
}

/// Decodes the whole image, so a truncated or corrupt file is reported, not only its header.
fn describe_image(path: &Path) -> Result<String> {
    let img = io::image_file::decode_image(path)?;
    Ok(format!(
        "{}: image {}x{}, {:?}\n",
        path.display(),
        img.width(),
        img.height(),
        img.color()
    ))
}

pub fn describe(path: &Path, dataset: Option<DatasetKind>, spec: &DatasetSpec) -> Result<String> {
    if path.is_dir() {
        return describe_dataset(path, dataset, spec);
    }
    if !path.exists() {
        bail!("{}: file not found", path.display());
    }
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "safetensors" => describe_safetensors(path),
        "ply" => describe_ply(path),
        "pfm" | "exr" | "npy" => describe_disparity(path),
        "png" => match io::read_disparity(path) {
            Ok(_) => describe_disparity(path),
            Err(_) => describe_image(path),
        },
        _ => describe_image(path),
    }
}
