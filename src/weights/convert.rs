//! `stereoflow convert`: PyTorch checkpoints to a checked safetensors file.
//!
//! Accepts a bare state_dict or one nested under `state_dict` / `model`,
//! strips DataParallel's `module.` prefix, applies an optional rename table,
//! checks every tensor against the config's manifest, and stores only the
//! inference tensors with the config JSON in the metadata.
//!
//! Several sources combine in order: a later source fills only what the earlier
//! ones lack (e.g. a Depth-Anything-V2 ViT, then a DEFOM-Stereo matcher, then a
//! StereoFlow checkpoint of the new modules), each through its own rename table.
//! Where each stored tensor came from is reported and kept in the metadata
//! (`provenance`: tensor name -> source file name).

use crate::io::atomic::write_bytes_atomic;
use crate::weights::manifest::{Check, Spec};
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
        let text = crate::io::limits::read_text(path, crate::io::limits::MAX_SMALL_TEXT_BYTES)?;
        toml::from_str(&text)
            .with_context(|| format!("{}: not a valid mapping file", path.display()))
    }

    /// The new name of `name`, or None if it is dropped.
    pub fn apply(&self, name: &str) -> Option<String> {
        if self.drop.iter().any(|p| glob_match(p, name)) {
            return None;
        }
        if let Some(n) = self.exact.get(name) {
            return Some(n.clone());
        }
        let best = self
            .prefix
            .iter()
            .filter(|(p, _)| name.starts_with(p.as_str()))
            .max_by_key(|(p, _)| p.len());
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
    if !text.starts_with(first)
        || !text[first.len()..].ends_with(last)
        || text.len() < first.len() + last.len()
    {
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
    let is_safetensors = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("safetensors"));
    if is_safetensors {
        // Our header check names the tensor that is wrong; candle's loader only says that one is.
        crate::weights::manifest::read_safetensors_header(path)?;
        let map = candle_core::safetensors::load(path, &candle_core::Device::Cpu)
            .with_context(|| format!("{}: not a readable safetensors file", path.display()))?;
        return Ok(map.into_iter().collect());
    }
    let mut magic = [0u8; 4];
    use std::io::Read;
    std::fs::File::open(path)?.read_exact(&mut magic).ok();
    if &magic != b"PK\x03\x04" {
        bail!(
            "{}: not a PyTorch checkpoint (expected the zip format written by torch.save)",
            path.display()
        );
    }
    crate::weights::pth::read_pth(path)
}

/// One checkpoint to read, with its rename table.
pub struct Source<'a> {
    pub path: &'a Path,
    pub mapping: &'a Mapping,
}

/// What one source gave.
#[derive(Clone, Debug, Default)]
pub struct SourceUse {
    pub path: std::path::PathBuf,
    /// Tensors taken from it and stored.
    pub stored: usize,
    /// Tensors an earlier source already had.
    pub shadowed: usize,
    pub dropped_by_map: usize,
}

/// What `convert` produced or found.
pub struct Converted {
    pub check: Check,
    pub stored: usize,
    pub dropped_by_map: usize,
    pub bytes: usize,
    /// Per source, in order.
    pub sources: Vec<SourceUse>,
    /// Stored tensor name -> index into `sources`.
    pub provenance: BTreeMap<String, usize>,
    /// Config settings kept from a source's own stored config where `--config` differs
    /// (`sampler.sigma_max = 0.25 (stereoflow-tiny says 1.0)`): a conversion never changes
    /// the model the weights were trained as.
    pub kept_settings: Vec<String>,
}

impl Converted {
    /// Where the stored tensors came from, by top-level module (`cnet`, `stage1`, ...).
    pub fn provenance_report(&self) -> String {
        let mut by_module: BTreeMap<&str, BTreeMap<usize, usize>> = BTreeMap::new();
        for (name, &src) in &self.provenance {
            let module = name.split('.').next().unwrap_or(name);
            *by_module.entry(module).or_default().entry(src).or_default() += 1;
        }
        let mut out = String::new();
        for (i, s) in self.sources.iter().enumerate() {
            out += &format!(
                "source {}: {}: {} stored, {} already given by an earlier source, {} dropped by its mapping\n",
                i + 1,
                s.path.display(),
                s.stored,
                s.shadowed,
                s.dropped_by_map
            );
        }
        for (module, srcs) in by_module {
            let from: Vec<String> = srcs
                .iter()
                .map(|(s, n)| format!("{n} from source {}", s + 1))
                .collect();
            out += &format!("  {module}.*: {}\n", from.join(", "));
        }
        out
    }
}

/// The config a converted StereoFlow weights file stores in its metadata, if `path` is one.
fn stored_config(path: &Path) -> Option<serde_json::Value> {
    let is_safetensors = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("safetensors"));
    if !is_safetensors {
        return None;
    }
    let header = crate::weights::manifest::read_safetensors_header(path).ok()?;
    serde_json::from_str(header.metadata.get("config")?).ok()
}

