//! `stereoflow convert`: a PyTorch checkpoint to a checked safetensors file.
//!
//! Accepts a bare state_dict or one nested under `state_dict` / `model`,
//! strips DataParallel's `module.` prefix, applies an optional rename table,
//! checks every tensor against the config's manifest, and stores only the
//! inference tensors with the config JSON in the metadata.

use crate::io::atomic::write_bytes_atomic;
use crate::manifest::{Check, Spec};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Tensor};
use serde::Deserialize;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// A rename table (weights-spec/mappings/*.toml).
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mapping {
    /// Glob patterns ('*' = any run of characters) of tensors to discard;
    /// matched against the names before renaming.
    #[serde(default)]
    pub drop: Vec<String>,
    /// Whole-name renames, applied first.
    #[serde(default)]
    pub exact: BTreeMap<String, String>,
    /// Prefix renames; the longest matching prefix wins.
    #[serde(default)]
    pub prefix: BTreeMap<String, String>,
}

impl Mapping {
    pub fn read(path: &Path) -> Result<Mapping> {
        let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}: not a valid mapping file", path.display()))
    }

    /// The new name of `name`, or None if it is dropped.
    pub fn apply(&self, name: &str) -> Option<String> {
        if self.drop.iter().any(|p| glob_match(p, name)) {
            return None;
        }
        if let Some(n) = self.exact.get(name) {
            return Some(n.clone());
        }
        let best = self.prefix.iter().filter(|(p, _)| name.starts_with(p.as_str())).max_by_key(|(p, _)| p.len());
        Some(match best {
            Some((p, to)) => format!("{to}{}", &name[p.len()..]),
            None => name.to_string(),
        })
    }
}

/// '*' matches any (possibly empty) run of characters; everything else is literal.
pub fn glob_match(pattern: &str, text: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == text;
    }
    let (first, last) = (parts[0], parts[parts.len() - 1]);
    if !text.starts_with(first) || !text[first.len()..].ends_with(last) || text.len() < first.len() + last.len() {
        return false;
    }
    let mut rest = &text[first.len()..text.len() - last.len()];
    for mid in &parts[1..parts.len() - 1] {
        match rest.find(mid) {
            Some(i) => rest = &rest[i + mid.len()..],
            None => return false,
        }
    }
    true
}

/// Reads the tensors of a checkpoint: a PyTorch zip checkpoint (`torch.save`
/// since 1.6) or a safetensors file.
pub fn read_checkpoint(path: &Path) -> Result<Vec<(String, Tensor)>> {
    if !path.is_file() {
        bail!("{}: file not found", path.display());
    }
    let is_safetensors = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("safetensors"));
    if is_safetensors {
        // Our header check names the tensor that is wrong; candle's loader only says that one is.
        crate::manifest::read_safetensors_header(path)?;
        let map = candle_core::safetensors::load(path, &candle_core::Device::Cpu)
            .with_context(|| format!("{}: not a readable safetensors file", path.display()))?;
        return Ok(map.into_iter().collect());
    }
    let mut magic = [0u8; 4];
    use std::io::Read;
    std::fs::File::open(path)?.read_exact(&mut magic).ok();
    if &magic != b"PK\x03\x04" {
        bail!("{}: not a PyTorch checkpoint (expected the zip format written by torch.save)", path.display());
    }
    crate::pth::read_pth(path)
}

/// What `convert` produced or found.
pub struct Converted {
    pub check: Check,
    pub stored: usize,
    pub dropped_by_map: usize,
    pub bytes: usize,
}

/// Converts `input` to `output` for config `spec`. On a failed check nothing
/// is written and the error carries the report.
pub fn convert(input: &Path, output: &Path, spec: &Spec, mapping: &Mapping, dtype: DType) -> Result<Converted> {
    let raw = read_checkpoint(input)?;
    let mut tensors: BTreeMap<String, Tensor> = BTreeMap::new();
    let mut dropped_by_map = 0;
    for (name, t) in raw {
        let mut stripped = name.as_str();
        while let Some(rest) = stripped.strip_prefix("module.") {
            stripped = rest;
        }
        let Some(new_name) = mapping.apply(stripped) else {
            dropped_by_map += 1;
            continue;
        };
        if tensors.insert(new_name.clone(), t).is_some() {
            bail!("{}: two tensors map to the name {new_name:?}", input.display());
        }
    }
    let shapes: BTreeMap<String, Vec<usize>> = tensors.iter().map(|(k, t)| (k.clone(), t.dims().to_vec())).collect();
    let check = spec.check(&shapes);
    if !check.ok() {
        bail!("{}: does not match config {}\n{}", input.display(), spec.name, check.report(20).trim_end());
    }
    let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(check.matched.len());
    for name in &check.matched {
        let t = &tensors[name];
        let bytes = tensor_bytes(t, dtype).with_context(|| format!("tensor {name}"))?;
        buffers.push((name.clone(), t.dims().to_vec(), bytes));
    }
    let st_dtype = match dtype {
        DType::F16 => safetensors::Dtype::F16,
        _ => safetensors::Dtype::F32,
    };
    let views: Vec<(String, safetensors::tensor::TensorView)> = buffers
        .iter()
        .map(|(n, s, b)| Ok((n.clone(), safetensors::tensor::TensorView::new(st_dtype, s.clone(), b)?)))
        .collect::<Result<_>>()?;
    let config: serde_json::Value = serde_json::from_str(&spec.config_json)?;
    let metadata = HashMap::from([
        ("config".to_string(), config.to_string()),
        ("format".to_string(), "stereoflow-weights-1".to_string()),
        ("source".to_string(), input.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()),
    ]);
    let bytes = safetensors::serialize(views, Some(metadata))?;
    write_bytes_atomic(output, &bytes)?;
    Ok(Converted { check, stored: buffers.len(), dropped_by_map, bytes: bytes.len() })
}

/// Little-endian bytes of a float tensor in `dtype` (f32 or f16).
fn tensor_bytes(t: &Tensor, dtype: DType) -> Result<Vec<u8>> {
    let flat = t.flatten_all()?;
    Ok(match dtype {
        DType::F16 => flat.to_dtype(DType::F16)?.to_vec1::<half::f16>()?.iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::F32 => flat.to_dtype(DType::F32)?.to_vec1::<f32>()?.iter().flat_map(|v| v.to_le_bytes()).collect(),
        other => bail!("unsupported output dtype {other:?}"),
    })
}
