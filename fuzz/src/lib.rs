//! Shared helpers of the fuzz targets.
//!
//! Targets whose entry point takes a path write each input to one fixed
//! file of their own (`/dev/shm/stereoflow-fuzz-<pid>/<name>`, RAM-backed)
//! and call the same path API that the command line calls, so the fuzzer
//! exercises exactly what a user's file goes through (existence checks,
//! extension dispatch, the crate's own readers).

use std::path::{Path, PathBuf};

/// The scratch folder of this fuzzer instance (created on first use). AFL++ forks
/// every target process from one fork server, so the folder is named after the
/// target and the parent's pid: one folder per run, not one per forked child.
/// scripts/tools/fuzz.sh removes it after the run.
pub fn scratch_dir() -> PathBuf {
    let base = if Path::new("/dev/shm").is_dir() { PathBuf::from("/dev/shm") } else { std::env::temp_dir() };
    let exe = std::env::current_exe().ok().and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()));
    let dir = base.join(format!("stereoflow-fuzz-{}-{}", exe.unwrap_or_default(), std::os::unix::process::parent_id()));
    std::fs::create_dir_all(&dir).expect("cannot create the fuzz scratch folder");
    dir
}

/// Writes `data` to `<scratch>/<name>` and returns that path.
pub fn write_input(name: &str, data: &[u8]) -> PathBuf {
    let path = scratch_dir().join(name);
    std::fs::write(&path, data).expect("cannot write the fuzz input file");
    path
}

/// Lossy UTF-8: string entry points see valid text whatever the input bytes are.
pub fn text(data: &[u8]) -> String {
    String::from_utf8_lossy(data).into_owned()
}
