#!/usr/bin/env bash
# The device crates' tests built for aarch64 and run under qemu-aarch64 (user-mode emulation),
# so the ARM-only code paths run in CI: tract's NEON kernels and our own aarch64 kernels. hfmap
# and the benches are host tools (plotting, rayon) and stay out. `tools/setup.sh --aarch64`
# installs the cross toolchain, qemu-user and the Rust target when they are missing; expects
# tools/test.sh to have run (it creates the venv and the test models the tests read).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
target=aarch64-unknown-linux-gnu
sysroot=/usr/aarch64-linux-gnu

bash tools/setup.sh --aarch64

runner="qemu-aarch64 -L $sysroot"
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="$runner"
export HFLOC_TEST_RUNNER="$runner"
export HFLOC_PYTHON="$root/.venv/bin/python"
# The zero-allocation localizer test (22 tract runs) takes over 9 minutes under emulation; it
# runs natively in tools/test.sh, and everything else, parity with onnxruntime included, here.
# hfloc-e2e drives the host's binaries end to end (tools/test.sh runs it).
cargo test --workspace --exclude hfmap --exclude hfloc-benches --exclude hfloc-e2e \
  --target "$target" --locked -- \
  --skip localize_after_warm_up_makes_no_system_allocations
