#!/usr/bin/env bash
# Back from a device session (distill/gpu_run.sh): rejoin its checkpoint and export the student.
#
#   bash tools/model/distill/gpu_collect.sh FILES_AT [RUN_DIR] [MODEL_DIR]
#
# FILES_AT is the folder the `run` tool copied $OUT into. The checkpoint goes to RUN_DIR
# (build/cache/distill/run-gpu), where `python -m distill.train --run RUN_DIR` resumes it and
# where the next session's RESUME takes its parts from (RUN_DIR/parts); the fp32 and int8 files
# of the last step go to MODEL_DIR (build/models/student-gpu) and those of the best validation
# step (best.pt) to MODEL_DIR-best, exported and checked against PyTorch by distill.export here,
# with this machine's torch (the ONNX the device's newer torch would write is not the one the
# model contract was tested with).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
python="${HFLOC_VENV:-$repo/.venv}/bin/python"
files_at="${1:?usage: gpu_collect.sh FILES_AT [RUN_DIR] [MODEL_DIR]}"
absolute() { mkdir -p "$1" && (cd "$1" && pwd); }  # as typed, before the export's cd tools/model
run_dir="$(absolute "${2:-$repo/build/cache/distill/run-gpu}")"
model_dir="$(absolute "${3:-$repo/build/models/student-gpu}")"

parts=("$files_at"/checkpoint.pt.part-*)
if [[ ! -e "${parts[0]}" ]]; then
    echo "gpu_collect: $files_at holds no checkpoint.pt.part-* (did gpu_run.sh finish?)" >&2
    exit 1
fi
cat "${parts[@]}" >"$run_dir/checkpoint.pt.tmp"
mv "$run_dir/checkpoint.pt.tmp" "$run_dir/checkpoint.pt"
for name in training-log.csv losses.png gpu_run.log best.pt; do
    if [[ -f "$files_at/$name" ]]; then cp "$files_at/$name" "$run_dir/$name"; fi
done
mkdir -p "$run_dir/parts"
cp "${parts[@]}" "$run_dir/parts/"
if [[ -f "$run_dir/best.pt" ]]; then cp "$run_dir/best.pt" "$run_dir/parts/"; fi
cd "$repo/tools/model"
"$python" -W ignore -m distill.export --checkpoint "$run_dir/checkpoint.pt" --out "$model_dir"
if [[ -f "$run_dir/best.pt" ]]; then
    "$python" -W ignore -m distill.export --checkpoint "$run_dir/best.pt" --out "$model_dir-best"
fi
echo "gpu_collect: checkpoint $run_dir/checkpoint.pt (parts for RESUME in $run_dir/parts), models in $model_dir and $model_dir-best"
