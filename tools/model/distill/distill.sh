#!/usr/bin/env bash
# Retrain the HF-Net student from scratch (or resume), export fp32 + int8 to models/, measure it.
#
#   tools/model/distill/distill.sh                 # targets (cached), train, export, quality
#   tools/model/distill/distill.sh --steps 2400    # extra flags go to distill.train
#   HFLOC_SKIP_QUALITY=1 tools/model/distill/distill.sh
#
# Every step is resumable: targets already in build/cache/distill/targets-240x320 are kept, and
# distill.train resumes from build/cache/distill/run/checkpoint.pt (delete the folder to start
# over). Needs tools/model/setup.sh's venv; builds the teachers when they are missing.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
python="${HFLOC_VENV:-$repo/.venv}/bin/python"

bash "$repo/tools/model/setup.sh"
bash "$repo/tools/model/teachers/build_teachers.sh"

cd "$repo/tools/model"
"$python" -W ignore -m distill.targets
"$python" -W ignore -m distill.train "$@"
"$python" -W ignore -m distill.export
if [[ -z "${HFLOC_SKIP_QUALITY:-}" ]]; then
    "$python" -W ignore -m distill.quality --fp32 "$repo/models/hfnet-fp32.onnx" \
        --int8 "$repo/models/hfnet-int8.onnx" --out "$repo/build/eval/quality.json"
fi
