#!/usr/bin/env bash
# The whole test suite: set-up (idempotent), then every workspace test.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
bash tools/setup.sh
# Formatting first: it takes a second and names the file that drifted.
cargo fmt --all -- --check
export HFLOC_PYTHON="$root/.venv/bin/python"
# The model tools' own tests (export, quantisation, distillation maths): about 30 s.
(cd tools/model && "$HFLOC_PYTHON" -W ignore -m unittest discover -s . -p 'test_*.py')
cargo test --workspace --all-targets --locked
