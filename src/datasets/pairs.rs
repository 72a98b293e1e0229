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
    let text = crate::io::limits::read_text(list, crate::io::limits::MAX_LIST_BYTES)?;
    let base = list.parent().unwrap_or(Path::new("."));
    let mut pairs = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields = list_fields(line)
            .map_err(|e| anyhow::anyhow!("{}: line {}: {e}", list.display(), n + 1))?;
        let (l, r, id) = match fields.as_slice() {
            [l, r] => (l.as_str(), r.as_str(), None),
            [l, r, id] => (l.as_str(), r.as_str(), Some(id.clone())),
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

/// A list line's fields. A line with a tab is split at tabs only, so its paths may hold
/// spaces; otherwise fields are separated by spaces, and a field in double or single quotes
/// may hold spaces (`"my scan/left.png" "my scan/right.png"`).
fn list_fields(line: &str) -> std::result::Result<Vec<String>, String> {
    if line.contains('\t') {
        return Ok(line
            .split('\t')
            .map(str::trim)
            .filter(|f| !f.is_empty())
            .map(String::from)
            .collect());
    }
    let mut fields = Vec::new();
    let mut chars = line.chars().peekable();
    while let Some(&c) = chars.peek() {
        if c.is_whitespace() {
            chars.next();
            continue;
        }
        let mut field = String::new();
        if c == '"' || c == '\'' {
            chars.next();
            loop {
                match chars.next() {
                    Some(q) if q == c => break,
                    Some(x) => field.push(x),
                    None => return Err(format!("a field opened with {c} is not closed")),
                }
            }
            if chars.peek().is_some_and(|x| !x.is_whitespace()) {
                return Err(format!("text right after the closing {c}"));
            }
        } else {
            while let Some(&x) = chars.peek() {
                if x.is_whitespace() {
                    break;
                }
                field.push(x);
                chars.next();
            }
        }
        fields.push(field);
    }
    Ok(fields)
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

#[cfg(test)]
mod tests {
    use super::list_fields;

    #[test]
    fn list_fields_take_tabs_and_quotes() {
        let f = |s: &str| list_fields(s).unwrap();
        assert_eq!(f("a.png  b.png x"), ["a.png", "b.png", "x"]);
        assert_eq!(
            f("my scan/l.png\tmy scan/r.png"),
            ["my scan/l.png", "my scan/r.png"]
        );
        assert_eq!(
            f("\"my scan/l.png\" 'it s/r.png' id"),
            ["my scan/l.png", "it s/r.png", "id"]
        );
        assert!(list_fields("\"open l.png r.png").is_err());
        assert!(list_fields("\"a\"b r.png").is_err());
    }
}
