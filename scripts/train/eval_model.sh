#!/usr/bin/env bash
# The ablation table of a model (default: the shipped one) on a held-out synthetic set
# (seed 1000003, never used in training) and on the real Middlebury Motorcycle pair,
# all pixels with ground truth, pixel-pooled (the folder protocol), rates in %.
#   scripts/train/eval_model.sh [WEIGHTS] [COUNT] [THREADS]
# Needs the reference venv only to write the held-out set once (.venv-ref, scripts/train/synth).
set -euo pipefail
cd "$(dirname "$0")/../.."
weights=${1:-weights/stereoflow-tiny.safetensors}
count=${2:-200}
threads=${3:-$(nproc)}
held=bench-out/heldout_$count
out=bench-out/eval_model
py=${PYTHON:-.venv-ref/bin/python}
mkdir -p "$out"
cargo build --release --quiet --bin stereoflow
bin=${CARGO_TARGET_DIR:-target}/release/stereoflow
[ -d "$held" ] || "$py" -m scripts.train.synth.write --out "$held" --count "$count" --seed 1000003 --size 256x192 >/dev/null
rows=("stage-1 prior|--stage1-only --no-dit" "stage 1 + StereoDiT_1/8|--stage1-only" "stage-2 prior|--no-final-dit" "full model|")
for data in heldout motorcycle; do
  if [ $data = heldout ]; then root=$held; pat="$held/trainingF/*"; else root=tests/data/motorcycle; pat=tests/data/motorcycle; fi
  for i in "${!rows[@]}"; do
    flags=${rows[$i]#*|}
    # shellcheck disable=SC2086
    "$bin" --threads "$threads" --quiet eval --dataset folder --root "$root" \
      --left "$pat/im0.png" --right "$pat/im1.png" --gt "$pat/disp0GT.pfm" \
      --weights "$weights" $flags --thresholds 1,2,3 --json "$out/$data.$i.json" >/dev/null
  done
done
python3 - "$out" "$weights" "$count" <<'PY'
import json, sys
out, weights, count = sys.argv[1:]
rows = ["stage-1 prior", "stage 1 + StereoDiT_1/8", "stage-2 prior", "full model"]
for data, title in [("heldout", f"held-out synthetic set, {count} pairs (seed 1000003, 256x192)"),
                    ("motorcycle", "Middlebury 2014 Motorcycle, quarter resolution (741x500), all pixels")]:
    print(f"\n{weights}: {title}\n")
    print("| model | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) |\n|---|---|---|---|---|")
    for i, name in enumerate(rows):
        s = json.load(open(f"{out}/{data}.{i}.json"))["summary"]["all"]
        print(f"| {name} | {s['epe']:.3f} | {s['bad_1.0']:.2f} | {s['bad_2.0']:.2f} | {s['bad_3.0']:.2f} |")
PY
