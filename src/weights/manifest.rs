//! The weights contract: configs and tensor manifests from weights-spec/,
//! embedded in the binary so `convert` and `infer` need no repository.

use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

/// (name, config JSON, manifest JSON) of every shipped config.
const SHIPPED: [(&str, &str, &str); 7] = [
    (
        "stereoflow-l",
        include_str!("../../weights-spec/configs/stereoflow-l.json"),
        include_str!("../../weights-spec/manifests/stereoflow-l.json"),
    ),
    (
        "stereoflow-b",
        include_str!("../../weights-spec/configs/stereoflow-b.json"),
        include_str!("../../weights-spec/manifests/stereoflow-b.json"),
    ),
    (
        "stereoflow-s",
        include_str!("../../weights-spec/configs/stereoflow-s.json"),
        include_str!("../../weights-spec/manifests/stereoflow-s.json"),
    ),
    (
        "stereoflow-tiny",
        include_str!("../../weights-spec/configs/stereoflow-tiny.json"),
        include_str!("../../weights-spec/manifests/stereoflow-tiny.json"),
    ),
    (
        "stereoflow-tiny-vit",
        include_str!("../../weights-spec/configs/stereoflow-tiny-vit.json"),
        include_str!("../../weights-spec/manifests/stereoflow-tiny-vit.json"),
    ),
    (
        "stereoflow-tiny-lk",
        include_str!("../../weights-spec/configs/stereoflow-tiny-lk.json"),
        include_str!("../../weights-spec/manifests/stereoflow-tiny-lk.json"),
    ),
    (
        "stereoflow-cpu",
        include_str!("../../weights-spec/configs/stereoflow-cpu.json"),
        include_str!("../../weights-spec/manifests/stereoflow-cpu.json"),
    ),
];

pub fn config_names() -> Vec<&'static str> {
    SHIPPED.iter().map(|(n, _, _)| *n).collect()
}

#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: String,
    /// "inference" (read by the engine) or "training" (never needed to run).
    pub role: String,
}

impl TensorSpec {
    pub fn is_inference(&self) -> bool {
        self.role == "inference"
    }
}

#[derive(Clone, Debug, Deserialize)]
pub struct Manifest {
    pub config: String,
    pub tensors: Vec<TensorSpec>,
}

/// A config and its manifest.
#[derive(Clone, Debug)]
pub struct Spec {
    pub name: String,
    /// The config exactly as in weights-spec/configs (stored in converted files).
    pub config_json: String,
    pub manifest: Manifest,
}

impl Spec {
    /// A shipped config by name (e.g. `stereoflow-s`).
    pub fn shipped(name: &str) -> Result<Spec> {
        let (n, cfg, man) = SHIPPED
            .iter()
            .find(|(n, _, _)| *n == name)
            .with_context(|| {
                format!(
                    "unknown config {name:?} (known: {})",
                    config_names().join(", ")
                )
            })?;
        let manifest: Manifest = serde_json::from_str(man)
            .with_context(|| format!("manifest of {n} is not valid JSON"))?;
        Ok(Spec {
            name: n.to_string(),
            config_json: cfg.to_string(),
            manifest,
        })
    }

    /// The spec named by a config JSON (e.g. from a weights file's metadata).
    pub fn from_config_json(config_json: &str) -> Result<Spec> {
        let v: serde_json::Value =
            serde_json::from_str(config_json).context("stored config is not valid JSON")?;
        let name = v
            .get("name")
            .and_then(|n| n.as_str())
            .context("stored config has no \"name\"")?;
        let mut spec = Spec::shipped(name)?;
        spec.config_json = config_json.to_string();
        Ok(spec)
    }

