#!/usr/bin/env bash
# Judge a trained student against the shipped one: issue #13's accuracy floor and #15's gates.
#
#   bash tools/model/distill/gate.sh MODEL_DIR        # e.g. build/models/student-gpu
#
# Runs `hfmap eval` (every scene of ../shared/datasets, day, night and dark) on MODEL_DIR's fp32
# and int8 files and on the shipped fp32 student, one after another with the same binary (about
# 25 s each here), then distill/gate.py with them and, when tools/eval_all.sh has left them in
# build/eval-all, the teachers' and COLMAP SIFT's rows. Results in build/gate/<MODEL_DIR name>/;
# exits as gate.py does (0: every gate passed).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)"
cd "$root"
model_dir="${1:?usage: gate.sh MODEL_DIR (holding hfnet-fp32.onnx and hfnet-int8.onnx)}"
for file in hfnet-fp32.onnx hfnet-int8.onnx; do
    [[ -s "$model_dir/$file" ]] || { echo "gate.sh: $model_dir/$file is missing" >&2; exit 2; }
done
datasets=${HFLOC_DATASETS:-../shared/datasets}
out="build/gate/$(basename "$model_dir")"
bin="${CARGO_TARGET_DIR:-target}/debug"
cargo build --workspace --locked --quiet  # the workspace's features: -p alone rebuilds tract
mkdir -p "$out"

evaluate() {  # method model folder
    "$bin/hfmap" eval --dataset "$datasets" --model "$2" --method "$1" \
        --conditions day,night,dark --out "$3" >"$3.log" 2>&1 \
        || { echo "gate.sh: hfmap eval of $2 failed; its log: $3.log" >&2; exit 2; }
}
evaluate "candidate fp32" "$model_dir/hfnet-fp32.onnx" "$out/fp32"
evaluate "candidate int8" "$model_dir/hfnet-int8.onnx" "$out/int8"
evaluate "shipped fp32" models/hfnet-fp32.onnx "$out/shipped"

references=()
if [[ -s build/eval-all/teachers/results.csv ]]; then
    references+=(--teachers build/eval-all/teachers/results.csv)
else
    echo "gate.sh: no teachers' results (bash tools/eval_all.sh makes them): #15's gap not judged" >&2
fi
if [[ -s build/eval-all/colmap-sift/results.csv ]]; then
    references+=(--sift build/eval-all/colmap-sift/results.csv)
else
    echo "gate.sh: no COLMAP SIFT results (bash tools/eval_all.sh makes them): #15's item 4 not judged" >&2
fi
python3 tools/model/distill/gate.py --candidate "$out/fp32/results.csv" \
    --device-model "$out/int8/results.csv" --shipped "$out/shipped/results.csv" "${references[@]}" \
    | tee "$out/gate.md"
