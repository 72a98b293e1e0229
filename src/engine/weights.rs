//! Reading a StereoFlow safetensors file: the tensors and the config stored in its metadata.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{bail, DType, Device, Result, Tensor};

use super::config::Config;

/// The inference tensors of a checkpoint, by their PyTorch names.
pub struct Weights {
    tensors: HashMap<String, Tensor>,
}

impl Weights {
    pub fn new(tensors: HashMap<String, Tensor>) -> Result<Self> {
        let tensors = tensors
            .into_iter()
            .map(|(k, v)| {
                // Integer tensors (num_batches_tracked) are never read; keep floats as f32.
                let v = if v.dtype().is_float() {
                    let v = v.to_dtype(DType::F32)?;
                    // A NaN or infinity in any weight reaches every pixel: refused here,
                    // named, rather than run into a map with no finite value.
                    let bad = v
                        .flatten_all()?
                        .to_vec1::<f32>()?
                        .iter()
                        .filter(|x| !x.is_finite())
                        .count();
                    if bad > 0 {
                        bail!("tensor `{k}` holds {bad} non-finite values (NaN or infinity)");
                    }
                    v
                } else {
                    v
                };
                Ok((k, v))
            })
            .collect::<Result<_>>()?;
        Ok(Self { tensors })
    }

    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        if device.is_cpu() {
            Self::new(read_tensors(path)?)
        } else {
            Self::new(candle_core::safetensors::load(path, device)?)
        }
    }

    pub fn get(&self, name: &str) -> Result<Tensor> {
        match self.tensors.get(name) {
            Some(t) => Ok(t.clone()),
            None => bail!("missing tensor `{name}` in the weights"),
        }
    }

    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// A safetensors file's header, checked against the file ([`crate::weights::manifest`]), as a candle error.
fn read_header(path: &Path) -> Result<crate::weights::manifest::SafetensorsHeader> {
    crate::weights::manifest::read_safetensors_header(path)
        .map_err(|e| candle_core::Error::Msg(format!("{e:#}")))
}

/// The `__metadata__` map of a safetensors file (empty when absent); the header is checked
/// against the file's length, so a truncated file is refused here.
pub fn read_metadata(path: &Path) -> Result<HashMap<String, String>> {
    let header = read_header(path)?;
    Ok(header.metadata.into_iter().collect())
}

/// The model config stored under the metadata key `config`.
pub fn read_config(path: &Path) -> Result<Config> {
    config_from_metadata(&read_metadata(path)?, &path.display().to_string())
}

/// The same for safetensors bytes in memory.
pub fn config_of_buffer(bytes: &[u8]) -> Result<Config> {
    let header = crate::weights::manifest::safetensors_header_of_buffer(bytes, "weights")
        .map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
    config_from_metadata(&header.metadata.into_iter().collect(), "weights")
}

/// Every tensor of a safetensors file, each read from the file straight into its own buffer,
/// the tensors in parallel, floats made f32 as they are read. (candle's `load` reads the whole
/// file into one buffer on one thread and then copies each tensor out of it: 1.1 s of
/// stereoflow-s's 290 MB, page faults and copies on one thread.) The header is checked
/// first: each tensor's bytes inside the file and the tensors one after another, so the
/// buffers together are no larger than the file.
fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    use rayon::prelude::*;
    let header = read_header(path)?;
    header
        .tensors
        .par_iter()
        .map(|(name, (dtype, shape))| {
            let (start, end) = header.byte_ranges[name];
            let fail = |e: std::io::Error| {
                candle_core::Error::Msg(format!(
                    "{}: cannot read tensor `{name}`: {e}",
                    path.display()
                ))
            };
            let read_into = |dst: &mut [u8]| -> Result<()> {
                use std::io::{Read, Seek, SeekFrom};
                let mut f = std::fs::File::open(path).map_err(fail)?;
                f.seek(SeekFrom::Start(start)).map_err(fail)?;
                f.read_exact(dst).map_err(fail)
            };
            let len = usize::try_from(end - start).map_err(|_| {
                candle_core::Error::Msg(format!(
                    "{}: tensor `{name}` is larger than this machine's address space",
                    path.display()
                ))
            })?;
            let tensor = if dtype == "F32" {
                let mut values = vec![0f32; len / 4];
                // SAFETY: the f32 buffer viewed as its bytes (any bytes are a valid f32;
                // safetensors stores little-endian, as the CPUs this runs on are).
                read_into(unsafe {
                    std::slice::from_raw_parts_mut(values.as_mut_ptr() as *mut u8, len)
                })?;
                Tensor::from_vec(values, shape.as_slice(), &Device::Cpu)?
            } else {
                // Other dtypes (small tensors) convert as candle's own load does.
                let st_dtype: safetensors::Dtype = serde_json::from_value(
                    serde_json::Value::String(dtype.clone()),
                )
                .map_err(|_| {
                    candle_core::Error::Msg(format!(
                        "{}: tensor `{name}` has dtype {dtype}, which is not supported",
                        path.display()
                    ))
                })?;
                let mut bytes = vec![0u8; len];
                read_into(&mut bytes)?;
                let view = safetensors::tensor::TensorView::new(st_dtype, shape.clone(), &bytes)
                    .map_err(|e| {
                        candle_core::Error::Msg(format!("{}: tensor `{name}`: {e}", path.display()))
                    })?;
                let t = candle_core::safetensors::Load::load(&view, &Device::Cpu).map_err(|e| {
                    candle_core::Error::Msg(format!("{}: tensor `{name}`: {e}", path.display()))
                })?;
                if t.dtype().is_float() {
                    t.to_dtype(DType::F32)?
                } else {
                    t
                }
            };
            Ok((name.clone(), tensor))
        })
        .collect()
}