    /// Compares tensor shapes against the manifest.
    pub fn check(&self, shapes: &BTreeMap<String, Vec<usize>>) -> Check {
        let mut c = Check::default();
        for t in &self.manifest.tensors {
            match shapes.get(&t.name) {
                None if t.is_inference() => c.missing.push(t.name.clone()),
                None => {}
                Some(s) if *s != t.shape => {
                    c.wrong_shape
                        .push((t.name.clone(), s.clone(), t.shape.clone()))
                }
                Some(_) if t.is_inference() => c.matched.push(t.name.clone()),
                Some(_) => c.training_only.push(t.name.clone()),
            }
        }
        let known: std::collections::HashSet<&str> = self
            .manifest
            .tensors
            .iter()
            .map(|t| t.name.as_str())
            .collect();
        c.unexpected = shapes
            .keys()
            .filter(|k| !known.contains(k.as_str()))
            .cloned()
            .collect();
        c
    }
}

/// The outcome of checking a set of tensors against a manifest.
#[derive(Clone, Debug, Default)]
pub struct Check {
    pub matched: Vec<String>,
    pub training_only: Vec<String>,
    pub missing: Vec<String>,
    /// (name, found, expected)
    pub wrong_shape: Vec<(String, Vec<usize>, Vec<usize>)>,
    pub unexpected: Vec<String>,
}

impl Check {
    /// Usable for inference: nothing required missing, nothing mis-shaped.
    pub fn ok(&self) -> bool {
        self.missing.is_empty() && self.wrong_shape.is_empty()
    }

    /// A human-readable report; `limit` caps each list.
    pub fn report(&self, limit: usize) -> String {
        let mut out = format!(
            "{} inference tensors matched, {} training-only, {} missing, {} wrong shape, {} unexpected\n",
            self.matched.len(),
            self.training_only.len(),
            self.missing.len(),
            self.wrong_shape.len(),
            self.unexpected.len()
        );
        let list = |out: &mut String, title: &str, items: Vec<String>| {
            if items.is_empty() {
                return;
            }
            out.push_str(&format!("{title}:\n"));
            for item in items.iter().take(limit) {
                out.push_str(&format!("  {item}\n"));
            }
            if items.len() > limit {
                out.push_str(&format!("  ... and {} more\n", items.len() - limit));
            }
        };
        list(&mut out, "missing (required)", self.missing.clone());
        list(
            &mut out,
            "wrong shape",
            self.wrong_shape
                .iter()
                .map(|(n, f, e)| format!("{n}: found {f:?}, expected {e:?}"))
                .collect(),
        );
        list(&mut out, "unexpected (not stored)", self.unexpected.clone());
        out
    }
}

/// The header of a safetensors file, checked against the file's length.
#[derive(Debug, Clone)]
pub struct SafetensorsHeader {
    pub tensors: BTreeMap<String, (String, Vec<usize>)>,
    /// Each tensor's bytes in the file: [start, end) counted from the file's first byte.
    pub byte_ranges: BTreeMap<String, (u64, u64)>,
    pub metadata: BTreeMap<String, String>,
    pub data_bytes: u64,
}

pub fn read_safetensors_header(path: &Path) -> Result<SafetensorsHeader> {
    crate::io::limits::regular_file(path)?;
    let mut f =
        std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let file_len = f.metadata()?.len();
    let mut len_bytes = [0u8; 8];
    f.read_exact(&mut len_bytes)
        .with_context(|| format!("{}: not a safetensors file (too short)", path.display()))?;
    let n = u64::from_le_bytes(len_bytes);
    if n > 100_000_000 || 8 + n > file_len {
        bail!(
            "{}: not a safetensors file (header length {n} for a {file_len}-byte file)",
            path.display()
        );
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)?;
    parse_safetensors_header(&header, file_len, &path.display().to_string())
}

/// The header of a safetensors file held in memory (e.g. the embedded default model).
pub fn safetensors_header_of_buffer(bytes: &[u8], name: &str) -> Result<SafetensorsHeader> {
    let n = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
        .with_context(|| format!("{name}: not a safetensors file (too short)"))?;
    if n > 100_000_000 || 8 + n > bytes.len() as u64 {
        bail!(
            "{name}: not a safetensors file (header length {n} for a {}-byte file)",
            bytes.len()
        );
    }
    parse_safetensors_header(&bytes[8..8 + n as usize], bytes.len() as u64, name)
}

