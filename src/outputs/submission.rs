//! `infer --submission NAME`: the layouts the benchmark servers accept.
//!
//! - KITTI 2015 and 2012: `disp_0/NNNNNN_10.png`, uint16 PNGs by the devkit's
//!   writer, and `submission.zip` holding that folder, ready for upload.
//! - Middlebury (MiddEval3): `<split>/<scene>/disp0<METHOD>.pfm` and
//!   `time<METHOD>.txt` (the run time in seconds), as the SDK's `runalg` leaves them.
//! - ETH3D two-view: `low_res_two_view/<scene>.pfm` and `<scene>.txt` holding
//!   `runtime <seconds>`.
//!
//! The time is each pair's own measured model time (encoders and both stages;
//! reading and writing files excluded).

use super::files::{Layer, Target};
use crate::datasets::pairs::Pair;
use crate::datasets::DatasetKind;
use crate::io::DispFormat;
use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Submission {
    #[value(name = "kitti2015")]
    Kitti2015,
    #[value(name = "kitti2012")]
    Kitti2012,
    Middlebury,
    #[value(name = "eth3d")]
    Eth3d,
}

/// The archive of a KITTI submission, in the output folder.
pub const KITTI_ZIP: &str = "submission.zip";

impl Submission {
    pub fn name(self) -> &'static str {
        match self {
            Submission::Kitti2015 => "kitti2015",
            Submission::Kitti2012 => "kitti2012",
            Submission::Middlebury => "middlebury",
            Submission::Eth3d => "eth3d",
        }
    }

    /// The dataset whose pairs this layout takes.
    pub fn dataset(self) -> DatasetKind {
        match self {
            Submission::Kitti2015 => DatasetKind::Kitti2015,
            Submission::Kitti2012 => DatasetKind::Kitti2012,
            Submission::Middlebury => DatasetKind::Middlebury,
            Submission::Eth3d => DatasetKind::Eth3d,
        }
    }

    /// Checks the method name Middlebury needs (it becomes part of file names).
    pub fn check_method(self, method: Option<&str>) -> Result<()> {
        match (self, method) {
            (Submission::Middlebury, None) => {
                bail!("--submission middlebury needs --method NAME (files are disp0NAME.pfm)")
            }
            (_, Some(m))
                if m.is_empty()
                    || !m
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') =>
            {
                bail!("--method {m:?}: use letters, digits, '-' and '_' only")
            }
            _ => Ok(()),
        }
    }

    /// The files of `pair` under `out`: the disparity, and the run-time file where the layout has one.
    pub fn targets(self, pair: &Pair, out: &Path, method: Option<&str>) -> Result<Vec<Target>> {
        let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned());
        let scene_dir = pair.left.parent().context("left image without a folder")?;
        let scene =
            name(scene_dir).with_context(|| format!("{}: no scene folder", pair.left.display()))?;
        let disparity = |format, path: PathBuf| Target {
            format,
            path,
            layer: Layer::Disparity,
        };
        let runtime = |path: PathBuf| Target {
            format: DispFormat::Pfm,
            path,
            layer: Layer::Runtime {
                prefix: self.runtime_prefix(),
            },
        };
        Ok(match self {
            Submission::Kitti2015 | Submission::Kitti2012 => {
                let file = name(&pair.left)
                    .with_context(|| format!("{}: no file name", pair.left.display()))?;
                vec![disparity(DispFormat::Png16, out.join("disp_0").join(file))]
            }
            Submission::Middlebury => {
                let method = method.context("--method is required")?;
                let split = scene_dir.parent().and_then(name).with_context(|| {
                    format!("{}: no split folder above the scene", pair.left.display())
                })?;
                let dir = out.join(split).join(&scene);
                vec![
                    disparity(DispFormat::Pfm, dir.join(format!("disp0{method}.pfm"))),
                    runtime(dir.join(format!("time{method}.txt"))),
                ]
            }
            Submission::Eth3d => {
                let dir = out.join("low_res_two_view");
                vec![
                    disparity(DispFormat::Pfm, dir.join(format!("{scene}.pfm"))),
                    runtime(dir.join(format!("{scene}.txt"))),
                ]
            }
        })
    }

    /// What the run-time file says before the seconds.
    fn runtime_prefix(self) -> &'static str {
        match self {
            Submission::Eth3d => "runtime ",
            _ => "",
        }
    }

    /// The archive this layout is uploaded as, if any.
    pub fn archive(self, out: &Path) -> Option<PathBuf> {
        matches!(self, Submission::Kitti2015 | Submission::Kitti2012).then(|| out.join(KITTI_ZIP))
    }

    /// Packs the disparity files of every pair into the archive (stored: PNGs are
    /// compressed already), written atomically.
    pub fn pack(self, out: &Path, files: &[PathBuf]) -> Result<()> {
        let Some(zip_path) = self.archive(out) else {
            return Ok(());
        };
        let mut names: Vec<(String, &PathBuf)> = files
            .iter()
            .map(|f| {
                let rel = f
                    .strip_prefix(out)
                    .with_context(|| format!("{}: outside {}", f.display(), out.display()))?;
                Ok((rel.to_string_lossy().replace('\\', "/"), f))
            })
            .collect::<Result<_>>()?;
        names.sort();
        crate::io::atomic::write_atomic(&zip_path, |w| {
            let mut buf = std::io::Cursor::new(Vec::new());
            {
                let mut zip = zip::ZipWriter::new(&mut buf);
                let options = zip::write::SimpleFileOptions::default()
                    .compression_method(zip::CompressionMethod::Stored);
                for (name, path) in &names {
                    let bytes = std::fs::read(path).with_context(|| {
                        format!("{}: cannot read for the archive", path.display())
                    })?;
                    zip.start_file(name.as_str(), options)?;
                    zip.write_all(&bytes)?;
                }
                zip.finish()?;
            }
            w.write_all(buf.get_ref())?;
            Ok(())
        })
        .with_context(|| format!("{}: writing the submission archive", zip_path.display()))
    }
}
