#!/usr/bin/env bash
# Renders an `eval --report` page in headless Chromium (Debian's `chromium`
# package) and writes the screenshot shown in the README (docs/report.png).
# The report is of the built-in model on the shared Middlebury Motorcycle pair
# (quarter size), scored as a folder dataset.
#   scripts/tools/report_screenshot.sh [OUT.png]
set -euo pipefail
cd "$(dirname "$0")/../.."
shot=${1:-docs/report.png}
data=${DATA:-../shared/data/middlebury2014-motorcycle-quarter}
work=bench-out/report-shot
command -v chromium >/dev/null || { echo "needs chromium (apt-get install chromium)" >&2; exit 1; }
cargo build --release --quiet --bin stereoflow
rm -rf "$work" && mkdir -p "$work"
"${CARGO_TARGET_DIR:-target}"/release/stereoflow --quiet eval --dataset folder --root "$data" \
  --left "$data/im0.png" --right "$data/im1.png" --gt "$data/disp0GT.pfm" \
  --save-dir "$work/pred" --report "$work/report" --json "$work/result.json" > "$work/table.txt"
mkdir -p "$(dirname "$shot")"
# --no-sandbox: the CI and development containers run as root.
chromium --headless --no-sandbox --disable-gpu --hide-scrollbars --window-size=1600,900 \
  --screenshot="$shot" "file://$PWD/$work/report/index.html" 2>/dev/null
echo "wrote $shot ($(stat -c %s "$shot") bytes) from $work/report/index.html"