/// Parses the JSON header (`header`, of a file of `file_len` bytes) and checks that every
/// tensor's data lies inside the file.
fn parse_safetensors_header(header: &[u8], file_len: u64, file: &str) -> Result<SafetensorsHeader> {
    let n = header.len() as u64;
    let value: serde_json::Value = serde_json::from_slice(header)
        .with_context(|| format!("{}: not a safetensors file (header is not JSON)", file))?;
    let obj = value
        .as_object()
        .with_context(|| format!("{}: safetensors header is not an object", file))?;
    let mut tensors = BTreeMap::new();
    let mut byte_ranges = BTreeMap::new();
    let mut metadata = BTreeMap::new();
    for (name, v) in obj {
        if name == "__metadata__" {
            for (k, mv) in v.as_object().into_iter().flatten() {
                metadata.insert(k.clone(), mv.as_str().unwrap_or_default().to_string());
            }
            continue;
        }
        let bad = || format!("{}: tensor {name:?} has a malformed entry", file);
        let dtype = v
            .get("dtype")
            .and_then(|d| d.as_str())
            .with_context(bad)?
            .to_string();
        let shape: Vec<usize> = v
            .get("shape")
            .and_then(|s| s.as_array())
            .with_context(bad)?
            .iter()
            .map(|x| x.as_u64().and_then(|u| usize::try_from(u).ok()))
            .collect::<Option<_>>()
            .with_context(bad)?;
        let offsets = v
            .get("data_offsets")
            .and_then(|o| o.as_array())
            .with_context(bad)?;
        let (start, end) = match offsets.as_slice() {
            [s, e] => (s.as_u64().with_context(bad)?, e.as_u64().with_context(bad)?),
            _ => bail!(
                "{}: tensor {name:?} has a malformed entry (data_offsets is not [start, end])",
                file
            ),
        };
        if start > end {
            bail!(
                "{}: tensor {name:?} has data_offsets [{start}, {end}] (start after end)",
                file
            );
        }
        // The stored bytes must be exactly what the dtype and shape need.
        let elem = dtype_bytes(&dtype)
            .with_context(|| format!("{}: tensor {name:?} has an unknown dtype {dtype:?}", file))?;
        let needed = crate::io::limits::checked_product(&shape).and_then(|n| n.checked_mul(elem));
        if needed != Some(end - start) {
            let needed = needed
                .map(|n| n.to_string())
                .unwrap_or_else(|| "more than 2^64".into());
            bail!("{}: tensor {name:?} is {dtype} of shape {shape:?} ({needed} bytes) but its data_offsets span {} bytes", file, end - start);
        }
        // Offsets come from the file: any sum past the file's end is refused, not wrapped.
        let Some(file_end) = end.checked_add(8 + n).filter(|&e| e <= file_len) else {
            bail!("{}: truncated safetensors file (tensor {name:?} ends at byte {}, the file has {file_len})", file, end as u128 + 8 + n as u128);
        };
        tensors.insert(name.clone(), (dtype, shape));
        byte_ranges.insert(name.clone(), (8 + n + start, file_end));
    }
    // The tensors tile the data from its start, one after another (as the format requires
    // and candle checks): overlapping entries would let a small file ask for any amount of
    // memory, one buffer per entry, when its tensors are read.
    let mut spans: Vec<(u64, u64, &String)> = byte_ranges
        .iter()
        .map(|(name, &(s, e))| (s, e, name))
        .collect();
    spans.sort_unstable();
    let mut expected = 8 + n;
    for (s, e, name) in spans {
        if s != expected {
            bail!("{}: tensor {name:?} starts at data byte {} where the previous one ends at {} (overlapping or gapped tensors)", file, s - 8 - n, expected - 8 - n);
        }
        expected = e;
    }
    Ok(SafetensorsHeader {
        tensors,
        byte_ranges,
        metadata,
        data_bytes: expected - 8 - n,
    })
}

