//! PyTorch zip checkpoints (`torch.save` since 1.6), read safely.
//!
//! candle's reader (candle_core::pickle) trusts the file: a pickle that nests
//! deeply overflows the stack, one whose memo copies values explodes in
//! memory, and a tensor whose shape exceeds its storage is allocated before
//! the short read fails. So before candle sees the file, this module checks
//! the archive's entries, scans the pickle program for its nesting depth and
//! value count (simulating the machine's stack without building anything),
//! and checks every tensor's shape against the bytes its storage holds. Each
//! error names the file and what is wrong with it.

use crate::io::limits::{
    checked_product, MAX_PICKLE_BYTES, MAX_PICKLE_DEPTH, MAX_PICKLE_VALUES, MAX_TENSOR_BYTES,
};
use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

/// Reads every tensor of a checkpoint: the top-level dict, or the one nested
/// under `state_dict` or `model`, whichever holds tensors.
pub fn read_pth(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let shown = path.display();
    crate::io::limits::regular_file(path)?;
    let file = std::fs::File::open(path).with_context(|| format!("{shown}: cannot open"))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| anyhow::anyhow!("{shown}: not a readable zip archive: {e}"))?;
    let mut entry_sizes: HashMap<String, u64> = HashMap::new();
    let mut pickles = Vec::new();
    for i in 0..zip.len() {
        let entry = zip
            .by_index_raw(i)
            .map_err(|e| anyhow::anyhow!("{shown}: damaged zip entry {i}: {e}"))?;
        let name = entry
            .name()
            .map_err(|e| anyhow::anyhow!("{shown}: damaged zip entry {i}: {e}"))?
            .to_string();
        if name.ends_with("data.pkl") {
            if entry.size() > MAX_PICKLE_BYTES {
                bail!("{shown}: {name} claims {} bytes, more than a checkpoint's pickle needs ({MAX_PICKLE_BYTES})", entry.size());
            }
            pickles.push(name.clone());
        }
        entry_sizes.insert(name, entry.size());
    }
    if pickles.is_empty() {
        bail!("{shown}: no data.pkl in the archive (not a torch.save checkpoint)");
    }
    for name in &pickles {
        let mut program = Vec::new();
        let entry = zip
            .by_name(name)
            .map_err(|e| anyhow::anyhow!("{shown}: cannot read {name}: {e}"))?;
        entry
            .take(MAX_PICKLE_BYTES + 1)
            .read_to_end(&mut program)
            .map_err(|e| anyhow::anyhow!("{shown}: cannot read {name}: {e}"))?;
        scan_pickle(&program).with_context(|| format!("{shown}: {name} is not a usable pickle"))?;
    }
    let mut last_error = None;
    // Nested dicts first: a top-level dict of dicts holds no tensors itself.
    for key in [Some("state_dict"), Some("model"), None] {
        let loaded = crate::io::panic_guard::catch(|| load_checked(path, key, &entry_sizes))
            .unwrap_or_else(|| Err(anyhow::anyhow!("the pickle reader failed on this file")));
        match loaded {
            Ok(tensors) if !tensors.is_empty() => return Ok(tensors),
            Ok(_) => {}
            // A missing key is expected while looking for the state dict; keep the real causes.
            Err(e)
                if key.is_some()
                    && e.to_string()
                        .contains(&format!("key {} not found", key.unwrap_or_default())) => {}
            Err(e) => last_error = Some(e),
        }
    }
    match last_error {
        Some(e) => Err(e.context(format!("{shown}: not a usable checkpoint"))),
        None => bail!("{shown}: no tensors found (looked at the top level and under \"state_dict\" and \"model\")"),
    }
}

