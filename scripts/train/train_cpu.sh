#!/bin/sh
# The long single-core run of stereoflow-cpu: phase 1 trains the matcher (the shipped weights'
# matcher is its end), phase 2 the StereoDiTs on it (scripts/train/train_dits.sh trains the
# shipped ones instead, faster).
#   scripts/train/train_cpu.sh                  start, or continue OUT/ckpt.pt on the same machine
#   scripts/train/train_cpu.sh --resume-from CKPT
#                                               continue from CKPT (a full ckpt.pt or a small one,
#                                               e.g. training/stereoflow-cpu/ckpt.pt on a fresh
#                                               machine); the committed learning curve
#                                               (training/stereoflow-cpu/matcher.csv) is copied
#                                               to OUT/curve.csv if OUT has none
#   scripts/train/train_cpu.sh --sync           copy OUT's learning curve to
#                                               training/stereoflow-cpu/matcher.csv
#   scripts/train/train_cpu.sh --keep-checkpoint
#                                               copy OUT's latest small checkpoint to
#                                               training/stereoflow-cpu/ckpt.pt
# A training checkpoint is committed at most once per stop of a run that must continue on
# another machine (--keep-checkpoint, then commit), and git rm'd when the run ends: the
# repository keeps the shipped weights, the recipe (this script) and the final learning curve.
# Environment: OUT (default runs/cpu), CORE (the one core it may use, default 1).
# Every training argument below is part of the run: keep them when resuming.
set -e
cd "$(dirname "$0")/../.."
OUT=${OUT:-runs/cpu}
KEEP=training/stereoflow-cpu
case "$1" in
    --sync)
        [ -e "$OUT/curve.csv" ] || { echo "no $OUT/curve.csv yet (first row after --curve-every steps)" >&2; exit 1; }
        mkdir -p "$KEEP"
        cp "$OUT/curve.csv" "$KEEP/matcher.csv.tmp" && mv "$KEEP/matcher.csv.tmp" "$KEEP/matcher.csv"
        exit 0
        ;;
    --keep-checkpoint)
        mkdir -p "$KEEP"
        cp "$OUT/ckpt-small.pt" "$KEEP/ckpt.pt.tmp" && mv "$KEEP/ckpt.pt.tmp" "$KEEP/ckpt.pt"
        exit 0
        ;;
esac
mkdir -p "$OUT"
if [ "$1" = "--resume-from" ] && [ ! -e "$OUT/curve.csv" ] && [ -e "$KEEP/matcher.csv" ]; then
    cp "$KEEP/matcher.csv" "$OUT/curve.csv"
fi
OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 exec nice -n 19 taskset -c "${CORE:-1}" \
    .venv-ref/bin/python scripts/train/train.py --config stereoflow-cpu --out "$OUT" --threads 1 \
    --crop 320x256 --batch 4 --max-disp 96 --data-profile v2 --lr 3e-4 \
    --budget-minutes 1200 --stage1-fraction 0.7 --full-train dit --tfm-norm l1 --tfm-t rollout \
    --budget-clock cpu --curve-every 100 --ckpt-minutes 10 --final-eval 0 --resume "$@"
