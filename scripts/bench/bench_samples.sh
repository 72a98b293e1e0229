#!/usr/bin/env bash
# What --samples buys: for N = 1, 2, 4, 8 samples per pair, the EPE of their mean
# against one sample, how well their spread ranks the errors (AUSE against the
# oracle and a random ranking, Spearman), and the time per pair against N
# separate runs. On the shared Motorcycle pair and on a held-out synthetic set
# (seed 1000003, as scripts/train/eval_model.sh). Stop training while it runs.
#   scripts/bench/bench_samples.sh [WEIGHTS|builtin] [COUNT] [THREADS]
set -euo pipefail
cd "$(dirname "$0")/../.."
weights=${1:-builtin}
count=${2:-200}
threads=${3:-$(nproc)}
held=bench-out/heldout_$count
moto=${MOTO:-../shared/data/middlebury2014-motorcycle-quarter}
out=bench-out/samples
py=${PYTHON:-.venv-ref/bin/python}
cargo build --release --quiet --bin stereoflow
bin=${CARGO_TARGET_DIR:-target}/release/stereoflow
wflag=(); [ "$weights" = builtin ] || wflag=(--weights "$weights")
[ -d "$held" ] || "$py" -m scripts.train.synth.write --out "$held" --count "$count" --seed 1000003 --size 256x192 >/dev/null
rm -rf "$out" && mkdir -p "$out"
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs); $threads threads; weights $weights"
for data in motorcycle heldout; do
  if [ $data = heldout ]; then root=$held; pat="$held/trainingF/*"; else root=$moto; pat=$moto; fi
  for n in 1 2 4 8; do
    start=$(date +%s.%N)
    "$bin" --threads "$threads" --quiet infer --dataset folder --root "$root" --left "$pat/im0.png" --right "$pat/im1.png" \
      "${wflag[@]}" --samples $n --format pfm -o "$out/$data.$n"
    end=$(date +%s.%N)
    echo "$data $n $(echo "$end - $start" | bc)" >> "$out/times.txt"
    "$bin" --threads "$threads" --quiet eval --dataset folder --root "$root" --left "$pat/im0.png" --right "$pat/im1.png" \
      --gt "$pat/disp0GT.pfm" --pred-dir "$out/$data.$n" --json "$out/$data.$n.json" > /dev/null
  done
done
python3 - "$out" "$count" <<'PY'
import json, sys
out, count = sys.argv[1:]
times = {}
for line in open(f"{out}/times.txt"):
    d, n, t = line.split(); times[(d, int(n))] = float(t)
for data, title, pairs in [("motorcycle", "Motorcycle (741x500, all pixels)", 1), ("heldout", f"held-out synthetic, {count} pairs (256x192)", int(count))]:
    print(f"\n{title}\n")
    print("| samples | EPE of the mean (px) | bad-2 (%) | AUSE (px) | AUSE random (px) | Spearman | s/pair | N separate runs, s/pair |")
    print("|---|---|---|---|---|---|---|---|")
    one = times[(data, 1)] / pairs
    for n in [1, 2, 4, 8]:
        s = json.load(open(f"{out}/{data}.{n}.json"))["summary"]["all"]
        fmt = lambda k: "-" if s.get(k) is None else f"{s[k]:.3f}"
        print(f"| {n} | {s['epe']:.3f} | {s['bad_2.0']:.2f} | {fmt('ause')} | {fmt('ause_random')} | {fmt('spearman')} | {times[(data, n)] / pairs:.3f} | {n * one:.3f} |")
PY
