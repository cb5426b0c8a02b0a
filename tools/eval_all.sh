#!/usr/bin/env bash
# The side-by-side evaluation of issue #7 on every scene of ../shared/datasets, by day, at
# night and dark (issue #15's short exposure: shot and read noise, JPEG): the HF-Net student
# (fp32 and int8, models/), the two-network teachers (DISK + GeM) and the COLMAP SIFT
# baseline, in one report (build/eval-all/report.md, results.csv, cumulative_errors.png).
#
#   bash tools/eval_all.sh            # reuses a method's results.csv when it has every condition
#   HFLOC_EVAL_FRESH=1 bash tools/eval_all.sh
#
# Needs `bash tools/setup.sh`; the COLMAP row installs pycolmap 3.11.1 into .venv; the teachers
# row needs tools/model/teachers/build_teachers.sh (about 25 min) and is skipped, with a message,
# when they are not built.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
log() { printf '[eval] %s\n' "$*" >&2; }

datasets=${HFLOC_DATASETS:-../shared/datasets}
out=build/eval-all
bin="${CARGO_TARGET_DIR:-target}/debug"
cargo build --workspace --locked --quiet
mkdir -p "$out"
baselines=()

conditions=day,night,dark
# A method's results.csv is reused only when it holds every condition (older runs lack dark).
fresh() {
  if [ -n "${HFLOC_EVAL_FRESH:-}" ] || [ ! -s "$1" ]; then return 0; fi
  local c
  for c in ${conditions//,/ }; do grep -q ",$c," "$1" || return 0; done
  return 1
}

if fresh "$out/int8/results.csv"; then
  log "HF-Net int8"
  "$bin/hfmap" eval --dataset "$datasets" --model models/hfnet-int8.onnx --method "HF-Net int8" \
    --conditions "$conditions" --out "$out/int8"
fi
baselines+=(--baseline "$out/int8/results.csv")

teachers=build/models/teachers
if [ -s "$teachers/disk-480x640.onnx" ] && [ -s "$teachers/global-480x640.onnx" ]; then
  if fresh "$out/teachers/results.csv"; then
    log "two-network teachers (DISK at 640x480 takes about 4 s a frame here)"
    "$bin/hfmap" eval --dataset "$datasets" --model "$teachers/disk-480x640.onnx" \
      --global-model "$teachers/global-480x640.onnx" --method "teachers (DISK + GeM)" \
      --conditions "$conditions" --out "$out/teachers"
  fi
  baselines+=(--baseline "$out/teachers/results.csv")
else
  log "no teachers in $teachers: skipping their row (tools/model/teachers/build_teachers.sh builds them)"
fi

if fresh "$out/colmap-sift/results.csv"; then
  # pycolmap's wheel bundles COLMAP; --no-deps keeps pip away from Debian's numpy 1.x.
  .venv/bin/python -c "import pycolmap" 2>/dev/null \
    || .venv/bin/python -m pip install --quiet --disable-pip-version-check --no-deps pycolmap==3.11.1
  log "COLMAP SIFT baseline"
  .venv/bin/python tools/baselines/colmap_sift.py --dataset "$datasets" --conditions "$conditions" \
    --hfmap "$bin/hfmap" --out "$out/colmap-sift/results.csv"
fi
baselines+=(--baseline "$out/colmap-sift/results.csv")

log "HF-Net fp32, and the report with every row"
"$bin/hfmap" eval --dataset "$datasets" --model models/hfnet-fp32.onnx --method "HF-Net fp32" \
  --conditions "$conditions" "${baselines[@]}" --out "$out"
cat "$out/report.md"
