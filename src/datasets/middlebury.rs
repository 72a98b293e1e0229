//! Middlebury 2014 / MiddEval3 layout: ROOT/training{F,H,Q}/<Scene>/ with
//! im0.png, im1.png, disp0GT.pfm, mask0nocc.png and calib.txt; ROOT/test{F,H,Q}/
//! without the ground truth.

use super::{sample_id, scene_dirs, Listing, Sample};
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The factor of a resolution letter: F = 1, H = 2, Q = 4.
pub fn split_factor(split: &str) -> Result<u32> {
    Ok(match split.to_ascii_uppercase().as_str() {
        "F" => 1,
        "H" => 2,
        "Q" => 4,
        other => bail!("unknown Middlebury split {other:?} (expected F, H or Q)"),
    })
}

/// Finds the folder holding the scenes and its split. ROOT may be MiddEval3
/// (with trainingF/H/Q inside) or a folder of scenes itself.
fn resolve(root: &Path, split: Option<&str>) -> Result<(PathBuf, u32, bool)> {
    if let Some(s) = split {
        // F, H, Q (training) or the folder's own name: trainingH, testQ, ...
        let (set, letter) = match s
            .strip_prefix("training")
            .or_else(|| s.strip_prefix("test"))
        {
            Some(l) => (
                if s.starts_with("test") {
                    "test"
                } else {
                    "training"
                },
                l,
            ),
            None => ("training", s),
        };
        let factor = split_factor(letter)?;
        let dir = root.join(format!("{set}{}", letter.to_ascii_uppercase()));
        return Ok((
            if dir.is_dir() {
                dir
            } else {
                root.to_path_buf()
            },
            factor,
            set == "test",
        ));
    }
    let present: Vec<&str> = ["F", "H", "Q"]
        .into_iter()
        .filter(|s| root.join(format!("training{s}")).is_dir())
        .collect();
    match present.as_slice() {
        [one] => Ok((
            root.join(format!("training{one}")),
            split_factor(one)?,
            false,
        )),
        [] => {
            // A folder named trainingX / testX says its own split.
            let name = root
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let factor = match name.chars().last() {
                Some(c) if name.starts_with("training") || name.starts_with("test") => {
                    split_factor(&c.to_string()).unwrap_or(1)
                }
                _ => 1,
            };
            Ok((root.to_path_buf(), factor, name.starts_with("test")))
        }
        many => bail!(
            "{}: holds several splits ({}); choose one with --split",
            root.display(),
            many.join(", ")
        ),
    }
}

pub fn list(root: &Path, split: Option<&str>) -> Result<Listing> {
    let (dir, factor, test) = resolve(root, split)?;
    let scenes = scene_dirs(&dir, "im0.png");
    if scenes.is_empty() {
        // Name the folder the chosen split needs; without --split, any training split.
        let expected = match split {
            Some(_) => format!(
                "{}{}",
                if test { "test" } else { "training" },
                ["F", "H", "Q"][factor.trailing_zeros() as usize % 3]
            ),
            None => "trainingF|H|Q".to_string(),
        };
        bail!(
            "{}: not a Middlebury folder (expected {expected}/<Scene>/im0.png)",
            root.display()
        );
    }
    let samples = scenes
        .into_iter()
        .map(|scene| {
            let left = scene.join("im0.png");
            Sample {
                id: sample_id(root, &left),
                right: scene.join("im1.png"),
                // The test splits have no ground truth.
                gt: (!test).then(|| scene.join("disp0GT.pfm")),
                mask_noc: (!test).then(|| scene.join("mask0nocc.png")),
                calib: Some(scene.join("calib.txt")),
                left,
                ..Default::default()
            }
        })
        .collect();
    let letter = match factor {
        2 => "H",
        4 => "Q",
        _ => "F",
    };
    let set = if test { "test" } else { "training" };
    Ok(Listing {
        samples,
        split_factor: factor,
        notes: vec![format!("split {set}{letter}")],
    })
}

/// calib.txt as key = value pairs. Spacing around '=' varies between
/// releases; blank lines and '#' comments are ignored.
#[derive(Clone, Debug, Default)]
pub struct Calib {
    pub values: BTreeMap<String, String>,
}

impl Calib {
    pub fn parse(text: &str) -> Result<Calib> {
        let mut values = BTreeMap::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let (k, v) = line
                .split_once('=')
                .with_context(|| format!("line {}: expected key=value, found {line:?}", n + 1))?;
            values.insert(k.trim().to_ascii_lowercase(), v.trim().to_string());
        }
        Ok(Calib { values })
    }

    pub fn read(path: &Path) -> Result<Calib> {
        let text = crate::io::limits::read_text(path, crate::io::limits::MAX_SMALL_TEXT_BYTES)?;
        Calib::parse(&text)
            .with_context(|| format!("{}: not a Middlebury calib.txt", path.display()))
    }

    pub fn number(&self, key: &str) -> Result<Option<f64>> {
        match self.values.get(key) {
            None => Ok(None),
            Some(v) => v
                .parse::<f64>()
                .map(Some)
                .with_context(|| format!("{key} = {v:?} is not a number")),
        }
    }

    /// The disparity range bound (ndisp), required for the SDK's clamping.
    /// It must be a positive finite number: the SDK clamps predictions to [0, ndisp].
    pub fn ndisp(&self) -> Result<f64> {
        let n = self.number("ndisp")?.context("no ndisp entry")?;
        if !(n.is_finite() && n > 0.0) {
            bail!("ndisp = {n} is not a positive number of disparities");
        }
        Ok(n)
    }
}
