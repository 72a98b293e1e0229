#!/bin/sh
# The long single-core run of stereoflow-cpu (top README: "Training stereoflow-cpu (in progress)").
#   scripts/train_cpu.sh                  start, or continue OUT/ckpt.pt on the same machine
#   scripts/train_cpu.sh --resume-from training/stereoflow-cpu/ckpt.pt
#                                         continue on a fresh machine from the committed small
#                                         checkpoint (the committed curve.csv is copied to OUT)
#   scripts/train_cpu.sh --sync           copy OUT's latest small checkpoint and curve.csv to
#                                         training/stereoflow-cpu/ (then commit them)
# Environment: OUT (default runs/cpu), CORE (the one core it may use, default 1).
# Every training argument below is part of the run: keep them when resuming.
set -e
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/cpu}
KEEP=training/stereoflow-cpu
if [ "$1" = "--sync" ]; then
    mkdir -p "$KEEP"
    cp "$OUT/ckpt-small.pt" "$KEEP/ckpt.pt.tmp" && mv "$KEEP/ckpt.pt.tmp" "$KEEP/ckpt.pt"
    if [ -e "$OUT/curve.csv" ]; then  # none before the first --curve-every steps
        cp "$OUT/curve.csv" "$KEEP/curve.csv.tmp" && mv "$KEEP/curve.csv.tmp" "$KEEP/curve.csv"
    fi
    exit 0
fi
mkdir -p "$OUT"
if [ "$1" = "--resume-from" ] && [ ! -e "$OUT/curve.csv" ] && [ -e "$KEEP/curve.csv" ]; then
    cp "$KEEP/curve.csv" "$OUT/curve.csv"
fi
OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 exec nice -n 19 taskset -c "${CORE:-1}" \
    .venv-ref/bin/python scripts/train.py --config stereoflow-cpu --out "$OUT" --threads 1 \
    --crop 320x256 --batch 4 --max-disp 96 --data-profile v2 --lr 3e-4 \
    --budget-minutes 1200 --stage1-fraction 0.7 --full-train dit --tfm-norm l1 --tfm-t rollout \
    --budget-clock cpu --curve-every 100 --ckpt-minutes 10 --final-eval 0 --resume "$@"
