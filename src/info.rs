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
        writeln!(out, "  meta {k}: {v}")?;
    }
    Ok(out)
}

fn describe_disparity(path: &Path) -> Result<String> {
    let m = io::read_disparity(path)?;
    let finite: Vec<f32> = m.data.iter().copied().filter(|v| v.is_finite()).collect();
    let mut out = format!(
        "{}: disparity map {}x{}\n",
        path.display(),
        m.width,
        m.height
    );
    writeln!(out, "  finite pixels: {} of {}", finite.len(), m.data.len())?;
    if !finite.is_empty() {
        let min = finite.iter().copied().fold(f32::INFINITY, f32::min);
        let max = finite.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mean = finite.iter().map(|&v| v as f64).sum::<f64>() / finite.len() as f64;
        writeln!(out, "  range: {min} .. {max}, mean {mean:.4}")?;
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
    match (kind, last_err) {
        (Some(_), Some(e)) => Err(e),
        _ => bail!(
            "{}: no known dataset layout found (give --dataset to see why)",
            path.display()
        ),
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
        "pfm" | "exr" | "npy" => describe_disparity(path),
        "png" => match io::read_disparity(path) {
            Ok(_) => describe_disparity(path),
            Err(_) => describe_image(path),
        },
        _ => describe_image(path),
    }
}
