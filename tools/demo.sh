#!/usr/bin/env bash
# The main job on the bundled scene, with the committed HF-Net student (models/hfnet-fp32.onnx:
# one network for keypoints, local and global descriptors): set up, compile a map of
# maps/fountain-P11 from its references, localize its queries with the device binary, and
# evaluate against the ground truth, day, night and dark. Nothing is downloaded but packages.
#
# The map goes to build/maps/fountain-P11.hfmap, where firmware-config/*.toml look for it.
# HFLOC_MODEL=models/hfnet-int8.onnx runs the same job with the int8 student.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
log() { printf '[demo] %s\n' "$*" >&2; }

bash tools/setup.sh

log "building hfloc (the first build compiles tract: about 15 minutes on two cores)"
cargo build --workspace --locked --quiet
bin="${CARGO_TARGET_DIR:-target}/debug"

scene=maps/fountain-P11
model=${HFLOC_MODEL:-models/hfnet-fp32.onnx}
map=build/maps/fountain-P11.hfmap
out=build/demo
mkdir -p "$out" build/maps

log "compiling the map from $scene/references.txt with $model"
"$bin/hfmap" build --dataset "$scene" --model "$model" --out "$map"
"$bin/hfmap" info "$map"

log "localizing $scene/queries.txt"
"$bin/hfloc" localize --map "$map" --model "$model" \
  --camera "$scene/cameras.txt" --images "$scene/images" --list "$scene/queries.txt" --out "$out/poses.txt"
cat "$out/poses.txt"

log "evaluating against the ground truth (recall and timing tables)"
"$bin/hfmap" eval --dataset "$scene" --map "$map" --model "$model" --method "HF-Net ($(basename "$model" .onnx))" \
  --conditions day,night,dark --out "$out/eval"
cat "$out/eval/report.md"
log "report, results.csv, cumulative_errors.png and match figures in $out/eval"
