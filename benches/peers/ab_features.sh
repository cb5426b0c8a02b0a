#!/usr/bin/env bash
# Two builds of hfloc side by side on the same machine: `hfloc features` (resample, inference,
# NMS, sampling) on one fountain-P11 image, the builds alternated ROUNDS times at each input
# size and thread count, so both see the same load. Prints each run's median per stage.
#
#   bash benches/peers/ab_features.sh OLD_DIR NEW_DIR [MODEL]
#
# OLD_DIR and NEW_DIR each hold an `hfloc` binary (e.g. a copy of target/debug from an older
# commit). MODEL defaults to models/hfnet-fp32.onnx, OLD_MODEL (the old build's model, when
# the network changed between the builds) to MODEL. SIZES (default "640x480 320x240"),
# THREADS (default "1 2"), REPEAT (runs per median, default 10) and ROUNDS (default 3).
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
[ $# -ge 2 ] || { sed -n 2,10p "$0" >&2; exit 2; }
old=$1
new=$2
new_model=${3:-models/hfnet-fp32.onnx}
old_model=${OLD_MODEL:-$new_model}
image=maps/fountain-P11/images/0000.jpg
for side in old new; do
  [ -x "${!side}/hfloc" ] || { echo "ab_features.sh: no executable ${!side}/hfloc" >&2; exit 1; }
done
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"
printf '%-8s %-7s %-5s %-3s %9s %9s %9s %9s\n' size threads round side prep_ms infer_ms post_ms total_ms
for size in ${SIZES:-640x480 320x240}; do
  for threads in ${THREADS:-1 2}; do
    for round in $(seq "${ROUNDS:-3}"); do
      for side in old new; do
        model_var=${side}_model
        "${!side}/hfloc" features --model "${!model_var}" --width "${size%x*}" --height "${size#*x}" \
          --threads "$threads" --repeat "${REPEAT:-10}" --image "$image" 2>/dev/null \
          | awk -v s="$size" -v t="$threads" -v r="$round" -v side="$side" \
              'NR == 2 { printf "%-8s %-7s %-5s %-3s %9s %9.1f %9s %9s\n", s, t, r, side, $5, $6 + $7, $8, $9 }'
      done
    done
  done
done
