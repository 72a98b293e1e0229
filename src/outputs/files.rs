//! The files of one pair: which map each holds, in which format, and writing them all,
//! each atomically, with depth and the point cloud derived once.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

use super::depth::{self, Camera, CloudOptions};
use crate::io::{self, ColorRange, DispFormat, DisparityMap, RgbImage};

/// Which map an output file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layer {
    /// The disparity (the reduced samples with --samples), or what the format derives from it.
    Disparity,
    /// The samples' per-pixel standard deviation (--samples N > 1).
    Std,
    /// The left-right confidence, 0..1 (--confidence).
    Confidence,
    /// A submission's run-time file: the pair's model time in seconds after `prefix`
    /// (the layout's words), one line.
    Runtime { prefix: &'static str },
}

/// The tags of the side maps' file names ([`super::plan::side_path`]), which `eval` finds
/// beside a prediction by the same names.
pub const SPREAD_TAG: &str = "std";
pub const CONFIDENCE_TAG: &str = "conf";

impl Layer {
    /// The tag of a side map's file name; None for the disparity and the run-time file.
    pub fn side_tag(self) -> Option<&'static str> {
        match self {
            Layer::Std => Some(SPREAD_TAG),
            Layer::Confidence => Some(CONFIDENCE_TAG),
            Layer::Disparity | Layer::Runtime { .. } => None,
        }
    }
}

/// One output file of a pair.
#[derive(Clone, Debug)]
pub struct Target {
    pub format: DispFormat,
    pub path: PathBuf,
    pub layer: Layer,
}

/// Creates `dir` if needed and checks it takes files, before any model work.
/// Returns the topmost folder it created, if any.
pub fn prepare_output_dir(dir: &Path) -> Result<Option<PathBuf>> {
    let mut top = None;
    let mut probe = dir.to_path_buf();
    while !probe.as_os_str().is_empty() && !probe.exists() {
        top = Some(probe.clone());
        if !probe.pop() {
            break;
        }
    }
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{}: cannot create the output folder", dir.display()))?;
    let writable = tempfile::Builder::new()
        .prefix(".stereoflow-write-test")
        .tempfile_in(dir);
    if let Err(e) = writable {
        if let Some(t) = &top {
            remove_empty_tree(t);
        }
        return Err(anyhow::anyhow!(
            "{}: output folder is not writable: {e}",
            dir.display()
        ));
    }
    Ok(top)
}

/// The folders a run is about to create for its outputs, removed again (as far as they are
/// empty) when it is dropped before [`CreatedFolders::keep`]: a failed run leaves no empty
/// folders behind.
pub struct CreatedFolders(Vec<PathBuf>);

impl CreatedFolders {
    /// Notes, for each folder, its topmost ancestor that does not exist yet.
    pub fn before<'a>(folders: impl IntoIterator<Item = &'a Path>) -> Self {
        let mut tops = Vec::new();
        for dir in folders {
            let mut top = None;
            let mut probe = dir.to_path_buf();
            while !probe.as_os_str().is_empty() && !probe.exists() {
                top = Some(probe.clone());
                if !probe.pop() {
                    break;
                }
            }
            tops.extend(top);
        }
        CreatedFolders(tops)
    }

    /// The run succeeded: keep what it made.
    pub fn keep(mut self) {
        self.0.clear();
    }
}

impl Drop for CreatedFolders {
    fn drop(&mut self) {
        self.0.iter().for_each(|top| remove_empty_tree(top));
    }
}

/// Removes `dir` and the folders below it, as far as they are empty.
pub fn remove_empty_tree(dir: &Path) {
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                remove_empty_tree(&e.path());
            }
        }
    }
    let _ = std::fs::remove_dir(dir);
}

/// What the depth and point-cloud formats need besides the disparity.
pub struct Scene<'a> {
    pub camera: &'a Camera,
    /// The left view, which colours the points.
    pub left: &'a RgbImage,
    pub cloud: &'a CloudOptions,
}

/// What the model made for one pair.
pub struct Made<'a> {
    pub disparity: &'a DisparityMap,
    /// The samples' spread (--samples N > 1).
    pub std: Option<&'a DisparityMap>,
    /// The left-right confidence (--confidence).
    pub confidence: Option<&'a DisparityMap>,
    /// Seconds the model took for the pair.
    pub model_s: f64,
}

/// Writes one pair's disparity (and its spread, with samples, and its confidence) in every
/// format, each atomically; depth is computed once.
pub fn write_outputs(
    targets: &[Target],
    made: &Made,
    range: ColorRange,
    scene: Option<&Scene>,
) -> Result<()> {
    let (map, std) = (made.disparity, made.std);
    let mut depth = None;
    for t in targets {
        let (format, path) = (t.format, &t.path);
        if let Layer::Runtime { prefix } = t.layer {
            io::atomic::write_bytes_atomic(
                path,
                format!("{prefix}{:.4}\n", made.model_s).as_bytes(),
            )?;
            continue;
        }
        if t.layer == Layer::Std {
            let std = std
                .with_context(|| format!("{}: no samples to take the spread of", path.display()))?;
            // The spread's colour map starts at 0 (no spread) unless --vmin says otherwise.
            let range = ColorRange {
                vmin: Some(range.vmin.unwrap_or(0.0)),
                vmax: range.vmax,
            };
            io::write_disparity(path, std, format, range)?;
            continue;
        }
        if t.layer == Layer::Confidence {
            let confidence = made
                .confidence
                .with_context(|| format!("{}: no confidence was computed", path.display()))?;
            // Its colour map spans the whole 0..1 scale, so maps of different pairs compare.
            let range = ColorRange {
                vmin: Some(0.0),
                vmax: Some(1.0),
            };
            io::write_disparity(path, confidence, format, range)?;
            continue;
        }
        if !format.needs_camera() {
            io::write_disparity(path, map, format, range)?;
            continue;
        }
        let scene = scene.with_context(|| {
            format!(
                "{}: the {} format needs a calibration",
                path.display(),
                format.name()
            )
        })?;
        if format == DispFormat::Ply {
            depth::write_ply(
                path,
                &depth::point_cloud(map, scene.camera, scene.left, scene.cloud),
            )
            .with_context(|| format!("writing {} as ply", path.display()))?;
        } else {
            let z = depth.get_or_insert_with(|| depth::depth_map(map, scene.camera));
            io::write_disparity(path, z, format, range)?;
        }
    }
    Ok(())
}
