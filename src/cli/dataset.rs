//! The dataset options of `infer`, `eval` and `info`.

use clap::Args;
use std::path::PathBuf;

use crate::datasets::{DatasetKind, DatasetSpec};

#[derive(Args, Debug, Clone, Default)]
pub struct DatasetArgs {
    /// Dataset layout.
    #[arg(long, value_name = "NAME")]
    pub dataset: Option<DatasetKind>,
    /// Dataset root folder (sample ids are relative to it).
    #[arg(long, value_name = "DIR")]
    pub root: Option<PathBuf>,
    /// Which part: Middlebury F, H, Q (training; default: the only one present) or testF,
    /// testH, testQ; KITTI training (default) or testing; ETH3D training (default) or test.
    #[arg(long, value_name = "SPLIT")]
    pub split: Option<String>,
    /// Scene Flow TEST subset: full or raft400 (default: raft400 for the raft
    /// and defom protocols, full otherwise).
    #[arg(long, value_name = "NAME")]
    pub subset: Option<String>,
    /// Scene Flow render pass: finalpass (default) or cleanpass.
    #[arg(long, value_name = "NAME")]
    pub pass: Option<String>,
    /// Folder dataset: glob of left images.
    #[arg(long, value_name = "GLOB")]
    pub left: Option<String>,
    /// Folder dataset: glob of right images (paired with --left in sorted order).
    #[arg(long, value_name = "GLOB")]
    pub right: Option<String>,
    /// Folder dataset: glob of ground-truth disparities (.pfm, .exr, .png, .npy).
    #[arg(long, value_name = "GLOB")]
    pub gt: Option<String>,
    /// Folder dataset: glob of non-occlusion masks (255 = non-occluded).
    #[arg(long, value_name = "GLOB")]
    pub mask: Option<String>,
}

impl DatasetArgs {
    pub fn spec(&self) -> DatasetSpec {
        DatasetSpec {
            root: self.root.clone().unwrap_or_default(),
            split: self.split.clone(),
            subset: self.subset.clone(),
            pass: self.pass.clone(),
            left: self.left.clone(),
            right: self.right.clone(),
            gt: self.gt.clone(),
            mask: self.mask.clone(),
        }
    }
}
