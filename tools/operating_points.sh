#!/usr/bin/env bash
# The speed/accuracy table of the device's operating points (BENCHMARKS.md, "Operating
# points"): for every network input size, precision and keypoint budget, `hfmap eval` builds the
# maps of every scene in ../shared/datasets with that extractor, localizes the queries day and
# night through the device's Localizer, and tools/operating_points.py folds the results.csv files
# into one markdown table (recall, median error, median ms per stage).
#
#   bash tools/operating_points.sh                      # the full grid below
#   POINTS="fp32:640x480:2000 fp32:320x240:1000" bash tools/operating_points.sh
#
# Timings are only comparable between rows made in one run on an otherwise idle machine: the
# script runs the rows one after another with one inference thread and a one-thread map build.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
log() { printf '[points] %s\n' "$*" >&2; }

datasets=${HFLOC_DATASETS:-../shared/datasets}
out=${OUT:-build/operating-points}
bin="${CARGO_TARGET_DIR:-target}/debug"
points=${POINTS:-"fp32:640x480:2000 fp32:640x480:1000 fp32:480x360:2000 fp32:480x360:1000 \
fp32:320x240:2000 fp32:320x240:1000 int8:640x480:2000 int8:480x360:2000 int8:320x240:2000"}
[ -d "$datasets" ] || { log "no datasets at $datasets (set HFLOC_DATASETS)"; exit 1; }
cargo build --workspace --locked --quiet
mkdir -p "$out"
csvs=()
for point in $points; do
  IFS=: read -r precision size keypoints <<<"$point"
  width=${size%x*}
  height=${size#*x}
  dir="$out/$precision-$size-k$keypoints"
  log "$precision $size, $keypoints keypoints -> $dir"
  "$bin/hfmap" eval --dataset "$datasets" --model "models/hfnet-$precision.onnx" \
    --width "$width" --height "$height" --max-keypoints "$keypoints" \
    --method "$precision $size k$keypoints" --conditions day,night --no-match-figures \
    --threads 1 --inference-threads 1 --out "$dir" >"$dir.log" 2>&1 \
    || { log "failed: see $dir.log"; exit 1; }
  csvs+=("$dir/results.csv")
done
python3 tools/operating_points.py "${csvs[@]}" | tee "$out/table.md"