/// Loads the tensors under `key` after checking each against its storage entry.
fn load_checked(
    path: &Path,
    key: Option<&str>,
    entry_sizes: &HashMap<String, u64>,
) -> Result<Vec<(String, Tensor)>> {
    let pth =
        candle_core::pickle::PthTensors::new(path, key).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut names: Vec<&String> = pth.tensor_infos().keys().collect();
    names.sort();
    let mut total = 0u64;
    for name in &names {
        let info = &pth.tensor_infos()[*name];
        let layout = &info.layout;
        let elem = info.dtype.size_in_bytes() as u64;
        // Elements the layout spans from its first one (strides are in elements); candle
        // keeps the storage offset in bytes, already multiplied by the element size.
        let span = layout
            .dims()
            .iter()
            .zip(layout.stride())
            .try_fold(0u64, |acc, (&d, &s)| {
                if d == 0 {
                    Some(acc)
                } else {
                    (d as u64 - 1)
                        .checked_mul(s as u64)
                        .and_then(|x| acc.checked_add(x))
                }
            })
            .and_then(|last| {
                if checked_product(layout.dims()) == Some(0) {
                    Some(0)
                } else {
                    last.checked_add(1)
                }
            });
        let needed = span
            .and_then(|n| n.checked_mul(elem))
            .and_then(|b| b.checked_add(layout.start_offset() as u64));
        let stored = entry_sizes.get(&info.path).copied();
        match (needed, stored) {
            (_, None) => bail!(
                "tensor {name:?}: its storage {} is missing from the archive",
                info.path
            ),
            (None, _) => bail!("tensor {name:?}: shape {:?} is too large", layout.dims()),
            (Some(n), Some(s)) if n > s => {
                bail!(
                    "tensor {name:?}: shape {:?} of {:?} needs {n} bytes, its storage {} holds {s}",
                    layout.dims(),
                    info.dtype,
                    info.path
                )
            }
            (Some(n), _) => total = total.saturating_add(n),
        }
    }
    if total > MAX_TENSOR_BYTES {
        bail!("its tensors hold {total} bytes, more than this tool loads ({MAX_TENSOR_BYTES})");
    }
    let mut tensors = Vec::with_capacity(names.len());
    for name in names {
        let t = pth
            .get(name)
            .map_err(|e| anyhow::anyhow!("tensor {name:?}: {e}"))?;
        if let Some(t) = t {
            tensors.push((name.clone(), t));
        }
    }
    Ok(tensors)
}

/// What the scan knows of one value on the pickle stack: how deeply it nests
/// and how many values building it takes (candle copies values out of the memo).
#[derive(Clone, Copy)]
struct Shape {
    depth: usize,
    values: u64,
}

const LEAF: Shape = Shape {
    depth: 1,
    values: 1,
};

