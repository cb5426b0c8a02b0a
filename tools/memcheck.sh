#!/usr/bin/env bash
# The test binaries that drive tract, run under Electric Fence: every heap block is placed
# against an unmapped page, so a kernel that reads past its buffer stops at the faulting
# instruction instead of crashing CI now and then. That is how tract 0.23.10's AMX int8
# kernel was caught (see EXCLUDED_TRACT_KERNELS in crates/hfloc-net/src/model.rs); run this
# after upgrading tract, and re-run it with TRACT_CPU_ISA=+amx-int8 to see whether an
# excluded kernel has been fixed.
#
#   bash tools/memcheck.sh        # root (apt, sysctl); about 10 minutes on two cores
#
# x86_64 only: the runner wraps the host's own test binaries.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
log() { printf '[memcheck] %s\n' "$*" >&2; }

bash tools/setup.sh
efence=/usr/lib/libefence.so
if [ ! -e "$efence" ]; then
  log "installing electric-fence"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq && apt-get install -y -qq electric-fence >/dev/null
fi
# Two mappings per allocation: tract's graph optimisation alone needs far more than the
# default 65,530.
if [ "$(sysctl -n vm.max_map_count)" -lt 4000000 ]; then
  sysctl -q -w vm.max_map_count=4000000
fi

export HFLOC_PYTHON="$root/.venv/bin/python"
# 16-byte alignment keeps malloc's guarantee (Rust relies on it); over-reads of fewer than
# 16 bytes past a block go unseen.
export CARGO_TARGET_X86_64_UNKNOWN_LINUX_GNU_RUNNER="env EF_ALIGNMENT=16 LD_PRELOAD=$efence"
log "tests: tract against onnxruntime (fp32, int8, other input sizes), map build with the test model"
cargo test --workspace --locked --test parity --test build_fountain -- --test-threads 1
log "bench smoke runs: inference of every model found, the whole frame"
cargo test --workspace --locked --bench inference --bench frame
log "no out-of-bounds access found"
