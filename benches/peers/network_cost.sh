#!/usr/bin/env bash
# What the student's shape costs in tract, to choose the network the next distillation trains
# (issue #13's levers): HF-Net at width 1.0 and 0.75, with full or depthwise-separable 3x3 head
# convolutions, seeded random weights (cost, not quality), each timed by `hfloc features` at
# 640x480, 480x360 and 320x240 on one thread, the networks alternated ROUNDS times; the
# shipped student runs beside them as the reference. Also prints each network's multiply-adds
# (tract's count, from --profile-ops).
#
#   bash benches/peers/network_cost.sh     # ROUNDS (default 3), REPEAT (default 10), THREADS (1)
#
# Needs `cargo build --workspace` and tools/model/setup.sh's venv.
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
hfloc="${CARGO_TARGET_DIR:-target}/debug/hfloc"
python=.venv/bin/python
image=maps/fountain-P11/images/0000.jpg
variants=build/models/student-variants
declare -A flags=(
  [w100-full]="--width-multiplier 1.0"
  [w100-sep]="--width-multiplier 1.0 --separable-heads"
  [w075-full]="--width-multiplier 0.75"
  [w075-sep]="--width-multiplier 0.75 --separable-heads"
)
names=(student w100-full w100-sep w075-full w075-sep)
model() { if [ "$1" = student ]; then echo models/hfnet-fp32.onnx; else echo "$variants/$1/hfnet-test-fp32.onnx"; fi; }
for name in "${names[@]:1}"; do
  if [ ! -s "$(model "$name")" ]; then
    # shellcheck disable=SC2086 # the flags are a list
    "$python" tools/model/export_test_model.py --seed 0 --height 480 --width 640 ${flags[$name]} \
      --clusters 8 --global-dim 512 --out "$variants/$name" >&2
  fi
done
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"
printf '%-10s %12s %10s\n' network 'MMAC@640x480' 'file_MB'
for name in "${names[@]}"; do
  macs=$("$hfloc" features --model "$(model "$name")" --width 640 --height 480 --image "$image" \
    --profile-ops 1 2>/dev/null | awk '$1 != "op" && NF == 6 && $5 ~ /^[0-9.]+$/ {s += $5} END {printf "%.0f", s}')
  printf '%-10s %12s %10.1f\n' "$name" "$macs" "$(($(stat -c %s "$(model "$name")") / 1000))e-3"
done
printf '%-10s %-8s %-5s %9s %9s\n' network size round infer_ms total_ms
for size in 640x480 480x360 320x240; do
  for round in $(seq "${ROUNDS:-3}"); do
    for name in "${names[@]}"; do
      "$hfloc" features --model "$(model "$name")" --width "${size%x*}" --height "${size#*x}" \
        --threads "${THREADS:-1}" --repeat "${REPEAT:-10}" --image "$image" 2>/dev/null \
        | awk -v n="$name" -v s="$size" -v r="$round" 'NR == 2 { printf "%-10s %-8s %-5s %9.1f %9s\n", n, s, r, $6 + $7, $9 }'
    done
  done
done
