//! Scene Flow FlyingThings3D TEST:
//! frames_<pass>/TEST/{A,B,C}/NNNN/{left,right}/*.png and
//! disparity/TEST/{A,B,C}/NNNN/left/*.pfm.

use super::{sample_id, DatasetSpec, Listing, Sample};
use crate::numpy_rng::subset_indices;
use anyhow::{bail, Result};
use std::path::{Path, PathBuf};

/// Size of the full TEST list the RAFT-Stereo subset was drawn from.
pub const FULL_TEST_COUNT: usize = 4370;
pub const SUBSET_SIZE: usize = 400;
pub const SUBSET_SEED: u32 = 1000;

fn glob_sorted(pattern: &Path) -> Result<Vec<PathBuf>> {
    let pattern = pattern.to_string_lossy().into_owned();
    let mut paths: Vec<PathBuf> = glob::glob(&pattern)
        .map_err(|e| anyhow::anyhow!("bad pattern {pattern:?}: {e}"))?
        .flatten()
        .collect();
    // Python's sorted() on the path strings, which the subset depends on.
    paths.sort_by(|a, b| {
        a.to_string_lossy()
            .as_bytes()
            .cmp(b.to_string_lossy().as_bytes())
    });
    Ok(paths)
}

fn replace_component(path: &Path, from: &str, to: &str) -> PathBuf {
    path.components()
        .map(|c| {
            if c.as_os_str() == from {
                std::ffi::OsStr::new(to)
            } else {
                c.as_os_str()
            }
        })
        .collect()
}

pub fn list(root: &Path, spec: &DatasetSpec) -> Result<Listing> {
    let base = if root.join("FlyingThings3D").is_dir() {
        root.join("FlyingThings3D")
    } else {
        root.to_path_buf()
    };
    let pass = spec.pass.as_deref().unwrap_or("finalpass");
    if !matches!(pass, "finalpass" | "cleanpass") {
        bail!("unknown Scene Flow pass {pass:?} (expected finalpass or cleanpass)");
    }
    let frames = format!("frames_{pass}");
    let test = base.join(&frames).join("TEST");
    if !test.is_dir() {
        bail!(
            "{}: not a FlyingThings3D folder (expected {}/{frames}/TEST/)",
            root.display(),
            base.display()
        );
    }
    let lefts = glob_sorted(&test.join("*").join("*").join("left").join("*.png"))?;
    // Without a subset the whole TEST list; eval fills in its protocol's default.
    let subset = spec.subset.as_deref().unwrap_or("full");
    let mut notes = vec![format!("{pass}, {} TEST images found", lefts.len())];
    let keep: Vec<usize> = match subset {
        "full" => (0..lefts.len()).collect(),
        "raft400" => {
            if lefts.len() != FULL_TEST_COUNT {
                notes.push(format!(
                    "warning: the subset is drawn from {} images; the published one assumes {FULL_TEST_COUNT}",
                    lefts.len()
                ));
            }
            notes.push(format!(
                "subset: {SUBSET_SIZE} drawn with numpy seed {SUBSET_SEED} (RAFT-Stereo)"
            ));
            subset_indices(lefts.len(), SUBSET_SIZE, SUBSET_SEED)
        }
        other => bail!("unknown Scene Flow subset {other:?} (expected full or raft400)"),
    };
    let samples = keep
        .into_iter()
        .map(|i| {
            let left = lefts[i].clone();
            let right = replace_component(&left, "left", "right");
            let gt = replace_component(&left, &frames, "disparity").with_extension("pfm");
            Sample {
                id: sample_id(root, &left),
                left,
                right,
                gt: Some(gt),
                ..Default::default()
            }
        })
        .collect();
    Ok(Listing {
        samples,
        split_factor: 1,
        notes,
    })
}
