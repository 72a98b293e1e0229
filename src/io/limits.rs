//! Ceilings every reader checks before it allocates.
//!
//! A file's header can claim any size; a reader first checks the claim
//! against these ceilings and against what the file itself can hold, so a
//! crafted file is refused with an error instead of ending the process in an
//! allocation failure.

use anyhow::{bail, Context, Result};
use std::path::Path;

/// Largest image or disparity map accepted: 2^28 pixels (16384 x 16384), far
/// above any stereo benchmark (Middlebury full size is 3000 x 2000 = 6 Mpx).
pub const MAX_PIXELS: u64 = 1 << 28;

/// Largest side of an image or map.
pub const MAX_SIDE: u64 = 1 << 17;

/// Largest tensor payload read from a checkpoint or weights file (16 GiB:
/// stereoflow-l in f32 is 1.5 GB).
pub const MAX_TENSOR_BYTES: u64 = 16 << 30;

/// Largest pickle program read from a `.pth` file (checkpoints of any size
/// keep their data outside the pickle: it only names the tensors).
pub const MAX_PICKLE_BYTES: u64 = 256 << 20;

/// Deepest nesting of containers a pickle may build (torch's state dicts
/// nest fewer than ten levels).
pub const MAX_PICKLE_DEPTH: usize = 256;

/// Most values a pickle may build, counting the copies its memo makes.
pub const MAX_PICKLE_VALUES: u64 = 50_000_000;

/// Checks a claimed `width x height` against the ceilings; `what` starts the error
/// (normally the file's path).
pub fn check_pixels(width: u64, height: u64, what: &str) -> Result<()> {
    if width == 0 || height == 0 {
        bail!("{what}: empty image ({width}x{height})");
    }
    if width > MAX_SIDE || height > MAX_SIDE || width.saturating_mul(height) > MAX_PIXELS {
        bail!("{what}: claims {width}x{height} pixels, more than this tool accepts ({MAX_PIXELS} pixels, {MAX_SIDE} per side)");
    }
    Ok(())
}

/// The product of `dims`, or None if it overflows u64.
pub fn checked_product(dims: &[usize]) -> Option<u64> {
    dims.iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64))
}

/// Largest pair list read (a million pairs of long paths is far below this).
pub const MAX_LIST_BYTES: u64 = 256 << 20;

/// Largest small text input read: calibration, mapping and configuration files.
pub const MAX_SMALL_TEXT_BYTES: u64 = 16 << 20;

/// Checks that `path` names a regular file (links followed) and returns its size. Readers
/// that seek, map or size their input take nothing else: a FIFO would block them and a
/// device such as `/dev/zero` never ends.
pub fn regular_file(path: &Path) -> Result<u64> {
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            bail!("{}: file not found", path.display())
        }
        Err(e) => return Err(e).with_context(|| format!("{}: cannot read", path.display())),
    };
    if meta.is_dir() {
        bail!("{}: is a folder; a file is expected here", path.display());
    }
    if !meta.is_file() {
        bail!(
            "{}: not a regular file (a FIFO, socket or device); a file is expected here",
            path.display()
        );
    }
    Ok(meta.len())
}

/// A regular file's bytes, refused beyond `max` before anything is read.
pub fn read_file(path: &Path, max: u64) -> Result<Vec<u8>> {
    let len = regular_file(path)?;
    if len > max {
        bail!(
            "{}: {len} bytes, more than this tool reads ({max})",
            path.display()
        );
    }
    std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))
}

/// A text file of at most `max` bytes, refused beyond (metadata can lie for special files).
pub fn read_text(path: &Path, max: u64) -> Result<String> {
    use std::io::Read;
    let file =
        std::fs::File::open(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let mut text = String::new();
    file.take(max + 1)
        .read_to_string(&mut text)
        .with_context(|| format!("{}: cannot read as text", path.display()))?;
    if text.len() as u64 > max {
        bail!("{}: larger than {max} bytes", path.display());
    }
    Ok(text)
}