/// Bytes per element of a safetensors dtype name.
fn dtype_bytes(dtype: &str) -> Option<u64> {
    Some(match dtype {
        "BOOL" | "U8" | "I8" | "F8_E4M3" | "F8_E5M2" | "F8_E8M0" => 1,
        "U16" | "I16" | "F16" | "BF16" => 2,
        "U32" | "I32" | "F32" => 4,
        "U64" | "I64" | "F64" => 8,
        _ => return None,
    })
}

/// Reads the config stored in a converted safetensors file and checks its
/// tensors against the config's manifest.
pub fn check_weights_file(path: &Path) -> Result<(Spec, Check)> {
    check_weights_header(read_safetensors_header(path)?, &path.display().to_string())
}

/// The same check for a header already read (`name` says which file in errors).
pub fn check_weights_header(header: SafetensorsHeader, name: &str) -> Result<(Spec, Check)> {
    let cfg = header.metadata.get("config").with_context(|| {
        format!(
            "{name}: no config in the metadata (convert the checkpoint with `stereoflow convert`)"
        )
    })?;
    let spec = Spec::from_config_json(cfg).with_context(|| format!("{name}: unusable config"))?;
    let shapes = header
        .tensors
        .into_iter()
        .map(|(k, (_, s))| (k, s))
        .collect();
    let check = spec.check(&shapes);
    if !check.ok() {
        bail!(
            "{name}: weights do not match config {}: {}",
            spec.name,
            check.report(5).replace('\n', "; ")
        );
    }
    Ok((spec, check))
}

#[cfg(test)]
mod header_tests {
    use super::*;

    /// A safetensors file of the given header entries (JSON object body) and data bytes.
    fn file(entries: &str, data: usize) -> Vec<u8> {
        let header = format!("{{{entries}}}");
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend(header.as_bytes());
        bytes.resize(bytes.len() + data, 0);
        bytes
    }

    #[test]
    fn tensors_must_tile_the_data_in_order() {
        let ok = file(
            r#""b":{"dtype":"F32","shape":[2],"data_offsets":[8,16]},"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}"#,
            16,
        );
        let h = safetensors_header_of_buffer(&ok, "w").unwrap();
        let n = u64::from_le_bytes(ok[..8].try_into().unwrap());
        assert_eq!(h.byte_ranges["a"], (8 + n, 16 + n));
        assert_eq!(h.byte_ranges["b"], (16 + n, 24 + n));
        // Two entries over the same bytes (a small file asking for one buffer per entry).
        let shared = file(
            r#""a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}"#,
            8,
        );
        let e = format!(
            "{:#}",
            safetensors_header_of_buffer(&shared, "w.safetensors").unwrap_err()
        );
        assert!(
            e.contains("w.safetensors") && e.contains("overlapping"),
            "{e}"
        );
        let gap = file(
            r#""a":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}"#,
            12,
        );
        let e = format!(
            "{:#}",
            safetensors_header_of_buffer(&gap, "w.safetensors").unwrap_err()
        );
        assert!(e.contains("gapped"), "{e}");
    }

    /// Offsets near 2^64 are refused as past the file's end, not wrapped (nor a panic in
    /// debug builds).
    #[test]
    fn huge_offsets_do_not_wrap() {
        let max = u64::MAX;
        let huge = file(
            &format!(
                r#""a":{{"dtype":"U8","shape":[4],"data_offsets":[{},{max}]}}"#,
                max - 4
            ),
            8,
        );
        let e = format!(
            "{:#}",
            safetensors_header_of_buffer(&huge, "w.safetensors").unwrap_err()
        );
        assert!(
            e.contains("w.safetensors") && e.contains("truncated"),
            "{e}"
        );
    }
}
