//! Benchmark dataset layouts: each reader lists samples (paths only; files
//! are read later, one sample at a time, so a dataset is never held in memory).

pub mod eth3d;
pub mod folder;
pub mod kitti;
pub mod middlebury;
pub mod pairs;
pub mod sceneflow;

use anyhow::{bail, Result};
use std::path::{Path, PathBuf};

/// The dataset layouts; also the command line's `--dataset` values (a new one does not
/// compile until every match handles it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum DatasetKind {
    #[value(name = "kitti2015", alias = "kitti", alias = "kitti15")]
    Kitti2015,
    #[value(name = "kitti2012", alias = "kitti12")]
    Kitti2012,
    #[value(name = "middlebury", alias = "middeval3")]
    Middlebury,
    #[value(name = "eth3d")]
    Eth3d,
    #[value(name = "sceneflow", alias = "things", alias = "flyingthings3d")]
    SceneFlow,
    #[value(name = "folder")]
    Folder,
}

impl DatasetKind {
    /// By name or alias, as on the command line (e.g. from a result JSON).
    pub fn parse(s: &str) -> Result<Self> {
        <Self as clap::ValueEnum>::from_str(s, true).map_err(|_| {
            let names: Vec<&str> = <Self as clap::ValueEnum>::value_variants()
                .iter()
                .map(|k| k.name())
                .collect();
            anyhow::anyhow!(
                "unknown dataset {s:?} (expected one of {})",
                names.join(", ")
            )
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Kitti2015 => "kitti2015",
            Self::Kitti2012 => "kitti2012",
            Self::Middlebury => "middlebury",
            Self::Eth3d => "eth3d",
            Self::SceneFlow => "sceneflow",
            Self::Folder => "folder",
        }
    }
}

/// One stereo pair and its ground truth, as paths.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sample {
    /// The left image's path relative to the dataset root, without extension.
    pub id: String,
    pub left: PathBuf,
    pub right: PathBuf,
    /// Ground truth over all pixels (KITTI: disp_occ).
    pub gt: Option<PathBuf>,
    /// A separate non-occluded ground truth (KITTI: disp_noc).
    pub gt_noc: Option<PathBuf>,
    /// Non-occlusion mask: 255 non-occluded, 128 occluded, 0 unknown.
    pub mask_noc: Option<PathBuf>,
    /// KITTI 2015 object map: 0 background, > 0 foreground.
    pub obj_map: Option<PathBuf>,
    /// Middlebury calib.txt, for ndisp.
    pub calib: Option<PathBuf>,
}

impl Sample {
    /// Every file the sample refers to.
    pub fn files(&self) -> impl Iterator<Item = &PathBuf> {
        [&self.left, &self.right]
            .into_iter()
            .chain(self.gt.iter())
            .chain(self.gt_noc.iter())
            .chain(self.mask_noc.iter())
            .chain(self.obj_map.iter())
            .chain(self.calib.iter())
    }

    pub fn first_missing_file(&self) -> Option<&PathBuf> {
        self.files().find(|p| !p.is_file())
    }
}

/// What the user said about the dataset on the command line.
#[derive(Clone, Debug, Default)]
pub struct DatasetSpec {
    pub root: PathBuf,
    /// Which part: Middlebury F, H, Q (training) or testF/testH/testQ; KITTI training or
    /// testing; ETH3D training or test. None: training (Middlebury: the only one present).
    pub split: Option<String>,
    /// Scene Flow: "full" or "raft400"; None = "full" (eval puts in its protocol's default).
    pub subset: Option<String>,
    /// Scene Flow render pass: finalpass (default) or cleanpass.
    pub pass: Option<String>,
    /// Folder globs.
    pub left: Option<String>,
    pub right: Option<String>,
    pub gt: Option<String>,
    pub mask: Option<String>,
}

/// A listed dataset.
#[derive(Clone, Debug)]
pub struct Listing {
    pub samples: Vec<Sample>,
    /// Middlebury split factor (1 = F, 2 = H, 4 = Q); 1 elsewhere.
    pub split_factor: u32,
    /// Human-readable notes (e.g. which subset was drawn).
    pub notes: Vec<String>,
}

