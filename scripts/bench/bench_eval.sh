#!/usr/bin/env bash
# Wall time and peak memory of `stereoflow eval` over a synthetic KITTI 2015
# set of N frames at 1242x375 (default 200): scoring only, with --error-maps,
# and with --error-maps plus --report; median of 3 runs each (/usr/bin/time -v).
# Stop other jobs (training) while it runs.
#   scripts/bench/bench_eval.sh [N] [THREADS]
set -euo pipefail
cd "$(dirname "$0")/../.."
n=${1:-200}
threads=${2:-$(nproc)}
out=bench-out/synth_kitti_$n
cargo build --release --quiet --bin stereoflow --example synth_kitti
if [ ! -d "$out/kitti" ]; then
  "${CARGO_TARGET_DIR:-target}"/release/examples/synth_kitti "$out" "$n"
fi
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs); $n frames, $threads threads"
run() {  # label, extra eval arguments...
  local label=$1; shift
  local times=() rss=0
  for i in 1 2 3; do
    rm -rf "$out/maps" "$out/report"
    /usr/bin/time -v "${CARGO_TARGET_DIR:-target}"/release/stereoflow --threads "$threads" --quiet eval \
      --dataset kitti2015 --root "$out/kitti" --pred-dir "$out/pred" --json "$out/result.json" "$@" \
      > /dev/null 2> "$out/time.txt"
    times+=("$(awk -F': ' '/Elapsed \(wall/ {n=split($2,a,":"); s=0; for(i=1;i<=n;i++) s=s*60+a[i]; print s}' "$out/time.txt")")
    rss=$(awk -F': ' '/Maximum resident/ {print int($2/1024)}' "$out/time.txt")
  done
  median=$(printf '%s\n' "${times[@]}" | sort -g | sed -n 2p)
  printf '%-28s median %6.2f s  (runs: %s)  peak RSS %s MB\n' "$label" "$median" "${times[*]}" "$rss"
}
run "scoring"
run "--error-maps" --error-maps "$out/maps"
run "--error-maps --report" --error-maps "$out/maps" --report "$out/report"
