#!/bin/sh
# The StereoDiTs of stereoflow-cpu, trained on a frozen matcher with scripts/train/dit_lab.py:
# StereoDiT_1/8 first, then StereoDiT_1/4 on stage-2 inputs made with it, then the f16 export.
#   scripts/train/train_dits.sh [CKPT] [OUT]   defaults: weights/stereoflow-cpu.safetensors runs/dits
# CKPT: the shipped weights (their matcher is the long run's phase-1 end, in f16), a run
# checkpoint or an earlier dit_lab.py --save. Each stage starts its StereoDiT untrained
# (--fresh): the shipped file carries trained ones, and the recipe trains them on the matcher
# alone.
# Environment: CORE (the cores it may use, a taskset list, default 0) and THREADS (PyTorch's
# threads, default 1; e.g. CORE=0,1 THREADS=2 when nothing else runs). About 37 + 30 minutes
# of one core, 26 + 22 with CORE=0,1 THREADS=2; the caches (OUT/cache1.pt, OUT/cache2.pt,
# 1-3 GB) are built on first use and reused for the same matcher (dit_lab.py refuses a cache
# built from other weights: delete it).
set -e
cd "$(dirname "$0")/../.."
CK=${1:-weights/stereoflow-cpu.safetensors}
OUT=${2:-runs/dits}
mkdir -p "$OUT"
lab() {
    OMP_NUM_THREADS=${THREADS:-1} MKL_NUM_THREADS=${THREADS:-1} nice -n 5 taskset -c "${CORE:-0}" \
        .venv-ref/bin/python scripts/train/dit_lab.py "$@" --threads "${THREADS:-1}" --lr 1e-3 \
        --steps 600 --eval-every 100 --fresh
}
lab "$CK" --stage 1 --photometric lk --sigma-max 0.05 --cache "$OUT/cache1.pt" \
    --out "$OUT/dit1.csv" --save "$OUT/dit1.pt"
lab "$OUT/dit1.pt" --stage 2 --cache "$OUT/cache2.pt" --out "$OUT/dit2.csv" --save "$OUT/dits.pt"
.venv-ref/bin/python scripts/train/export_weights.py "$OUT/dits.pt" "$OUT/stereoflow-cpu.safetensors"
