//! The shell scripts' paths that a machine without a GPU can take.

use std::path::Path;
use std::process::Command;

/// Runs `script` with bash and PATH = `path` only; (status code, stderr).
fn run_script(script: &str, path: &Path) -> (Option<i32>, String) {
    // bash by its path: PATH is the test's.
    let bash = ["/bin/bash", "/usr/bin/bash"]
        .into_iter()
        .find(|p| Path::new(p).exists())
        .expect("bash is installed");
    let out = Command::new(bash)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join(script))
        .env("PATH", path)
        .env("OUT", path.join("out"))
        .output()
        .expect("bash runs");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A folder for PATH holding `dirname` (the scripts' first command) and the given
/// executable scripts.
fn bin_folder(tools: &[(&str, &str)]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let dirname = ["/usr/bin/dirname", "/bin/dirname"]
        .into_iter()
        .find(|p| Path::new(p).exists())
        .expect("dirname is installed");
    std::os::unix::fs::symlink(dirname, dir.path().join("dirname")).unwrap();
    for (name, body) in tools {
        let p = dir.path().join(name);
        std::fs::write(&p, format!("#!/bin/sh\n{body}\n")).unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    dir
}

#[test]
fn gpu_check_without_a_gpu_says_so_and_does_nothing() {
    // No driver tools at all, then a driver that sees no device (what nvidia-smi prints
    // on a machine whose GPU is gone): exit 2, one sentence, nothing built or written.
    let cases = [
        (bin_folder(&[]), "nvidia-smi is not installed"),
        (
            bin_folder(&[("nvidia-smi", "echo 'No devices were found'; exit 6")]),
            "No devices were found",
        ),
    ];
    for (dir, reason) in &cases {
        let (code, stderr) = run_script("scripts/bench/gpu_check.sh", dir.path());
        assert_eq!(code, Some(2), "{stderr}");
        assert!(
            stderr.starts_with("gpu_check.sh: no NVIDIA GPU on this machine"),
            "{stderr}"
        );
        assert!(stderr.contains(reason), "{stderr}");
        assert_eq!(stderr.lines().count(), 1, "{stderr}");
        assert!(
            !dir.path().join("out").exists(),
            "it wrote its output folder"
        );
    }
}
