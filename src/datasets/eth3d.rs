//! ETH3D two-view training layout: images in two_view_training/<scene>/,
//! ground truth in two_view_training_gt/<scene>/ (or beside the images).

use super::{sample_id, scene_dirs, Listing, Sample};
use anyhow::{bail, Result};
use std::path::Path;

pub fn list(root: &Path, split: Option<&str>) -> Result<Listing> {
    let split = split.unwrap_or("training");
    if split != "training" && split != "test" {
        bail!("--split {split:?}: ETH3D has training and test");
    }
    let test = split == "test"; // two_view_test: images only
    let folder = format!("two_view_{split}");
    let images = if root.join(&folder).is_dir() {
        root.join(&folder)
    } else {
        root.to_path_buf()
    };
    let gt_root = root.join("two_view_training_gt");
    let scenes = scene_dirs(&images, "im0.png");
    if scenes.is_empty() {
        bail!(
            "{}: not an ETH3D two-view folder (expected {folder}/<scene>/im0.png)",
            root.display()
        );
    }
    let samples = scenes
        .into_iter()
        .map(|scene| {
            let name = scene.file_name().unwrap().to_owned();
            let gt_dir = if gt_root.join(&name).is_dir() {
                gt_root.join(&name)
            } else {
                scene.clone()
            };
            let left = scene.join("im0.png");
            Sample {
                id: sample_id(root, &left),
                right: scene.join("im1.png"),
                gt: (!test).then(|| gt_dir.join("disp0GT.pfm")),
                mask_noc: (!test).then(|| gt_dir.join("mask0nocc.png")),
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
