//! Opening the device a run asks for. A CUDA build loads NVIDIA's libraries at run time
//! (scripts/tools/build_cuda.sh builds candle's cudarc with dynamic loading), so the same
//! binary starts on any machine, runs on the CPU anywhere, and answers a request for a GPU
//! it cannot have with one sentence instead of a loader error or a panic.

use anyhow::{bail, Result};
use candle_core::Device;

/// The CPU, or the first CUDA device; an error that says why there is none.
pub fn open(cuda: bool) -> Result<Device> {
    if cuda {
        open_cuda()
    } else {
        Ok(Device::Cpu)
    }
}

#[cfg(not(feature = "cuda"))]
fn open_cuda() -> Result<Device> {
    bail!("--device cuda: this build has no CUDA support (build it with scripts/tools/build_cuda.sh, or use --device cpu)")
}

#[cfg(feature = "cuda")]
fn open_cuda() -> Result<Device> {
    // NVIDIA's driver ABI fixes the library's name on Linux.
    const DRIVER: &str = "libcuda.so.1";
    // SAFETY: loading the driver library runs its initialisers, as cudarc would.
    if unsafe { libloading::Library::new(DRIVER) }.is_err() {
        bail!("--device cuda: no NVIDIA driver on this machine ({DRIVER} could not be loaded); use --device cpu");
    }
    // cudarc panics when a CUDA library it loads (cuBLAS, cuRAND) is missing.
    match crate::io::panic_guard::catch_message(|| Device::new_cuda(0)) {
        Ok(Ok(device)) => Ok(device),
        Ok(Err(e)) => bail!("--device cuda: no usable NVIDIA GPU ({})", innermost(&e)),
        Err(message) => match missing_library(&message) {
            Some(lib) => bail!("--device cuda: CUDA's {lib} library is not on this machine (lib{lib}.so.13 or an older version, looked for on LD_LIBRARY_PATH and the system's library path); install it or add its folder to LD_LIBRARY_PATH"),
            None => bail!("--device cuda: {message}"),
        },
    }
}

/// The library a cudarc panic could not load: `Unable to dynamically load the "cublas"
/// shared library - searched for ...` names it in quotes. (Built everywhere so that its
/// test runs in every build.)
#[cfg_attr(not(feature = "cuda"), allow(dead_code))]
fn missing_library(message: &str) -> Option<&str> {
    let rest = message.strip_prefix("Unable to dynamically load the \"")?;
    rest.split_once('"').map(|(lib, _)| lib)
}

/// candle's error without the backtrace it carries when RUST_BACKTRACE is set.
#[cfg(feature = "cuda")]
fn innermost(e: &candle_core::Error) -> String {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } => innermost(inner),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_missing_library_is_named() {
        let m = "Unable to dynamically load the \"cublas\" shared library - searched for library names: [\"libcublas.so\"].";
        assert_eq!(super::missing_library(m), Some("cublas"));
        assert_eq!(super::missing_library("something else"), None);
    }
}
