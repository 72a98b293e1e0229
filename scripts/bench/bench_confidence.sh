#!/usr/bin/env bash
# How well each per-pixel ranking tells where a model is wrong, all scored by `stereoflow
# eval` (AUSE against a random ranking's, AUROC for "error > 2 px"), on Motorcycle and on a
# held-out synthetic set (seed 1000003, never trained on), with the time each costs:
#   - the left-right confidence (`--confidence`) of a plain run,
#   - the samples' standard deviation (`--samples N`) of a run with N samples (scored
#     against their mean, the disparity that run writes),
#   - the magnitude of the disparity's own gradient (a heuristic needing no extra run; written
#     as a spread file beside the prediction, so eval scores it the same way).
#   scripts/bench/bench_confidence.sh [WEIGHTS] [COUNT] [SAMPLES] [THREADS]
# WEIGHTS: a .safetensors file or "built-in" (default); COUNT held-out pairs (default 40);
# SAMPLES for the spread (default 8). Needs .venv-ref (numpy, scripts/train/synth) for the
# held-out set and the gradient. The per-image figures are averaged over images (eval's
# summary of the uncertainty keys); times are medians of 3 runs of `infer --timings` on
# Motorcycle (model stages only).
set -euo pipefail
cd "$(dirname "$0")/../.."
weights=${1:-built-in}
count=${2:-40}
samples=${3:-8}
threads=${4:-$(nproc)}
py=${PYTHON:-.venv-ref/bin/python}
out=bench-out/confidence
held=bench-out/heldout_${count}
mkdir -p "$out"
cargo build --release --quiet --bin stereoflow
bin=${CARGO_TARGET_DIR:-target}/release/stereoflow
wflag=()
[ "$weights" = built-in ] || wflag=(--weights "$weights")
[ -d "$held" ] || "$py" -m scripts.train.synth.write --out "$held" --count "$count" \
    --seed 1000003 --size 256x192 >/dev/null
moto=tests/data/motorcycle
for data in motorcycle heldout; do
  if [ $data = heldout ]; then root=$held; pat="$held/trainingF/*"; else root=$moto; pat=$moto; fi
  sel=(--dataset folder --root "$root" --left "$pat/im0.png" --right "$pat/im1.png"
       --gt "$pat/disp0GT.pfm")
  # The spread of the samples, scored on that run itself (its mean is the prediction).
  "$bin" --threads "$threads" --quiet eval "${sel[@]}" "${wflag[@]}" \
      --samples "$samples" --json "$out/$data.samples.json" >/dev/null
  # The confidence of a plain run, and its prediction kept for the gradient heuristic.
  rm -rf "$out/$data.pred"
  "$bin" --threads "$threads" --quiet eval "${sel[@]}" "${wflag[@]}" --confidence \
      --save-dir "$out/$data.pred" --json "$out/$data.plain.json" >/dev/null
  "$py" - "$out/$data.pred" <<'PY'
import glob, os, sys
import numpy as np
sys.path.insert(0, ".")
from scripts.train.synth.io import read_pfm, write_pfm
for p in glob.glob(os.path.join(sys.argv[1], "**", "*.pfm"), recursive=True):
    if p.endswith(".std.pfm"):
        continue
    gy, gx = np.gradient(read_pfm(p).astype(np.float64))
    write_pfm(p[:-4] + ".std.pfm", np.hypot(gx, gy).astype(np.float32))
PY
  "$bin" --threads "$threads" --quiet eval "${sel[@]}" --pred-dir "$out/$data.pred" \
      --json "$out/$data.grad.json" >/dev/null
done
time_of() {  # median over 3 runs of the model's stages (encoders + stage 1 + stage 2), s
  for _ in 1 2 3; do
    "$bin" --threads "$threads" infer "$moto/im0.png" "$moto/im1.png" -o "$out/time" \
        --format pfm "${wflag[@]}" --timings "$@" 2>&1 |
      awk '/encoders|stage 1|stage 2/ {s += $(NF-1)} END {print s}'
  done | sort -n | sed -n 2p
}
t_plain=$(time_of)
t_conf=$(time_of --confidence)
t_samples=$(time_of --samples "$samples")
python3 - "$out" "$samples" "$t_plain" "$t_conf" "$t_samples" "$threads" <<'PY'
import json, sys
out, n, t_plain, t_conf, t_samples, threads = sys.argv[1:]
def summ(name):
    return json.load(open("%s/%s.json" % (out, name)))["summary"]["all"]
print("threads %s; time = model stages on Motorcycle, median of 3 (s)" % threads)
print("| ranking | Motorcycle AUSE / random | Motorcycle AUROC (err > 2 px) "
      "| held-out AUSE / random | held-out AUROC | time on Motorcycle |")
print("|---|---|---|---|---|---|")
rows = [("left-right confidence (--confidence)", "plain", "conf_", "%s s (plain %s s)" % (t_conf, t_plain)),
        ("samples' std (--samples %s)" % n, "samples", "", "%s s" % t_samples),
        ("disparity gradient magnitude", "grad", "", "0 (no extra run)")]
for label, run, prefix, cost in rows:
    cells = []
    for data in ("motorcycle", "heldout"):
        s = summ("%s.%s" % (data, run))
        cells += ["%.3fx" % (s[prefix + "ause"] / s[prefix + "ause_random"]), "%.3f" % s[prefix + "auroc"]]
    print("| %s | %s | %s |" % (label, " | ".join(cells), cost))
for data in ("motorcycle", "heldout"):
    s, m = summ("%s.plain" % data), summ("%s.samples" % data)
    print("%s: EPE %.3f px, bad-2 %.2f %% (one sample); the mean of %s: %.3f px, %.2f %%"
          % (data, s["epe"], s["bad_2.0"], n, m["epe"], m["bad_2.0"]))
PY
