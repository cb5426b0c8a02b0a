#!/usr/bin/env bash
# Inference cost of the HF-Net student against its teachers, in tract, back to back on one
# machine: the paper's claim is that HF-Net is about 7x cheaper than its two teachers together.
# Also times the student's int8 forms and a width-0.75 network of the same design (seeded random
# weights: cost only), so the width and quantisation choices in models/MODEL.md are measured.
#
#   bash benches/peers/student_vs_teachers.sh     # REPEAT (default 5) runs after one warm-up
#
# Needs `cargo build --workspace`, models/ and the teachers (tools/model/teachers/build_teachers.sh).
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
hfloc="${CARGO_TARGET_DIR:-target}/debug/hfloc"
python=.venv/bin/python
image=maps/fountain-P11/images/0000.jpg
repeat=${REPEAT:-5}
teachers=build/models/teachers
variants=build/models/student-variants
mkdir -p "$variants"

# The same student with every convolution int8 (for the mixed-precision choice) and a width-0.75
# network with the student's heads (for the width choice).
if [ ! -s "$variants/hfnet-int8-full.onnx" ]; then
  "$python" tools/model/quantize.py --model models/hfnet-fp32.onnx --out "$variants/hfnet-int8-full.onnx" --calib-count 32 >&2
fi
if [ ! -s "$variants/w075/hfnet-test-fp32.onnx" ]; then
  "$python" tools/model/export_test_model.py --seed 0 --height 480 --width 640 --width-multiplier 0.75 \
    --clusters 8 --global-dim 512 --out "$variants/w075" >&2
fi

time_ms() { # model [global model] -> median total ms per image
  local extra=()
  if [ $# -gt 1 ]; then extra=(--global-model "$2"); fi
  "$hfloc" features --model "$1" "${extra[@]}" --width 640 --height 480 --threads "$threads" \
    --repeat "$repeat" --image "$image" 2>/dev/null | awk 'NR==2 {print $9}'
}

printf '%-44s %7s %10s %10s\n' network threads total_ms vs_fp32
for threads in 1 "$(nproc)"; do
  base=$(time_ms models/hfnet-fp32.onnx)
  row() { printf '%-44s %7s %10.1f %10.2f\n' "$1" "$threads" "$2" "$(awk -v a="$2" -v b="$base" 'BEGIN {print a / b}')"; }
  row "HF-Net student fp32 (width 1.0)" "$base"
  row "HF-Net student int8, mixed (shipped)" "$(time_ms models/hfnet-int8.onnx)"
  row "HF-Net student int8, every conv" "$(time_ms "$variants/hfnet-int8-full.onnx")"
  row "HF-Net width 0.75 fp32 (random weights)" "$(time_ms "$variants/w075/hfnet-test-fp32.onnx")"
  row "HF-Net width 0.75 int8 (random weights)" "$(time_ms "$variants/w075/hfnet-test-int8.onnx")"
  if [ -s "$teachers/disk-480x640.onnx" ]; then
    row "teachers: DISK + GeM global" "$(time_ms "$teachers/disk-480x640.onnx" "$teachers/global-480x640.onnx")"
  fi
done
