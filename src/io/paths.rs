//! Sample ids as paths.
//!
//! Sample ids name outputs, and ids come from users' files (list
//! files, globs, dataset folders). Two rules keep every output inside `-o`:
//! - an id given explicitly (a list file's third column) must be a clean
//!   relative path: no absolute path, no `..`, not empty; `.` and repeated
//!   slashes are dropped, so `./a` and `a` are the same id;
//! - an id derived from a path is that path relative to its base; for a path
//!   outside the base, the steps up are dropped, the way tar drops `..` and a
//!   leading `/` from member names: `root/../x/l.png` under `root` becomes
//!   `x/l`, `../a/left.png` becomes `a/left`, and an absolute path under a
//!   relative base keeps its components (`/data/a/left.png` becomes `data/a/left`).

use anyhow::{bail, Result};
use std::path::{Component, Path, PathBuf};

/// A user-given id as a clean relative path, or an error saying why it cannot name an output.
pub fn explicit_id(raw: &str) -> Result<String> {
    let p = Path::new(raw);
    let mut parts = Vec::new();
    for c in p.components() {
        match c {
            Component::Normal(s) => parts.push(s.to_string_lossy().into_owned()),
            Component::CurDir => {}
            Component::ParentDir => {
                bail!("id {raw:?} contains '..': outputs must stay inside the output folder")
            }
            Component::RootDir | Component::Prefix(_) => {
                bail!("id {raw:?} is an absolute path: outputs must stay inside the output folder")
            }
        }
    }
    if parts.is_empty() {
        bail!("id {raw:?} is empty");
    }
    Ok(parts.join("/"))
}

/// The id of the file `path` relative to `base`, without its extension; the
/// parts of a path outside `base` are dropped (see the module notes).
pub fn derived_id(base: &Path, path: &Path) -> String {
    let (base, path) = (lexical(base), lexical(path));
    // Relative to the deepest folder the two share: the part of the path
    // below it, without the steps up that would lead there from the base.
    let shared = if base.is_absolute() == path.is_absolute() {
        base.components()
            .zip(path.components())
            .take_while(|(a, b)| a == b)
            .count()
    } else {
        0
    };
    let rel: PathBuf = path
        .components()
        .skip(shared)
        .collect::<PathBuf>()
        .with_extension("");
    let parts: Vec<String> = rel
        .components()
        .filter_map(|c| match c {
            Component::Normal(s) => Some(s.to_string_lossy().into_owned()),
            _ => None,
        })
        .collect();
    if parts.is_empty() {
        "disparity".into()
    } else {
        parts.join("/")
    }
}

/// `path` with `.` removed and each `name/..` pair folded, without touching the disk.
pub(crate) fn lexical(path: &Path) -> PathBuf {
    let mut out: Vec<Component> = Vec::new();
    for c in path.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir if matches!(out.last(), Some(Component::Normal(_))) => {
                out.pop();
            }
            other => out.push(other),
        }
    }
    out.iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_ids_are_cleaned_or_refused() {
        assert_eq!(explicit_id("./a").unwrap(), "a");
        assert_eq!(explicit_id("a//b/./c").unwrap(), "a/b/c");
        for bad in ["../x", "a/../../x", "/tmp/x", "", ".", "a/.."] {
            assert!(explicit_id(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn derived_ids_stay_inside() {
        assert_eq!(
            derived_id(Path::new(""), Path::new("/data/a/left.png")),
            "data/a/left"
        );
        assert_eq!(
            derived_id(Path::new(""), Path::new("../a/left.png")),
            "a/left"
        );
        assert_eq!(
            derived_id(Path::new("root"), Path::new("root/../../x/l.png")),
            "x/l"
        );
        assert_eq!(
            derived_id(Path::new("/t/root"), Path::new("/t/root/../else/s1/l.png")),
            "else/s1/l"
        );
        assert_eq!(
            derived_id(Path::new("/t/root"), Path::new("/u/l.png")),
            "u/l"
        );
        assert_eq!(
            derived_id(Path::new("root"), Path::new("root/s/im0.png")),
            "s/im0"
        );
        assert_eq!(
            derived_id(Path::new("./root"), Path::new("root/./s/im0.png")),
            "s/im0"
        );
        assert_eq!(
            derived_id(Path::new(""), Path::new("./a.png")),
            derived_id(Path::new(""), Path::new("a.png"))
        );
    }
}