/// Takes into `config` every setting of `stored` whose key `config` has too and whose value
/// differs, recording each as `key = stored (config_name says value)`.
fn keep_stored_settings(
    config: &mut serde_json::Value,
    stored: &serde_json::Value,
    prefix: &str,
    config_name: &str,
    kept: &mut Vec<String>,
) {
    let (Some(ours), Some(theirs)) = (config.as_object_mut(), stored.as_object()) else {
        return;
    };
    for (key, value) in ours.iter_mut() {
        let Some(stored_value) = theirs.get(key) else {
            continue;
        };
        let path = format!("{prefix}{key}");
        if value.is_object() && stored_value.is_object() {
            keep_stored_settings(value, stored_value, &format!("{path}."), config_name, kept);
        } else if value != stored_value {
            kept.push(format!(
                "{path} = {stored_value} ({config_name} says {value})"
            ));
            *value = stored_value.clone();
        }
    }
}

/// Converts `input` to `output` for config `spec`. On a failed check nothing
/// is written and the error carries the report.
pub fn convert(
    input: &Path,
    output: &Path,
    spec: &Spec,
    mapping: &Mapping,
    dtype: DType,
) -> Result<Converted> {
    convert_sources(
        &[Source {
            path: input,
            mapping,
        }],
        output,
        spec,
        dtype,
    )
}

/// Converts `sources` (earlier ones first) into one file for config `spec`.
pub fn convert_sources(
    sources: &[Source],
    output: &Path,
    spec: &Spec,
    dtype: DType,
) -> Result<Converted> {
    if sources.is_empty() {
        bail!("no checkpoint to convert");
    }
    let mut tensors: BTreeMap<String, Tensor> = BTreeMap::new();
    let mut provenance: BTreeMap<String, usize> = BTreeMap::new();
    let mut uses = Vec::with_capacity(sources.len());
    for (index, src) in sources.iter().enumerate() {
        let raw = read_checkpoint(src.path)?;
        let mut used = SourceUse {
            path: src.path.to_path_buf(),
            ..Default::default()
        };
        let mut seen = std::collections::HashSet::new();
        for (name, t) in raw {
            let mut stripped = name.as_str();
            while let Some(rest) = stripped.strip_prefix("module.") {
                stripped = rest;
            }
            let Some(new_name) = src.mapping.apply(stripped) else {
                used.dropped_by_map += 1;
                continue;
            };
            if !seen.insert(new_name.clone()) {
                bail!(
                    "{}: two tensors map to the name {new_name:?}",
                    src.path.display()
                );
            }
            if tensors.contains_key(&new_name) {
                used.shadowed += 1;
                continue;
            }
            provenance.insert(new_name.clone(), index);
            tensors.insert(new_name, t);
        }
        uses.push(used);
    }
    let shapes: BTreeMap<String, Vec<usize>> = tensors
        .iter()
        .map(|(k, t)| (k.clone(), t.dims().to_vec()))
        .collect();
    let check = spec.check(&shapes);
    let shown = sources
        .iter()
        .map(|s| s.path.display().to_string())
        .collect::<Vec<_>>()
        .join(" + ");
    if !check.ok() {
        bail!(
            "{shown}: does not match config {}\n{}",
            spec.name,
            check.report(20).trim_end()
        );
    }
    provenance.retain(|name, _| check.matched.contains(name));
    for &i in provenance.values() {
        uses[i].stored += 1;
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
        .map(|(n, s, b)| {
            Ok((
                n.clone(),
                safetensors::tensor::TensorView::new(st_dtype, s.clone(), b)?,
            ))
        })
        .collect::<Result<_>>()?;
    let mut config: serde_json::Value = serde_json::from_str(&spec.config_json)?;
    let mut kept_settings = Vec::new();
    for src in sources {
        if let Some(stored) = stored_config(src.path) {
            keep_stored_settings(&mut config, &stored, "", &spec.name, &mut kept_settings);
        }
    }
    let file_name = |p: &Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let source_names: Vec<String> = sources.iter().map(|s| file_name(s.path)).collect();
    let by_tensor: serde_json::Map<String, serde_json::Value> = provenance
        .iter()
        .map(|(k, &i)| {
            (
                k.clone(),
                serde_json::Value::String(source_names[i].clone()),
            )
        })
        .collect();
    let metadata = HashMap::from([
        ("config".to_string(), config.to_string()),
        ("format".to_string(), "stereoflow-weights-1".to_string()),
        ("source".to_string(), source_names.join(" + ")),
        (
            "provenance".to_string(),
            serde_json::Value::Object(by_tensor).to_string(),
        ),
    ]);
    let bytes = safetensors::serialize(views, Some(metadata))?;
    write_bytes_atomic(output, &bytes)?;
    let dropped_by_map = uses.iter().map(|u| u.dropped_by_map).sum();
    Ok(Converted {
        kept_settings,
        check,
        stored: buffers.len(),
        dropped_by_map,
        bytes: bytes.len(),
        sources: uses,
        provenance,
    })
}

/// Little-endian bytes of a float tensor in `dtype` (f32 or f16).
fn tensor_bytes(t: &Tensor, dtype: DType) -> Result<Vec<u8>> {
    let flat = t.flatten_all()?;
    Ok(match dtype {
        DType::F16 => flat
            .to_dtype(DType::F16)?
            .to_vec1::<half::f16>()?
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
        DType::F32 => flat
            .to_dtype(DType::F32)?
            .to_vec1::<f32>()?
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
        other => bail!("unsupported output dtype {other:?}"),
    })
}
