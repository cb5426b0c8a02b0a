#!/usr/bin/env bash
# The whole test suite: set-up (idempotent), then every workspace test.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
bash tools/setup.sh --tests
# Formatting first: it takes a second and names the file that drifted.
if cargo fmt --version >/dev/null 2>&1; then
  cargo fmt --all -- --check
else
  echo "[test] rustfmt not installed: format check skipped" >&2
fi
# The workspace lints (no unwrap, no stray prints) hold in every crate and test.
if cargo clippy --version >/dev/null 2>&1; then
  cargo clippy --workspace --all-targets --locked -- -D warnings
else
  echo "[test] clippy not installed: lint check skipped" >&2
fi
export HFLOC_PYTHON="$root/.venv/bin/python"
# The model tools' own tests (export, quantisation, distillation maths): about 30 s.
(cd tools/model && "$HFLOC_PYTHON" -W ignore -m unittest discover -s . -p 'test_*.py')
cargo test --workspace --all-targets --locked
