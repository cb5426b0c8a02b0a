#!/usr/bin/env bash
# One device session's distillation: targets from a distill.bundle, then training, results to $OUT.
#
# On the device machine (the `run` tool), with the bundle carried:
#   run(command="bash tools/model/distill/gpu_run.sh", carry=["build/gpu-bundle"], timeout_s=600)
# and back here, `bash tools/model/distill/gpu_collect.sh FILES_AT` rejoins the checkpoint and
# exports the student. A rehearsal on this machine's CPU, every step but the GPU:
#   OUT=/tmp/out DEVICE=cpu MINUTES=0.2 LIMIT=40 BUNDLE=/tmp/bundle bash tools/model/distill/gpu_run.sh
#
# Knobs (environment): BUNDLE (build/gpu-bundle), DEVICE (cuda), MINUTES of training time (6:
# a 10-minute command less the targets, the start-up and a margin; training stops cleanly at
# MINUTES + 1.5 of wall time whatever the steps cost), BATCH (64), LR (1e-3), LIMIT (0: every
# image), RESUME (a folder holding an earlier session's checkpoint parts).
# The device's $OUT takes at most 8 files of 16 MiB: the checkpoint (the optimizer's moments
# included, so a later session resumes it) comes back in 15 MiB parts, beside best.pt, the
# weights of the best validation step (distill.train's score).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
out="${OUT:?OUT must name the folder the results go to}"
bundle="$(cd "${BUNDLE:-$repo/build/gpu-bundle}" && pwd)"
device="${DEVICE:-cuda}"
python="${PYTHON:-python3}"
work="${WORK:-$(mktemp -d)}"
minutes="${MINUTES:-6}"
export PYTHONUNBUFFERED=1

student=$("$python" -c "import json, sys; print(json.load(open(sys.argv[1]))['student'])" "$bundle/index.json")
mkdir -p "$out" "$work/run"
if [[ -n "${RESUME:-}" ]]; then
    cat "$RESUME"/checkpoint.pt.part-* >"$work/run/checkpoint.pt"
    if [[ -f "$RESUME/best.pt" ]]; then cp "$RESUME/best.pt" "$work/run/best.pt"; fi
fi
{
    echo "device: $device; student: $student; $(date -u +%FT%TZ)"
    if [[ "$device" == cuda* ]]; then nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true; fi
    cd "$repo/tools/model"
    start=$(date +%s)
    "$python" -W ignore -m distill.targets --bundle "$bundle" --local-teacher torch --device "$device" \
        --limit "${LIMIT:-0}" --out "$work/targets"
    echo "targets: $(( $(date +%s) - start )) s"
    bf16=()
    if [[ "$device" == cuda* ]]; then bf16=(--bf16); fi
    "$python" -W ignore -m distill.train --device "$device" "${bf16[@]}" --student "$student" \
        --targets "$work/targets" --run "$work/run" --init "$bundle/init.pt" \
        --minutes "$minutes" --max-minutes "$(awk -v m="$minutes" 'BEGIN { print m + 1.5 }')" \
        --batch-size "${BATCH:-64}" --lr "${LR:-1e-3}" --checkpoint-every 2000 --validate-every 500
    echo "total: $(( $(date +%s) - start )) s"
} 2>&1 | tee "$out/gpu_run.log"
split -b 15M -d "$work/run/checkpoint.pt" "$out/checkpoint.pt.part-"
cp "$work/run/best.pt" "$out/best.pt"  # distill.train writes it at its first validation
cp "$work/run/log.csv" "$out/training-log.csv"
cp "$work/run/losses.png" "$out/losses.png"
ls -l "$out"