/// Lists the samples of `kind` under `spec.root`.
pub fn list(kind: DatasetKind, spec: &DatasetSpec) -> Result<Listing> {
    if kind != DatasetKind::Folder && !spec.root.is_dir() {
        bail!(
            "{}: dataset root not found (or not a folder)",
            spec.root.display()
        );
    }
    let listing = match kind {
        DatasetKind::Kitti2015 => {
            kitti::list(&spec.root, kitti::Edition::K2015, spec.split.as_deref())?
        }
        DatasetKind::Kitti2012 => {
            kitti::list(&spec.root, kitti::Edition::K2012, spec.split.as_deref())?
        }
        DatasetKind::Middlebury => middlebury::list(&spec.root, spec.split.as_deref())?,
        DatasetKind::Eth3d => eth3d::list(&spec.root, spec.split.as_deref())?,
        DatasetKind::SceneFlow => sceneflow::list(&spec.root, spec)?,
        DatasetKind::Folder => folder::list(spec)?,
    };
    if listing.samples.is_empty() {
        bail!("{}: no {} samples found", spec.root.display(), kind.name());
    }
    Ok(listing)
}

/// `path` relative to `root` without its extension, with '/' separators;
/// parts outside `root` are dropped so the id stays inside an output folder
/// (see [`crate::io::paths::derived_id`]).
pub fn sample_id(root: &Path, path: &Path) -> String {
    crate::io::paths::derived_id(root, path)
}

/// Part `index` of `count` of `items` (positions index, index + count, ...), as `--shard K/N` takes it.
pub fn take_shard<T>(items: Vec<T>, shard: Option<(usize, usize)>) -> Vec<T> {
    match shard {
        None => items,
        Some((index, count)) => items
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % count == index)
            .map(|(_, x)| x)
            .collect(),
    }
}

/// Sorted files of `dir` whose names satisfy `keep`.
pub(crate) fn sorted_files(dir: &Path, keep: impl Fn(&str) -> bool) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir)
        .map_err(|e| anyhow::anyhow!("{}: cannot list folder: {e}", dir.display()))?;
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if path.is_file() && keep(&name) {
            out.push(path);
        }
    }
    out.sort();
    Ok(out)
}

/// Sorted subfolders of `dir` that contain `marker`.
pub(crate) fn scene_dirs(dir: &Path, marker: &str) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir() && p.join(marker).is_file())
        .collect();
    out.sort();
    out
}

/// A fingerprint of a listing: its ids in order and the size of each ground-truth file (a
/// stat per sample, no file read). Every part of one sharded run carries the same; parts
/// of another listing (other scenes, ground truth regenerated) differ, so a merge of mixed
/// parts is refused. 64-bit FNV-1a, written as 16 hex digits.
pub fn listing_fingerprint(samples: &[Sample]) -> String {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            hash = (hash ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for s in samples {
        eat(s.id.as_bytes());
        for gt in [&s.gt, &s.gt_noc] {
            let size = gt
                .as_ref()
                .and_then(|p| std::fs::metadata(p).ok())
                .map_or(u64::MAX, |m| m.len());
            eat(&[0xff]);
            eat(&size.to_le_bytes());
        }
        eat(&[0]);
    }
    format!("{hash:016x}")
}

/// The split a benchmark submission is made from when `--split` is not given: the test
/// split (KITTI `testing`, ETH3D `test`, Middlebury the one `test{F,H,Q}` under ROOT).
/// None where the dataset has none or ROOT is a split folder itself.
pub fn test_split(kind: DatasetKind, root: &Path) -> anyhow::Result<Option<String>> {
    Ok(match kind {
        DatasetKind::Kitti2012 | DatasetKind::Kitti2015 => Some("testing".into()),
        DatasetKind::Eth3d => Some("test".into()),
        DatasetKind::Middlebury => {
            let name = root.file_name().unwrap_or_default().to_string_lossy();
            if name.starts_with("test") {
                return Ok(None);
            }
            let present: Vec<&str> = ["F", "H", "Q"]
                .into_iter()
                .filter(|s| root.join(format!("test{s}")).is_dir())
                .collect();
            match present.as_slice() {
                [one] => Some(format!("test{one}")),
                [] => anyhow::bail!(
                    "{}: no testF, testH or testQ folder to submit; give --split",
                    root.display()
                ),
                many => {
                    anyhow::bail!(
                    "{}: holds several test splits ({}); choose one with --split testF|testH|testQ",
                    root.display(),
                    many.iter().map(|s| format!("test{s}")).collect::<Vec<_>>().join(", ")
                )
                }
            }
        }
        DatasetKind::SceneFlow | DatasetKind::Folder => None,
    })
}
