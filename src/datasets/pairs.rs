//! The pairs a run takes: one pair, the lines of a list file, or a dataset's samples, each with
//! the id its outputs are named by.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

use super::{folder, DatasetKind, DatasetSpec};
use crate::io;

/// One stereo pair to run, and the id its outputs are named by.
#[derive(Clone, Debug, PartialEq)]
pub struct Pair {
    pub id: String,
    pub left: PathBuf,
    pub right: PathBuf,
    /// The pair's own calibration, where its dataset has one (Middlebury calib.txt, KITTI calib files).
    pub calib: Option<PathBuf>,
}

/// Pairs from a list file: one pair per line, `LEFT RIGHT [ID]`, paths
/// relative to the list's folder; blank lines and `#` comments are skipped.
/// Without an id, the left path (relative, without extension) is the id; ids
/// are confined to the output folder as `outputs` describes.
pub fn pairs_from_list(list: &Path) -> Result<Vec<Pair>> {
    let text = std::fs::read_to_string(list)
        .with_context(|| format!("{}: cannot read the pair list", list.display()))?;
    let base = list.parent().unwrap_or(Path::new("."));
    let mut pairs = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        let (l, r, id) = match fields.as_slice() {
            [l, r] => (*l, *r, None),
            [l, r, id] => (*l, *r, Some(id.to_string())),
            _ => bail!(
                "{}: line {}: expected `LEFT RIGHT [ID]`, found {line:?}",
                list.display(),
                n + 1
            ),
        };
        let id = match id {
            Some(id) => io::paths::explicit_id(&id)
                .with_context(|| format!("{}: line {}", list.display(), n + 1))?,
            None => io::paths::derived_id(Path::new(""), Path::new(l)),
        };
        pairs.push(Pair {
            id,
            left: base.join(l),
            right: base.join(r),
            calib: None,
        });
    }
    if pairs.is_empty() {
        bail!("{}: the pair list is empty", list.display());
    }
    check_unique(&pairs)?;
    Ok(pairs)
}

/// Pairs from `--left/--right` globs, or from a benchmark layout.
pub fn pairs_from_dataset(kind: DatasetKind, spec: &DatasetSpec) -> Result<Vec<Pair>> {
    let samples = if kind == DatasetKind::Folder {
        let mut spec = spec.clone();
        spec.gt = None; // inference needs no ground truth
        spec.mask = None;
        if spec.root.as_os_str().is_empty() {
            spec.root = folder::literal_prefix(spec.left.as_deref().unwrap_or_default());
        }
        folder::list(&spec)?.samples
    } else {
        super::list(kind, spec)?.samples
    };
    Ok(samples
        .into_iter()
        .map(|s| Pair {
            id: s.id,
            left: s.left,
            right: s.right,
            calib: s.calib,
        })
        .collect())
}

fn check_unique(pairs: &[Pair]) -> Result<()> {
    let mut ids: Vec<&str> = pairs.iter().map(|p| p.id.as_str()).collect();
    ids.sort_unstable();
    if let Some(w) = ids.windows(2).find(|w| w[0] == w[1]) {
        bail!(
            "two pairs share the id {:?}; their outputs would overwrite each other",
            w[0]
        );
    }
    Ok(())
}

/// Where the pairs of an `infer` run come from.
#[derive(Clone, Debug)]
pub enum PairSource {
    /// One pair; its outputs are named after the left image's stem.
    One { left: PathBuf, right: PathBuf },
    /// A list file (`LEFT RIGHT [ID]` per line).
    List(PathBuf),
    /// A benchmark layout, or `--left/--right` globs (DatasetKind::Folder).
    Dataset(DatasetKind, DatasetSpec),
}

impl PairSource {
    pub fn is_batch(&self) -> bool {
        !matches!(self, PairSource::One { .. })
    }

    pub fn pairs(&self) -> Result<Vec<Pair>> {
        match self {
            PairSource::One { left, right } => {
                let id = left
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "disparity".into());
                Ok(vec![Pair {
                    id: io::paths::explicit_id(&id).unwrap_or_else(|_| "disparity".into()),
                    left: left.clone(),
                    right: right.clone(),
                    calib: None,
                }])
            }
            PairSource::List(list) => pairs_from_list(list),
            PairSource::Dataset(kind, spec) => pairs_from_dataset(*kind, spec),
        }
    }
}
