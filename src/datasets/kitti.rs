//! KITTI 2012 and 2015 training layouts.

use super::{sample_id, sorted_files, Listing, Sample};
use anyhow::{bail, Result};
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Edition {
    K2012,
    K2015,
}

struct Layout {
    left: &'static str,
    right: &'static str,
    occ: &'static str,
    noc: &'static str,
    obj: Option<&'static str>,
    /// The calibration folder (from the benchmark's calibration archive).
    calib: &'static str,
}

impl Edition {
    fn layout(self) -> Layout {
        match self {
            Edition::K2015 => Layout {
                left: "image_2",
                right: "image_3",
                occ: "disp_occ_0",
                noc: "disp_noc_0",
                obj: Some("obj_map"),
                calib: "calib_cam_to_cam",
            },
            Edition::K2012 => Layout {
                left: "colored_0",
                right: "colored_1",
                occ: "disp_occ",
                noc: "disp_noc",
                obj: None,
                calib: "calib",
            },
        }
    }
}

/// Lists ROOT/training/<left>/NNNNNN_10.png (or ROOT/<left>/... when ROOT is
/// the training folder itself). Only the _10 frames have ground truth.
pub fn list(root: &Path, edition: Edition, split: Option<&str>) -> Result<Listing> {
    let layout = edition.layout();
    let split = split.unwrap_or("training");
    if split != "training" && split != "testing" {
        bail!("--split {split:?}: KITTI has training and testing");
    }
    // The test split has images and calibration only: no ground truth.
    let test = split == "testing";
    let base = if root.join(split).join(layout.left).is_dir() {
        root.join(split)
    } else {
        root.to_path_buf()
    };
    let left_dir = base.join(layout.left);
    if !left_dir.is_dir() {
        bail!(
            "{}: not a KITTI {} folder (expected {}/{split}/{}/)",
            root.display(),
            if edition == Edition::K2015 {
                "2015"
            } else {
                "2012"
            },
            root.display(),
            layout.left
        );
    }
    let lefts = sorted_files(&left_dir, |n| n.ends_with("_10.png"))?;
    let samples = lefts
        .into_iter()
        .map(|left| {
            let name = left.file_name().unwrap().to_owned();
            // The calibration archive's per-frame file, where it was unpacked beside the images.
            let frame = name
                .to_string_lossy()
                .trim_end_matches("_10.png")
                .to_string();
            let calib = base.join(layout.calib).join(format!("{frame}.txt"));
            Sample {
                calib: calib.is_file().then_some(calib),
                id: sample_id(root, &left),
                right: base.join(layout.right).join(&name),
                gt: (!test).then(|| base.join(layout.occ).join(&name)),
                gt_noc: (!test).then(|| base.join(layout.noc).join(&name)),
                obj_map: layout
                    .obj
                    .filter(|_| !test)
                    .map(|o| base.join(o).join(&name)),
                left,
                ..Default::default()
            }
        })
        .collect();
    Ok(Listing {
        samples,
        split_factor: 1,
        notes: vec![],
    })
}
