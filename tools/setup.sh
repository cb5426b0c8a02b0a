#!/usr/bin/env bash
# Installs what hfloc's build needs on a fresh Debian machine (the demo needs nothing more);
# with --tests also the Python model tooling, the CI test models the test suite runs, and
# Slurm (slurm-wlm, munge) for the sharded-build test under a real scheduler; with --aarch64
# the cross toolchain, qemu-user and the Rust target for the emulated device tests.
# Idempotent: a second run only checks.
#
#   bash tools/setup.sh             # build prerequisites (tools/demo.sh)
#   bash tools/setup.sh --tests     # and Python + test models + Slurm (tools/test.sh)
#   bash tools/setup.sh --aarch64   # and the aarch64 cross build under qemu (tools/test-aarch64.sh)
set -euo pipefail
tests=0
aarch64=0
case "${1:-}" in
  --tests) tests=1 ;;
  --aarch64) aarch64=1 ;;
  "") ;;
  *) printf '[setup] unknown argument %s (--tests or --aarch64)\n' "$1" >&2; exit 2 ;;
esac
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

log() { printf '[setup] %s\n' "$*" >&2; }
# Whether every named command is on PATH (`command -v a b` succeeds when any one is).
have_all() {
  local c
  for c in "$@"; do command -v "$c" >/dev/null 2>&1 || return 1; done
}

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
  if ! have_all slurmctld slurmd sbatch squeue munged; then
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
if [ "$aarch64" = 1 ]; then
  # Test for the very files the cross build and the emulated tests load: the linker, the
  # target's C runtime and libc it links against (libc6-dev-arm64-cross), the dynamic loader
  # qemu finds under the sysroot (libc6-arm64-cross) and qemu itself.
  sysroot=/usr/aarch64-linux-gnu
  if ! have_all aarch64-linux-gnu-gcc qemu-aarch64 \
    || [ ! -e "$sysroot/lib/crt1.o" ] || [ ! -e "$sysroot/lib/libc.so" ] \
    || [ ! -e "$sysroot/lib/ld-linux-aarch64.so.1" ]; then
    log "installing gcc-aarch64-linux-gnu, libc6-dev-arm64-cross and qemu-user"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq && apt-get install -y -qq gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user >/dev/null
  fi
  if ! rustup target list --installed | grep -qx aarch64-unknown-linux-gnu; then
    log "adding the Rust target aarch64-unknown-linux-gnu"
    rustup target add aarch64-unknown-linux-gnu
  fi
fi
log "ready"