fn config_from_metadata(meta: &HashMap<String, String>, file: &str) -> Result<Config> {
    let Some(text) = meta.get("config") else {
        bail!("{file}: no `config` in the safetensors metadata");
    };
    Config::from_json(text).map_err(candle_core::Error::wrap)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The parallel reader gives candle's tensors (floats as f32) for every dtype a checkpoint
    /// may hold, at any byte offset (the odd-sized u8 tensors put the others off alignment).
    #[test]
    fn read_tensors_matches_candles_load() {
        let dev = Device::Cpu;
        let mut tensors = HashMap::new();
        let mut seed = 1u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f32 / (1u64 << 31) as f32) * 8.0 - 4.0
        };
        for (i, shape) in [
            vec![3usize],
            vec![5, 7],
            vec![2, 3, 1, 9],
            vec![0, 4],
            vec![1],
        ]
        .into_iter()
        .enumerate()
        {
            let n: usize = shape.iter().product();
            let values: Vec<f32> = (0..n).map(|_| next()).collect();
            let t = Tensor::from_vec(values, shape.as_slice(), &dev).unwrap();
            tensors.insert(format!("f32.{i}"), t.clone());
            tensors.insert(format!("f16.{i}"), t.to_dtype(DType::F16).unwrap());
            tensors.insert(format!("bf16.{i}"), t.to_dtype(DType::BF16).unwrap());
            tensors.insert(format!("f64.{i}"), t.to_dtype(DType::F64).unwrap());
            tensors.insert(
                format!("i64.{i}"),
                (t * 100.0).unwrap().to_dtype(DType::I64).unwrap(),
            );
            tensors.insert(
                format!("u8.{i}"),
                Tensor::from_vec(
                    (0..n as u32 * 3 + 1).map(|v| v as u8).collect::<Vec<u8>>(),
                    n * 3 + 1,
                    &dev,
                )
                .unwrap(),
            );
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        candle_core::safetensors::save(&tensors, &path).unwrap();
        let ours = read_tensors(&path).unwrap();
        let candle = candle_core::safetensors::load(&path, &dev).unwrap();
        assert_eq!(ours.len(), candle.len());
        for (name, want) in candle {
            let got = &ours[&name];
            let want = if want.dtype().is_float() {
                want.to_dtype(DType::F32).unwrap()
            } else {
                want
            };
            assert_eq!(got.dtype(), want.dtype(), "{name}");
            assert_eq!(got.dims(), want.dims(), "{name}");
            let (g, w) = (
                got.flatten_all().unwrap().to_dtype(DType::F64).unwrap(),
                want.flatten_all().unwrap().to_dtype(DType::F64).unwrap(),
            );
            assert_eq!(
                g.to_vec1::<f64>().unwrap(),
                w.to_vec1::<f64>().unwrap(),
                "{name}"
            );
        }
    }

    /// A file cut short is refused with its name, before any tensor buffer is made.
    #[test]
    fn read_tensors_refuses_a_truncated_file() {
        let dev = Device::Cpu;
        let t = Tensor::arange(0f32, 1000.0, &dev).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        candle_core::safetensors::save(&HashMap::from([("t".to_string(), t)]), &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
        let err = read_tensors(&path)
            .expect_err("a truncated file must be refused")
            .to_string();
        assert!(
            err.contains("w.safetensors") && err.contains("truncated"),
            "{err}"
        );
    }
}