/// Runs the pickle program's stack effects without building values, refusing
/// programs that nest deeper than [`MAX_PICKLE_DEPTH`] or build more than
/// [`MAX_PICKLE_VALUES`] values, and programs that are truncated or malformed.
pub fn scan_pickle(program: &[u8]) -> Result<()> {
    let mut stack: Vec<Shape> = Vec::new();
    let mut marks: Vec<usize> = Vec::new();
    let mut memo: HashMap<u64, Shape> = HashMap::new();
    let mut pos = 0usize;
    let take = |pos: &mut usize, n: u64| -> Result<std::ops::Range<usize>> {
        let n = usize::try_from(n)
            .ok()
            .filter(|&n| n <= program.len() - *pos)
            .context("truncated (an argument runs past the end)")?;
        let r = *pos..*pos + n;
        *pos += n;
        Ok(r)
    };
    let uint = |pos: &mut usize, n: u64| -> Result<u64> {
        let r = take(pos, n)?;
        Ok(program[r]
            .iter()
            .rev()
            .fold(0u64, |acc, &b| (acc << 8) | b as u64))
    };
    let line = |pos: &mut usize| -> Result<&[u8]> {
        let end = program[*pos..]
            .iter()
            .position(|&b| b == b'\n')
            .context("truncated (a text argument has no end of line)")?;
        let text = &program[*pos..*pos + end];
        *pos += end + 1;
        Ok(text)
    };
    let text_key = |text: &[u8]| -> Result<u64> {
        std::str::from_utf8(text)
            .ok()
            .and_then(|t| t.trim().parse::<u64>().ok())
            .context("malformed (a memo key is not a number)")
    };
    let pop = |stack: &mut Vec<Shape>| {
        stack
            .pop()
            .context("malformed (an opcode pops an empty stack)")
    };
    // Everything above the topmost mark, combined into one container's shape.
    let pop_mark = |stack: &mut Vec<Shape>, marks: &mut Vec<usize>| -> Result<Shape> {
        let at = marks.pop().context("malformed (no mark to pop to)")?;
        let items = stack.split_off(at.min(stack.len()));
        Ok(combine(&items))
    };
    loop {
        let op = *program.get(pos).context("truncated (no STOP opcode)")?;
        pos += 1;
        match op {
            b'.' => return Ok(()),
            b'(' => marks.push(stack.len()),
            // Values that take an argument and push a leaf.
            b'F' | b'I' | b'L' | b'S' | b'V' | b'P' => {
                line(&mut pos)?;
                stack.push(LEAF)
            }
            b'c' => {
                line(&mut pos)?;
                line(&mut pos)?;
                stack.push(LEAF)
            }
            b'J' | 0x84 => {
                take(&mut pos, 4)?;
                stack.push(LEAF)
            }
            b'K' | 0x82 => {
                take(&mut pos, 1)?;
                stack.push(LEAF)
            }
            b'M' | 0x83 => {
                take(&mut pos, 2)?;
                stack.push(LEAF)
            }
            b'G' => {
                take(&mut pos, 8)?;
                stack.push(LEAF)
            }
            b'N' | 0x88 | 0x89 | b'}' | b']' | b')' | 0x8f | 0x97 => stack.push(LEAF),
            // Length-prefixed data.
            b'T' | b'X' | b'B' | 0x8b => {
                let n = uint(&mut pos, 4)?;
                take(&mut pos, n)?;
                stack.push(LEAF)
            }
            b'U' | b'C' | 0x8c | 0x8a => {
                let n = uint(&mut pos, 1)?;
                take(&mut pos, n)?;
                stack.push(LEAF)
            }
            0x8d | 0x8e | 0x96 => {
                let n = uint(&mut pos, 8)?;
                take(&mut pos, n)?;
                stack.push(LEAF)
            }
            // Memo.
            b'p' | b'q' | b'r' | 0x94 => {
                let key = match op {
                    b'p' => text_key(line(&mut pos)?)?,
                    b'q' => uint(&mut pos, 1)?,
                    b'r' => uint(&mut pos, 4)?,
                    _ => memo.len() as u64,
                };
                let top = *stack.last().context("malformed (PUT on an empty stack)")?;
                memo.insert(key, top);
            }
            b'g' | b'h' | b'j' => {
                let key = match op {
                    b'g' => text_key(line(&mut pos)?)?,
                    b'h' => uint(&mut pos, 1)?,
                    _ => uint(&mut pos, 4)?,
                };
                let got = *memo.get(&key).with_context(|| {
                    format!("malformed (memo entry {key} is read before it is written)")
                })?;
                stack.push(got)
            }
            // Stack manipulation.
            b'0' => {
                pop(&mut stack)?;
            }
            b'1' => {
                pop_mark(&mut stack, &mut marks)?;
            }
            b'2' => {
                let top = *stack.last().context("malformed (DUP on an empty stack)")?;
                stack.push(top)
            }
            0x80 => {
                take(&mut pos, 1)?;
            }
            0x95 => {
                take(&mut pos, 8)?;
            }
            0x98 => {}
            // Containers built from the items above a mark.
            b'd' | b'l' | b't' | 0x91 => {
                let items = pop_mark(&mut stack, &mut marks)?;
                stack.push(nest(items))
            }
            b'o' | b'i' => {
                if op == b'i' {
                    line(&mut pos)?;
                    line(&mut pos)?;
                }
                let items = pop_mark(&mut stack, &mut marks)?;
                stack.push(nest(items))
            }
            // Items added to the container below a mark.
            b'e' | b'u' | 0x90 => {
                let items = pop_mark(&mut stack, &mut marks)?;
                let target = stack
                    .last_mut()
                    .context("malformed (no container to add to)")?;
                *target = grow(*target, items);
            }
            b'a' | b's' | b'b' => {
                let mut items = vec![pop(&mut stack)?];
                if op == b's' {
                    items.push(pop(&mut stack)?);
                }
                let target = stack
                    .last_mut()
                    .context("malformed (no container to add to)")?;
                *target = grow(*target, combine(&items));
            }
            // Calls and small tuples: pop n, push one value holding them.
            b'Q' | 0x85 | b'R' | 0x81 | 0x86 | 0x93 | 0x87 | 0x92 => {
                let n = match op {
                    b'Q' | 0x85 => 1,
                    b'R' | 0x81 | 0x86 | 0x93 => 2,
                    _ => 3,
                };
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(pop(&mut stack)?);
                }
                stack.push(nest(combine(&items)))
            }
            other => bail!(
                "malformed (unknown opcode 0x{other:02x} at byte {})",
                pos - 1
            ),
        }
        if let Some(top) = stack.last() {
            if top.depth > MAX_PICKLE_DEPTH {
                bail!("it nests more than {MAX_PICKLE_DEPTH} levels deep");
            }
            if top.values > MAX_PICKLE_VALUES {
                bail!("it builds more than {MAX_PICKLE_VALUES} values");
            }
        }
        if stack.len() > MAX_PICKLE_VALUES as usize || marks.len() > MAX_PICKLE_VALUES as usize {
            bail!("its stack holds more than {MAX_PICKLE_VALUES} values");
        }
    }
}

/// The shape of a group of sibling values (no container of its own yet).
fn combine(items: &[Shape]) -> Shape {
    Shape {
        depth: items.iter().map(|s| s.depth).max().unwrap_or(0),
        values: items
            .iter()
            .fold(0u64, |acc, s| acc.saturating_add(s.values)),
    }
}

/// A container holding `inner`.
fn nest(inner: Shape) -> Shape {
    Shape {
        depth: inner.depth + 1,
        values: inner.values.saturating_add(1),
    }
}

/// A container that receives more items.
fn grow(container: Shape, added: Shape) -> Shape {
    Shape {
        depth: container.depth.max(added.depth + 1),
        values: container.values.saturating_add(added.values),
    }
}
