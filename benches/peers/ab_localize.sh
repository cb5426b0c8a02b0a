#!/usr/bin/env bash
# Two builds of hfloc side by side on the same machine: `hfloc localize` of every fountain-P11
# image against a map each build compiled itself, the builds alternated ROUNDS times, so both
# see the same load. Prints each run's per-stage medians and peak resident memory.
#
#   bash benches/peers/ab_localize.sh OLD_DIR NEW_DIR [MODEL]
#
# OLD_DIR and NEW_DIR each hold an `hfloc` and an `hfmap` binary (e.g. a copy of
# target/debug from an older commit). MODEL defaults to models/hfnet-fp32.onnx, and OLD_MODEL
# (the old build's model, when the network changed between the builds) to MODEL; extra
# `hfloc localize` flags go in LOCALIZE_FLAGS and `hfmap build` flags in BUILD_FLAGS
# (e.g. BUILD_FLAGS="--width 320 --height 240"), and OLD_BUILD_FLAGS (the old map's, when
# the map's settings are what is compared) defaults to BUILD_FLAGS. ROUNDS defaults to 2.
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
[ $# -ge 2 ] || { sed -n 2,11p "$0" >&2; exit 2; }
old=$1
new=$2
model=${3:-models/hfnet-fp32.onnx}
old_model=${OLD_MODEL:-$model}
new_model=$model
rounds=${ROUNDS:-2}
scene=maps/fountain-P11
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
for side in old new; do
  dir=${!side}
  model_var=${side}_model
  flags=${BUILD_FLAGS:-}
  [ "$side" = old ] && flags=${OLD_BUILD_FLAGS:-$flags}
  for tool in hfloc hfmap; do
    [ -x "$dir/$tool" ] || { echo "ab_localize.sh: no executable $dir/$tool" >&2; exit 1; }
  done
  # shellcheck disable=SC2086 # the build flags are a list of flags
  "$dir/hfmap" build --dataset "$scene" --model "${!model_var}" $flags \
    --out "$work/$side.hfmap" >"$work/$side-build.log" 2>&1 \
    || { echo "ab_localize.sh: $dir/hfmap build failed:" >&2; tail -5 "$work/$side-build.log" >&2; exit 1; }
done
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"
for round in $(seq "$rounds"); do
  for side in old new; do
    dir=${!side}
    model_var=${side}_model
    # shellcheck disable=SC2086 # LOCALIZE_FLAGS is a list of flags
    /usr/bin/time -f "%M" -o "$work/rss" "$dir/hfloc" localize --map "$work/$side.hfmap" \
      --model "${!model_var}" ${LOCALIZE_FLAGS:-} --camera "$scene/cameras.txt" --images "$scene/images" \
      --out "$work/$side-poses.txt" 2>"$work/$side.log" || true
    stages=$(grep -m1 '^median ms' "$work/$side.log" || echo "no timing table (see below)")
    printf 'round %s %-3s %s  peak RSS %s MiB\n' "$round" "$side" "$stages" \
      "$(awk '{printf "%.1f", $1 / 1024}' "$work/rss")"
    grep -q '^median ms' "$work/$side.log" || tail -3 "$work/$side.log"
  done
done
