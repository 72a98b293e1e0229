//! A plain folder given by glob patterns: --left, --right, --gt (and
//! optionally --mask). The sorted matches are paired in order.

use super::{sample_id, DatasetSpec, Listing, Sample};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

fn expand(pattern: &str, what: &str) -> Result<Vec<PathBuf>> {
    let mut paths: Vec<PathBuf> = glob::glob(pattern)
        .map_err(|e| anyhow::anyhow!("--{what} {pattern:?}: bad pattern: {e}"))?
        .flatten()
        .filter(|p| p.is_file())
        .collect();
    paths.sort();
    if paths.is_empty() {
        bail!("--{what} {pattern:?}: matches no file");
    }
    Ok(paths)
}

/// The folder part of a pattern before its first wildcard: the default root.
pub fn literal_prefix(pattern: &str) -> PathBuf {
    let cut = pattern.find(['*', '?', '[']).unwrap_or(pattern.len());
    let head = &pattern[..cut];
    let p = Path::new(head);
    if head.ends_with('/') || cut == pattern.len() && p.is_dir() {
        p.to_path_buf()
    } else {
        p.parent().map(Path::to_path_buf).unwrap_or_default()
    }
}

pub fn list(spec: &DatasetSpec) -> Result<Listing> {
    let left_pat = spec
        .left
        .as_deref()
        .context("--dataset folder needs --left PATTERN")?;
    let right_pat = spec
        .right
        .as_deref()
        .context("--dataset folder needs --right PATTERN")?;
    let lefts = expand(left_pat, "left")?;
    let rights = expand(right_pat, "right")?;
    let gts = spec.gt.as_deref().map(|g| expand(g, "gt")).transpose()?;
    let masks = spec
        .mask
        .as_deref()
        .map(|m| expand(m, "mask"))
        .transpose()?;
    let check = |n: usize, what: &str| -> Result<()> {
        if n != lefts.len() {
            bail!(
                "--{what} matches {n} files but --left matches {}; they are paired in sorted order",
                lefts.len()
            );
        }
        Ok(())
    };
    check(rights.len(), "right")?;
    if let Some(g) = &gts {
        check(g.len(), "gt")?;
    }
    if let Some(m) = &masks {
        check(m.len(), "mask")?;
    }
    let root = if spec.root.as_os_str().is_empty() {
        literal_prefix(left_pat)
    } else {
        spec.root.clone()
    };
    let samples = lefts
        .iter()
        .enumerate()
        .map(|(i, left)| Sample {
            id: sample_id(&root, left),
            left: left.clone(),
            right: rights[i].clone(),
            gt: gts.as_ref().map(|g| g[i].clone()),
            mask_noc: masks.as_ref().map(|m| m[i].clone()),
            ..Default::default()
        })
        .collect::<Vec<_>>();
    let mut ids: Vec<&str> = samples.iter().map(|s| s.id.as_str()).collect();
    ids.sort_unstable();
    if let Some(w) = ids.windows(2).find(|w| w[0] == w[1]) {
        bail!(
            "two left images share the sample id {:?}; give --root so ids stay unique",
            w[0]
        );
    }
    Ok(Listing {
        samples,
        split_factor: 1,
        notes: vec![],
    })
}
