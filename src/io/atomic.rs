//! Write-to-temporary-then-rename, so readers never see a partial file.
//!
//! What a target that already exists gets:
//! - a regular file is replaced atomically (temporary file in the same
//!   folder, renamed over it);
//! - a symbolic link to a regular file, or to nothing, is itself replaced: the
//!   file it points to, which may lie anywhere, is never written;
//! - a special file (a FIFO, a device, a pipe), or a link to one such as
//!   `/dev/stdout`, is written through, never replaced by a regular file; its
//!   write errors (`/dev/full`) are errors.
//!
//! Temporary files are registered with [`crate::interrupt`] while they exist,
//! so SIGINT or SIGTERM removes them, and each is held under an exclusive
//! advisory lock (flock) until it is renamed or removed: a later run's
//! `--skip-existing` removes only the temporary files nobody holds, so a live
//! run writing the same folder keeps its own.

use anyhow::{Context, Result};
use std::io::{BufWriter, Cursor, Seek, Write};
use std::path::{Path, PathBuf};

/// What a writer fills: a buffered file or a memory buffer, both seekable (EXR needs it).
pub trait Sink: Write + Seek {}
impl<T: Write + Seek> Sink for T {}

/// Name prefix and suffix of this tool's temporary files (`.NAME.XXXXXX.tmp`).
const TMP_SUFFIX: &str = ".tmp";

/// A file written but not yet in place: [`Staged::commit`] puts it there; dropping it
/// removes the temporary file.
pub struct Staged(Option<Pending>);

enum Pending {
    Temp {
        tmp: tempfile::TempPath,
        target: PathBuf,
        shown: PathBuf,
        /// The temporary file's lock, held until it is renamed or removed.
        _lock: Option<std::fs::File>,
    },
    Through {
        target: PathBuf,
        bytes: Vec<u8>,
    },
}

impl Staged {
    /// Moves the file into place (or writes it through to a non-regular target).
    pub fn commit(mut self) -> Result<()> {
        match self.0.take() {
            Some(Pending::Temp {
                tmp, target, shown, ..
            }) => crate::interrupt::with_registry(|reg| {
                let tmp_path = tmp.to_path_buf();
                let done = tmp.persist(&target);
                reg.retain(|p| p != &tmp_path);
                done.map(|_| ()).map_err(|e| {
                    anyhow::anyhow!("{}: cannot rename into place: {}", shown.display(), e.error)
                })
            }),
            Some(Pending::Through { target, bytes }) => {
                let mut f = std::fs::OpenOptions::new()
                    .write(true)
                    .open(&target)
                    .with_context(|| format!("{}: cannot open for writing", target.display()))?;
                f.write_all(&bytes)
                    .and_then(|_| f.flush())
                    .with_context(|| format!("{}: write failed", target.display()))
            }
            None => Ok(()),
        }
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        if let Some(Pending::Temp { tmp, .. }) = self.0.take() {
            crate::interrupt::with_registry(|reg| {
                let path = tmp.to_path_buf();
                drop(tmp); // removes the file
                reg.retain(|p| p != &path);
            });
        }
    }
}

/// Where bytes for `path` really go.
enum Target {
    /// A regular file (or none yet) at this path, to be replaced atomically.
    Replace(PathBuf),
    /// A FIFO, device or other special file: written through.
    Through(PathBuf),
}

fn target_of(path: &Path) -> Result<Target> {
    // The kernel's names for open files (`/dev/stdout`, `/dev/fd/N`, `/proc/self/fd/N`) are
    // written through whatever they lead to: replacing such a link would replace the name
    // for every program, and a shell's redirection keeps writing to the file it opened.
    if path.starts_with("/dev") || path.starts_with("/proc") {
        return Ok(Target::Through(path.to_path_buf()));
    }
    let Ok(meta) = std::fs::symlink_metadata(path) else {
        return Ok(Target::Replace(path.to_path_buf()));
    };
    // What the name leads to, links followed (a dangling link leads nowhere). The kernel
    // follows `/dev/stdout -> /proc/self/fd/1` to the pipe even where the link's text
    // names no file.
    let reached = if meta.file_type().is_symlink() {
        std::fs::metadata(path).ok()
    } else {
        Some(meta)
    };
    Ok(match reached {
        Some(m) if m.is_dir() => anyhow::bail!("{}: is a folder, not a file", path.display()),
        Some(m) if !m.is_file() => Target::Through(path.to_path_buf()),
        _ => Target::Replace(path.to_path_buf()),
    })
}

