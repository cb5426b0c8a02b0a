#!/usr/bin/env bash
# Installs what hfloc's build needs on a fresh Debian machine (the demo needs nothing more);
# with --tests also the Python model tooling, the CI test models the test suite runs, and
# Slurm (slurm-wlm, munge) for the sharded-build test under a real scheduler.
# Idempotent: a second run only checks.
#
#   bash tools/setup.sh           # build prerequisites (tools/demo.sh)
#   bash tools/setup.sh --tests   # and Python + test models + Slurm (tools/test.sh)
set -euo pipefail
tests=0
case "${1:-}" in
  --tests) tests=1 ;;
  "") ;;
  *) printf '[setup] unknown argument %s (only --tests)\n' "$1" >&2; exit 2 ;;
esac
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

log() { printf '[setup] %s\n' "$*" >&2; }

command -v cargo >/dev/null || { log "cargo not found: install Rust (rustup) first"; exit 1; }
# rustfmt for the formatting check in tools/test.sh (rustup's minimal profile leaves it out).
cargo fmt --version >/dev/null 2>&1 || rustup component add rustfmt \
  || log "rustfmt unavailable (rustup could not add it): tools/test.sh will skip the format check"

# libclang for the v4l crate's bindgen (V4L2 capture in hfloc-camera). Test for the very
# file clang-sys loads (libclang.so or libclang-N.so): libclang-cpp.so, which llvm-dev brings
# alone, is another library and does not do.
if ! compgen -G "/usr/lib/llvm-*/lib/libclang.so*" >/dev/null \
  && ! compgen -G "/usr/lib/*/libclang-[0-9]*.so*" >/dev/null; then
  log "installing libclang-dev (bindgen for V4L2)"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq && apt-get install -y -qq libclang-dev >/dev/null
fi

if [ "$tests" = 1 ]; then
  # A one-node Slurm for the scheduler test (tests/tests/slurm.rs, tools/cluster/): Debian's
  # slurm-wlm and munge. Test for the very binaries the test starts.
  if ! command -v slurmctld slurmd sbatch squeue munged >/dev/null 2>&1; then
    log "installing slurm-wlm and munge (the Slurm test's one-node cluster)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq && apt-get install -y -qq slurm-wlm munge >/dev/null
  fi

  # Python model tooling: Debian's CPU PyTorch, a venv with onnx and onnxruntime.
  bash tools/model/setup.sh

  # The architecture-true HF-Net with seeded random weights, fp32 and int8, for the tests. Its
  # BN and int8 calibration reads ../shared/trainpool (what CI has); a clone without it
  # calibrates on the bundled scene's images instead (other weights, same architecture).
  test_models=build/models/test
  if [ ! -s "$test_models/hfnet-test-fp32.onnx" ] || [ ! -s "$test_models/hfnet-test-int8.onnx" ]; then
    calib=()
    if [ ! -d ../shared/trainpool ]; then
      log "../shared/trainpool not found: calibrating the test models on maps/fountain-P11/images"
      calib=(--calib-dir maps/fountain-P11/images --calib-count 11)
    fi
    log "exporting the HF-Net test models to $test_models"
    .venv/bin/python tools/model/export_test_model.py --seed 0 --height 240 --width 320 \
      "${calib[@]}" --out "$test_models"
  fi
fi
log "ready"
