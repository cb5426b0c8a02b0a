#!/usr/bin/env bash
# The whole test suite: set-up (idempotent), then every workspace test.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
bash tools/setup.sh
export HFLOC_PYTHON="$root/.venv/bin/python"
cargo test --workspace --all-targets --locked
