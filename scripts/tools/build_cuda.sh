#!/usr/bin/env bash
# Builds `stereoflow` with the `cuda` feature on a machine without a GPU or a CUDA
# toolkit: nvcc, the headers and the runtime libraries come from PyPI (CUDA 13.x
# wheels into a venv), the driver's libcuda from a link stub made here (the real
# one is loaded at run time on the GPU machine). Output: target-cuda/release/stereoflow.
#   scripts/tools/build_cuda.sh          (CUDA_COMPUTE_CAP=90 for H100/H200 by default)
# Notes (../shared/design/candle-notes.md): cudarc 0.19.10's build script knows CUDA up
# to 13.4, so CUDARC_CUDA_VERSION pins 13.4 for the 13.5 wheels; candle links cudarc
# dynamically, so the linker needs unversioned libcudart/nvrtc/curand/cublas(Lt) names.
set -euo pipefail
cd "$(dirname "$0")/../.."
start=$(date +%s)
venv=${VENV:-.venv-cuda}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q nvidia-cuda-nvcc nvidia-cuda-runtime nvidia-cuda-crt nvidia-cuda-cccl \
  nvidia-cuda-nvrtc nvidia-curand nvidia-cublas
cu=$(ls -d "$PWD/$venv"/lib/python3*/site-packages/nvidia/cu13 | head -1)
export PATH="$cu/bin:$PATH" CUDA_ROOT="$cu" CUDA_PATH="$cu" CUDA_HOME="$cu"
export NVCC_PREPEND_FLAGS="-I$cu/include -I$cu/cccl"
export CUDARC_CUDA_VERSION=${CUDARC_CUDA_VERSION:-13040}
echo "nvcc: $(nvcc --version | tail -1); compute capability $CUDA_COMPUTE_CAP"
# Unversioned names for the linker, and a libcuda stub exporting the driver API that
# cudarc declares (every cu* function of its bindings; soname libcuda.so.1 so the real
# driver library is what loads at run time).
links="$PWD/target-cuda/links"
mkdir -p "$links"
for lib in cudart nvrtc curand cublas cublasLt; do
  ln -sf "$(ls "$cu"/lib/lib$lib.so.* | head -1)" "$links/lib$lib.so"
done
cargo fetch --quiet
sys=$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-0.19.*/src/driver/sys | head -1)
grep -rhoE '\bfn cu[A-Za-z0-9_]+' "$sys" | sed 's/fn //' | sort -u | sed 's/.*/void &(void) {}/' > "$links/cuda_stub.c"
cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$links/libcuda.so" "$links/cuda_stub.c"
echo "libcuda stub: $(wc -l < "$links/cuda_stub.c") driver functions"
export RUSTFLAGS="${RUSTFLAGS:-} -L native=$links"
export LD_LIBRARY_PATH="$cu/lib:${LD_LIBRARY_PATH:-}"
CARGO_TARGET_DIR=target-cuda cargo build --release --locked --features cuda --bin stereoflow
end=$(date +%s)
echo "built target-cuda/release/stereoflow in $((end - start)) s"
echo "on a GPU machine: LD_LIBRARY_PATH=$cu/lib target-cuda/release/stereoflow infer ... --device cuda"
