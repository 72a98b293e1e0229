#!/usr/bin/env bash
# The GPU check, in one command on a machine with an NVIDIA GPU (sized for 16 cores and
# 8 minutes): CUDA-against-CPU parity of the binary's disparity on the Motorcycle pair for
# the built-in model and the three fixture weights, then stereoflow-s and stereoflow-l at
# 960x540 timed against PyTorch on the same GPU (scripts/bench/bench_engine.py --device
# cuda). Prints one table per part; exits non-zero if a parity row is over its tolerance.
#   scripts/bench/gpu_check.sh            (OUT: where the log and results go, default bench-out/gpu)
# The binary: STEREOFLOW_CUDA_BIN, else target-cuda/release/stereoflow, else built here
# by scripts/tools/build_cuda.sh when cargo is installed. CUDA's libraries (cuBLAS,
# cuRAND) are found in the Python environment's nvidia packages (PyTorch's), or already
# on LD_LIBRARY_PATH. Where no GPU is present it says so and exits with status 2 before
# doing anything (tests/it/scripts.rs runs that path).
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PYTHON:-python3}
out=${OUT:-bench-out/gpu}

if ! command -v nvidia-smi >/dev/null 2>&1; then
    echo "gpu_check.sh: no NVIDIA GPU on this machine (nvidia-smi is not installed); run it on a machine with an NVIDIA GPU and its driver" >&2
    exit 2
fi
if ! gpus=$(nvidia-smi -L 2>&1) || ! grep -q '^GPU ' <<<"$gpus"; then
    echo "gpu_check.sh: no NVIDIA GPU on this machine (nvidia-smi -L: ${gpus:-nothing}); run it on a machine with an NVIDIA GPU and its driver" >&2
    exit 2
fi

bin=${STEREOFLOW_CUDA_BIN:-target-cuda/release/stereoflow}
if [ ! -x "$bin" ]; then
    if command -v cargo >/dev/null 2>&1; then
        scripts/tools/build_cuda.sh
    else
        echo "gpu_check.sh: no CUDA build at $bin and no cargo to make one: run scripts/tools/build_cuda.sh on a machine with Rust and bring target-cuda/release/stereoflow (or set STEREOFLOW_CUDA_BIN)" >&2
        exit 1
    fi
fi
libs=$("$PY" - <<'EOF'
import glob, os, site, sys
roots = [p for p in site.getsitepackages() + [site.getusersitepackages()] if os.path.isdir(p)]
dirs = sorted({os.path.dirname(f) for r in roots for pat in ("libcublas.so.*", "libcurand.so.*")
               for f in glob.glob(os.path.join(r, "nvidia", "**", pat), recursive=True)})
print(":".join(dirs))
EOF
)
export LD_LIBRARY_PATH="${libs}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
mkdir -p "$out"
echo "$gpus" | head -1
echo "binary: $bin; CUDA libraries from: ${libs:-LD_LIBRARY_PATH as given}"

# Parity: the same pair, seed and weights on both devices.
pair="tests/data/motorcycle/im0.png tests/data/motorcycle/im1.png"
status=0
printf '%-30s %12s %12s %10s %10s %8s\n' "weights (Motorcycle 741x500)" "cpu s" "cuda s" "max |d| px" "mean |d|" "verdict"
for w in built-in stereoflow-tiny stereoflow-tiny-lk stereoflow-tiny-vit; do
    args=()
    [ "$w" = built-in ] || args=(--weights "tests/fixtures/$w.weights.safetensors")
    for dev in cpu cuda; do
        s=$(date +%s%N)
        # shellcheck disable=SC2086
        "$bin" --quiet infer $pair -o "$out/$w-$dev" --format pfm --seed 0 --device "$dev" "${args[@]}" \
            2> "$out/$w-$dev.log" || { echo "gpu_check.sh: $w on $dev failed:" >&2; cat "$out/$w-$dev.log" >&2; exit 1; }
        e=$(date +%s%N)
        eval "ms_$dev=$(( (e - s) / 1000000 ))"
    done
    # Tolerance: the CPU engine's parity with the reference is 1e-3 px at module
    # boundaries; cuBLAS sums in another order, which the GRU iterations carry on.
    if ! "$PY" - "$out/$w-cpu/im0.pfm" "$out/$w-cuda/im0.pfm" "$w" "$ms_cpu" "$ms_cuda" <<'EOF'; then status=1; fi
import sys
import numpy as np
def pfm(p):
    with open(p, "rb") as f:
        f.readline(); w, h = map(int, f.readline().split()); s = float(f.readline())
        return np.frombuffer(f.read(), "<f4" if s < 0 else ">f4").reshape(h, w)
a, b = pfm(sys.argv[1]).astype(np.float64), pfm(sys.argv[2]).astype(np.float64)
d = np.abs(a - b)
ok = d.max() <= 0.05 and d.mean() <= 1e-3
print(f"{sys.argv[3]:<30} {int(sys.argv[4]) / 1e3:12.2f} {int(sys.argv[5]) / 1e3:12.2f} {d.max():10.2e} {d.mean():10.2e} {'ok' if ok else 'OVER':>8}")
sys.exit(0 if ok else 1)
EOF
done
echo "(tolerance: max |d| <= 0.05 px and mean |d| <= 1e-3 px; times are whole processes, weights loading and CUDA start included)"

# Speed against PyTorch on the same GPU, same random weights, pair and seed.
for config in stereoflow-s stereoflow-l; do
    "$PY" scripts/bench/bench_engine.py --config "$config" --sizes 960x540 --threads 16 --repeats 3 \
        --warmup 1 --device cuda --binary "$bin" | tee "$out/bench-$config.txt"
    cp bench-out/engine/results.json "$out/results-$config.json"
done
exit $status
