//! Where outputs may go: inside the output folder, never over an input.
//!
//! Outputs are named by sample id; `io::paths` holds the rules that keep every id a clean
//! relative path.
//!
//! Before any model work, [`OutputPlan::check`] refuses a run in which two
//! outputs share a path, or an output would replace one of the run's inputs
//! (after following symbolic links), naming both.

use anyhow::{bail, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::io::paths::{explicit_id, lexical};

/// The absolute path `path` names, with symbolic links resolved as far as it exists.
fn resolved(path: &Path) -> PathBuf {
    if let Ok(p) = path.canonicalize() {
        return p;
    }
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir().unwrap_or_default().join(path)
    };
    let abs = lexical(&abs);
    // Resolve the deepest part that exists and keep the rest as written.
    let mut head = abs.clone();
    let mut tail = Vec::new();
    while let Some(name) = head.file_name().map(|n| n.to_os_string()) {
        head.pop();
        tail.push(name);
        if let Ok(real) = head.canonicalize() {
            return tail.iter().rev().fold(real, |acc, n| acc.join(n));
        }
    }
    abs
}

/// Output file of `id` (already an id from [`explicit_id`] or [`derived_id`]) with `suffix` under `dir`.
pub fn output_path(dir: &Path, id: &str, suffix: &str) -> Result<PathBuf> {
    let clean = explicit_id(id)?;
    Ok(dir.join(format!("{clean}{suffix}")))
}

/// The file of a side map beside the output `path` whose format suffix is `suffix`
/// (".pfm", ".color.png"): X.TAG.SUFFIX for X.SUFFIX, e.g. im0.std.pfm, im0.conf.color.png.
pub fn side_path(path: &Path, suffix: &str, tag: &str) -> PathBuf {
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let stem = name.strip_suffix(suffix).unwrap_or(&name);
    path.with_file_name(format!("{stem}.{tag}{suffix}"))
}

/// Every file a run reads and writes, checked together before it starts.
#[derive(Default)]
pub struct OutputPlan {
    inputs: HashMap<PathBuf, PathBuf>,
    outputs: HashMap<PathBuf, PathBuf>,
}

impl OutputPlan {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn input(&mut self, path: &Path) {
        self.inputs.insert(resolved(path), path.to_path_buf());
    }

    pub fn output(&mut self, path: &Path) -> Result<()> {
        if path.as_os_str() == crate::io::atomic::STDOUT {
            return Ok(()); // standard output replaces no file
        }
        let real = resolved(path);
        if let Some(first) = self.outputs.insert(real, path.to_path_buf()) {
            bail!(
                "{}: two outputs would be written to this file (the other is named {}); give the samples distinct ids",
                path.display(),
                first.display()
            );
        }
        Ok(())
    }

    /// An output that must stay inside the folder `root`: its folder, symbolic links
    /// followed, lies inside `root` (links followed too). A link at the output's own name
    /// is no way out: the write replaces the link (`io::atomic`).
    pub fn output_in(&mut self, root: &Path, path: &Path) -> Result<()> {
        let parent = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        if !resolved(parent).starts_with(resolved(root)) {
            bail!(
                "{}: its folder leads outside the output folder {} through a symbolic link; outputs stay inside the output folder",
                path.display(),
                root.display()
            );
        }
        self.output(path)
    }

    /// Refuses the run if any output would replace an input.
    pub fn check(&self) -> Result<()> {
        for (real, shown) in &self.outputs {
            if let Some(input) = self.inputs.get(real) {
                bail!(
                    "{}: this output would replace the input {}; choose another output folder (-o) or format",
                    shown.display(),
                    input.display()
                );
            }
        }
        Ok(())
    }
}
