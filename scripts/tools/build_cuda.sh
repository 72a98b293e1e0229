#!/usr/bin/env bash
# Builds `stereoflow` with the `cuda` feature on a machine without a GPU or a CUDA
# toolkit: nvcc and the headers come from PyPI (CUDA 13.x wheels into a venv).
# Output: target-cuda/release/stereoflow, which links no NVIDIA library: it loads the
# driver and the CUDA libraries when `--device cuda` asks for them, so it starts and runs
# `--device cpu` on any machine.
#   scripts/tools/build_cuda.sh          (CUDA_COMPUTE_CAP=90 for H100/H200 by default)
# Notes (../shared/design/candle-notes.md): cudarc 0.19.10's build script knows CUDA up
# to 13.4, so CUDARC_CUDA_VERSION pins 13.4 for the 13.5 wheels. candle-core 0.11 asks
# cudarc for "dynamic-linking" (the binary then needs libcuda.so.1 to start), and cudarc
# refuses "dynamic-loading" beside it, so the build uses a copy of candle-core whose only
# change is that feature (a cargo patch on the command line); Cargo.lock is restored after.
# About 30 min on 2 cores, most of it nvcc on candle-kernels.
set -euo pipefail
cd "$(dirname "$0")/../.."
start=$(date +%s)
venv=${VENV:-.venv-cuda}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q nvidia-cuda-nvcc nvidia-cuda-runtime nvidia-cuda-crt nvidia-cuda-cccl
cu=$(ls -d "$PWD/$venv"/lib/python3*/site-packages/nvidia/cu13 | head -1)
export PATH="$cu/bin:$PATH" CUDA_ROOT="$cu" CUDA_PATH="$cu" CUDA_HOME="$cu"
export NVCC_PREPEND_FLAGS="-I$cu/include -I$cu/cccl"
export CUDARC_CUDA_VERSION=${CUDARC_CUDA_VERSION:-13040}
echo "nvcc: $(nvcc --version | tail -1); compute capability $CUDA_COMPUTE_CAP"

cargo fetch --locked --quiet
version=$(grep -A1 '^name = "candle-core"$' Cargo.lock | sed -n 's/^version = "\(.*\)"$/\1/p')
src=$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/"candle-core-$version" | head -1)
patched="$PWD/target-cuda/candle-core-$version-dynamic-loading"
# Made once, so that a rebuild is incremental.
if ! grep -q '"dynamic-loading",' "$patched/Cargo.toml" 2>/dev/null; then
    rm -rf "$patched" && mkdir -p target-cuda && cp -r "$src" "$patched"
    grep -q '"dynamic-linking",' "$patched/Cargo.toml" || {
        echo "build_cuda.sh: candle-core $version no longer asks cudarc for dynamic-linking; revisit this script" >&2
        exit 1
    }
    sed -i 's/"dynamic-linking",/"dynamic-loading",/' "$patched/Cargo.toml"
fi

# candle-kernels links CUDA's runtime as a shared library (libcudart.so.13, which would be
# needed to start); a libcudart.a first on the linker's path (LIBRARY_PATH, which cargo
# does not fingerprint) links the static runtime instead, which loads the driver only
# when a kernel first runs.
mkdir -p target-cuda/links
ln -sf "$cu/lib/libcudart_static.a" target-cuda/links/libcudart.a
export LIBRARY_PATH="$PWD/target-cuda/links${LIBRARY_PATH:+:$LIBRARY_PATH}"

cp Cargo.lock target-cuda/Cargo.lock.orig
trap 'cp target-cuda/Cargo.lock.orig Cargo.lock' EXIT
CARGO_TARGET_DIR=target-cuda cargo build --release --features cuda --bin stereoflow \
    --config "patch.crates-io.candle-core.path=\"$patched\""
if ldd target-cuda/release/stereoflow | grep -E 'libcuda|libcublas|libcurand|libnvrtc|libcudart'; then
    echo "build_cuda.sh: the binary still links an NVIDIA library (above)" >&2
    exit 1
fi
end=$(date +%s)
echo "built target-cuda/release/stereoflow in $((end - start)) s (links no NVIDIA library)"
echo "on a GPU machine: LD_LIBRARY_PATH=<folder of libcublas.so.13, libcurand.so.10> target-cuda/release/stereoflow infer ... --device cuda"
echo "(scripts/bench/gpu_check.sh finds that folder in the Python environment's nvidia packages)"
