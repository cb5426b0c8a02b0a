#!/usr/bin/env bash
# Prepares the Python environment for tools/model: Debian's CPU PyTorch for /usr/bin/python3 and a
# repo-local .venv (with system site-packages, so it sees that torch) holding pinned onnx and
# onnxruntime. Idempotent and non-interactive: CI runs it as root on a fresh Debian machine.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="$repo/.venv"
system_python=/usr/bin/python3
log="$(mktemp -t hfloc-model-setup.XXXXXX.log)"
trap 'rm -f "$log"' EXIT

die() {
    echo "tools/model/setup.sh: error: $*" >&2
    if [[ -s "$log" ]]; then
        echo "---- last lines of the failing step ----" >&2
        tail -n 30 "$log" >&2
    fi
    exit 1
}

[[ -x "$system_python" ]] || die "$system_python not found: this script expects Debian's python3 (bookworm)"

# Debian's torch is the only CPU-only torch we may use; apt only when something is missing.
debian_imports='import torch, torchvision, numpy, PIL, ensurepip, venv'
if ! "$system_python" -c "$debian_imports" >"$log" 2>&1; then
    command -v apt-get >/dev/null || die "apt-get not found, cannot install python3-torch"
    [[ "$(id -u)" == 0 ]] || die "python3-torch is missing and installing it needs root (run as root or: sudo apt-get install python3-torch python3-torchvision python3-venv python3-pil)"
    echo "tools/model/setup.sh: installing Debian packages python3-torch python3-torchvision python3-venv python3-pil (a few minutes)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >"$log" 2>&1 || die "apt-get update failed"
    apt-get install -y -qq --no-install-recommends \
        python3-torch python3-torchvision python3-venv python3-pil >"$log" 2>&1 \
        || die "apt-get install of python3-torch python3-torchvision python3-venv python3-pil failed"
    "$system_python" -c "$debian_imports" >"$log" 2>&1 \
        || die "Debian packages installed but '$debian_imports' still fails in $system_python"
fi

if [[ ! -x "$venv/bin/python" ]]; then
    "$system_python" -m venv --system-site-packages "$venv" >"$log" 2>&1 \
        || die "could not create the virtual environment $venv"
fi

# Skip pip (about 10 s of index queries) when every name==version pin is already installed.
pins_met='
import sys
from importlib import metadata
for line in open(sys.argv[1]):
    line = line.split("#")[0].strip()
    if "==" in line:
        name, version = line.split("==")
        try:
            if metadata.version(name) != version:
                sys.exit(1)
        except metadata.PackageNotFoundError:
            sys.exit(1)
'
if ! "$venv/bin/python" -c "$pins_met" "$here/requirements.txt" >/dev/null 2>&1; then
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-input \
        -r "$here/requirements.txt" >"$log" 2>&1 \
        || die "pip install -r tools/model/requirements.txt into $venv failed"
fi
# Packages whose declared requirements would pull the PyPI (CUDA) torch wheel or numpy 2:
# installed without their dependencies, which Debian's packages and the pins above meet.
if ! "$venv/bin/python" -c "$pins_met" "$here/requirements-nodeps.txt" >/dev/null 2>&1; then
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-input --no-deps \
        -r "$here/requirements-nodeps.txt" >"$log" 2>&1 \
        || die "pip install --no-deps -r tools/model/requirements-nodeps.txt into $venv failed"
fi

check='
import sys
import numpy, torch, onnx, onnxruntime, kornia, matplotlib
if "site-packages" in torch.__file__ and "/usr/lib/python3/dist-packages" not in torch.__file__:
    sys.exit(f"torch is not Debian'"'"'s: {torch.__file__} (the PyPI wheel must not be installed)")
if int(numpy.__version__.split(".")[0]) >= 2:
    sys.exit(f"numpy {numpy.__version__} is not compatible with Debian'"'"'s torch; numpy < 2 required")
print(f"torch {torch.__version__}, onnx {onnx.__version__}, onnxruntime {onnxruntime.__version__}, numpy {numpy.__version__}")
'
versions="$("$venv/bin/python" -c "$check" 2>"$log")" \
    || die "the environment is broken: 'import torch, onnx, onnxruntime' fails in $venv/bin/python"
echo "tools/model/setup.sh: ready ($versions) in $venv"
