#!/usr/bin/env bash
# The same ONNX models under onnxruntime and under tract, back to back on this machine,
# single-thread and all cores; prints median milliseconds per run and the ratio tract/ort.
#
#   bash benches/peers/inference.sh [MODEL.onnx ...]
#
# Default models: the HF-Net-architecture test models (fp32, int8) at 640x480 and 320x240,
# and the DISK teacher at 320x240 when build/models/teachers/ has it (DISK at 640x480 runs
# about 5 s a run: name build/models/teachers/disk-480x640.onnx explicitly). REPEAT (default
# 10) runs per configuration, after one warm-up. Only local-feature models can be timed on
# the tract side (`hfloc features`); tract_ms is the model's whole inference (its local and
# its on-demand global plan, `local_ms + global_ms`) with no pre- or post-processing, as ort_ms is.
#
# Needs `bash tools/setup.sh` (venv with onnxruntime) and `cargo build --workspace`.
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
python=.venv/bin/python
hfloc="${CARGO_TARGET_DIR:-target}/debug/hfloc"
image=maps/fountain-P11/images/0000.jpg
repeat=${REPEAT:-10}
models=("$@")
if [ ${#models[@]} -eq 0 ]; then
  dir=build/models/test-480x640
  if [ ! -s "$dir/hfnet-test-fp32.onnx" ]; then
    "$python" tools/model/export_test_model.py --seed 0 --height 480 --width 640 --global-dim 1024 --out "$dir" >&2
  fi
  models=("$dir/hfnet-test-fp32.onnx" "$dir/hfnet-test-int8.onnx")
  for extra in build/models/test/hfnet-test-fp32.onnx build/models/test/hfnet-test-int8.onnx \
    build/models/teachers/disk-240x320.onnx; do
    if [ -s "$extra" ]; then models+=("$extra"); fi
  done
fi
threads_all=$(nproc)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

printf '%-34s %9s %7s %10s %10s %8s\n' model input threads ort_ms tract_ms tract/ort
for model in "${models[@]}"; do
  size=$("$python" -c "import onnx,sys; d=onnx.load(sys.argv[1], load_external_data=False).graph.input[0].type.tensor_type.shape.dim; print(d[2].dim_value, d[3].dim_value)" "$model")
  read -r h w <<<"$size"
  for threads in 1 "$threads_all"; do
    "$python" tools/model/ort_run.py --model "$model" --image "$image" --height "$h" --width "$w" \
      --threads "$threads" --repeat "$repeat" --out "$tmp/ort" >/dev/null
    ort=$("$python" -c "import json,sys; print(json.load(open(sys.argv[1]))['median_ms'])" "$tmp/ort/outputs.json")
    tract=$("$hfloc" features --model "$model" --width "$w" --height "$h" --threads "$threads" --repeat "$repeat" \
      --image "$image" 2>/dev/null | awk 'NR==2 {print $6 + $7}')
    ratio=$(awk -v a="$tract" -v b="$ort" 'BEGIN {printf "%.2f", a / b}')
    printf '%-34s %9s %7s %10.1f %10.1f %8s\n' "$(basename "$model")" "${w}x${h}" "$threads" "$ort" "$tract" "$ratio"
  done
done
