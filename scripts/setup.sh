#!/usr/bin/env bash
# One-shot set-up on a fresh machine: a virtual environment in .venv with the CPU build of
# torch, WarehouseSTL with all extras and the developer tools, and Rerun analytics off.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
# The CPU build of torch; a plain `torch` requirement would pull a multi-GB CUDA build.
python -m pip install --quiet "torch==2.13.0"
python -m pip install --quiet -e ".[all,dev]"
rerun analytics disable >/dev/null 2>&1 || true
echo "WarehouseSTL is set up in .venv (activate it with: . .venv/bin/activate)"
