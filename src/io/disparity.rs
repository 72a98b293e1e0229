//! Disparity formats: the `--format` names and the dispatch to each format's reader and writer.

use anyhow::{bail, Context, Result};
use std::path::Path;

use super::map::{ColorRange, DisparityMap};

/// Output formats, named as on the command line (`--format`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum DispFormat {
    /// Little-endian PFM, the lossless interchange format.
    Pfm,
    /// Single-channel f32 OpenEXR (channel "Y").
    Exr,
    /// KITTI uint16 PNG (value = disparity * 256, 0 = invalid).
    #[value(name = "png16", alias = "png", alias = "kitti")]
    Png16,
    /// NumPy .npy, f32, shape (H, W).
    Npy,
    /// Turbo colour-mapped 8-bit PNG, for looking at only.
    #[value(alias = "colour")]
    Color,
    /// Depth in metres (needs a calibration), as PFM, EXR or NPY.
    DepthPfm,
    DepthExr,
    DepthNpy,
    /// Coloured point cloud in metres, binary little-endian PLY (needs a calibration).
    Ply,
}

impl DispFormat {
    pub const ALL: [DispFormat; 9] = [
        Self::Pfm,
        Self::Exr,
        Self::Png16,
        Self::Npy,
        Self::Color,
        Self::DepthPfm,
        Self::DepthExr,
        Self::DepthNpy,
        Self::Ply,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Pfm => "pfm",
            Self::Exr => "exr",
            Self::Png16 => "png16",
            Self::Npy => "npy",
            Self::Color => "color",
            Self::DepthPfm => "depth-pfm",
            Self::DepthExr => "depth-exr",
            Self::DepthNpy => "depth-npy",
            Self::Ply => "ply",
        }
    }

    /// Whether writing this format needs the camera (depth and point clouds).
    pub fn needs_camera(self) -> bool {
        matches!(
            self,
            Self::DepthPfm | Self::DepthExr | Self::DepthNpy | Self::Ply
        )
    }

    /// File suffix written for this format. The colour map gets its own suffix
    /// so it never collides with a KITTI PNG of the same sample.
    pub fn suffix(self) -> &'static str {
        match self {
            Self::Pfm => ".pfm",
            Self::Exr => ".exr",
            Self::Png16 => ".png",
            Self::Npy => ".npy",
            Self::Color => ".color.png",
            Self::DepthPfm => ".depth.pfm",
            Self::DepthExr => ".depth.exr",
            Self::DepthNpy => ".depth.npy",
            Self::Ply => ".ply",
        }
    }
}

/// Reads a disparity map, choosing the reader by extension:
/// `.pfm`, `.exr`, `.png` (KITTI uint16) or `.npy`.
pub fn read_disparity(path: &Path) -> Result<DisparityMap> {
    if !path.exists() {
        bail!("{}: file not found", path.display());
    }
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "pfm" => super::pfm::read_pfm(path),
        "exr" => super::exr_file::read_exr(path),
        "png" => super::kitti_png::read_kitti_png(path),
        "npy" => super::npy::read_npy(path),
        _ => bail!(
            "{}: unknown disparity format (expected .pfm, .exr, .png or .npy)",
            path.display()
        ),
    }
}

/// Writes a disparity map in `format` to exactly `path` (atomically). The depth
/// formats write `map` as given (the caller converts it with the camera); a point
/// cloud is not a map (`depth::write_ply`).
pub fn write_disparity(
    path: &Path,
    map: &DisparityMap,
    format: DispFormat,
    range: ColorRange,
) -> Result<()> {
    match format {
        DispFormat::Pfm | DispFormat::DepthPfm => super::pfm::write_pfm(path, map),
        DispFormat::Exr | DispFormat::DepthExr => super::exr_file::write_exr(path, map),
        DispFormat::Png16 => super::kitti_png::write_kitti_png(path, map),
        DispFormat::Npy | DispFormat::DepthNpy => super::npy::write_npy(path, map),
        DispFormat::Color => super::colormap::write_color_png(path, map, range),
        DispFormat::Ply => {
            bail!("a point cloud is written from the disparity with a camera, not as a map")
        }
    }
    .with_context(|| format!("writing {} as {}", path.display(), format.name()))
}