/// Writes `fill`'s output for `path` to a temporary file beside it (or to memory for a
/// special file) without touching `path` yet. Missing parent folders are created.
pub fn stage<F>(path: &Path, fill: F) -> Result<Staged>
where
    F: FnOnce(&mut dyn Sink) -> Result<()>,
{
    let target = match target_of(path)? {
        Target::Through(target) => {
            let mut buf = Cursor::new(Vec::new());
            fill(&mut buf).with_context(|| format!("{}: write failed", path.display()))?;
            return Ok(Staged(Some(Pending::Through {
                target,
                bytes: buf.into_inner(),
            })));
        }
        Target::Replace(target) => target,
    };
    let dir = match target.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("{}: cannot create output folder", dir.display()))?;
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let prefix = format!(".{name}.");
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(TMP_SUFFIX);
    // Temporary files are private (0600) by default; outputs are ordinary files.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o644));
    }
    // Created and registered in one step, so an interrupt never misses it.
    let (file, tmp, lock) = crate::interrupt::with_registry(|reg| -> Result<_> {
        let tmp = builder
            .tempfile_in(&dir)
            .with_context(|| format!("{}: cannot create a file in this folder", dir.display()))?;
        let (file, tmp) = tmp.into_parts();
        // The lock belongs to the open file, which the writer and this clone share.
        let lock = file.try_clone().ok().filter(lock_exclusive);
        reg.push(tmp.to_path_buf());
        Ok((file, tmp, lock))
    })?;
    let staged = Staged(Some(Pending::Temp {
        tmp,
        target,
        shown: path.to_path_buf(),
        _lock: lock,
    }));
    let mut writer = BufWriter::new(file);
    fill(&mut writer)
        .and_then(|_| Ok(writer.flush()?))
        .with_context(|| format!("{}: write failed", path.display()))?;
    Ok(staged)
}

/// Writes `path` atomically: see the module notes. On any error `path` is left as it was.
pub fn write_atomic<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut dyn Sink) -> Result<()>,
{
    stage(path, fill)?.commit()
}

/// Atomically writes a byte buffer.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |w| Ok(w.write_all(bytes)?))
}

/// The name that means standard output for a result file (`--json -`), as in jq and ripgrep.
pub const STDOUT: &str = "-";

/// Whether `path` names this process's standard output: [`STDOUT`] or one of the kernel's
/// names for it.
pub fn is_stdout(path: &Path) -> bool {
    ["-", "/dev/stdout", "/dev/fd/1", "/proc/self/fd/1"]
        .iter()
        .any(|s| path.as_os_str() == *s)
}

/// Writes several files so that either all are in place or none is touched
/// (up to a rename failing midway, which leaves the earlier ones in place). A file named
/// [`STDOUT`] goes to standard output, after every other file is staged.
pub fn write_all_atomic(files: &[(&Path, &[u8])]) -> Result<()> {
    let (to_stdout, to_files): (Vec<_>, Vec<_>) =
        files.iter().partition(|(p, _)| p.as_os_str() == STDOUT);
    let staged: Vec<Staged> = to_files
        .iter()
        .map(|(p, b)| stage(p, |w| Ok(w.write_all(b)?)))
        .collect::<Result<_>>()?;
    for (_, bytes) in to_stdout {
        super::stdout::print(&String::from_utf8_lossy(bytes))?;
    }
    staged.into_iter().try_for_each(Staged::commit)
}

/// Takes an exclusive advisory lock on `file` without waiting; false if another open
/// file holds one (or the platform has none).
#[cfg(target_os = "linux")]
fn lock_exclusive(file: &std::fs::File) -> bool {
    use std::os::fd::AsRawFd;
    // SAFETY: flock on a file descriptor this process owns for the call's duration.
    unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) == 0 }
}

#[cfg(not(target_os = "linux"))]
fn lock_exclusive(_file: &std::fs::File) -> bool {
    true
}

/// Removes this tool's temporary files for the targets in `names` left in `dir` by an
/// interrupted run (`.NAME.XXXXXX.tmp`). A temporary file whose writer still runs (on this
/// machine or another of a shared file system that supports locks) is locked and kept.
/// Returns how many were removed.
pub fn remove_stale_temps(dir: &Path, names: &std::collections::HashSet<String>) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let file_name = entry.file_name().to_string_lossy().into_owned();
        let stem = file_name
            .strip_prefix('.')
            .and_then(|s| s.strip_suffix(TMP_SUFFIX));
        // `.NAME.XXXXXX`: the random part is after the last dot.
        let Some(name) = stem.and_then(|s| s.rsplit_once('.')).map(|(n, _)| n) else {
            continue;
        };
        if !names.contains(name) || !entry.file_type().is_ok_and(|t| t.is_file()) {
            continue;
        }
        // Held while removing, so no writer can take it between the test and the removal.
        let Ok(file) = std::fs::File::open(entry.path()) else {
            continue;
        };
        if lock_exclusive(&file) && std::fs::remove_file(entry.path()).is_ok() {
            removed += 1;
        }
    }
    removed
}
