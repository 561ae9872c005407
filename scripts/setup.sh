#!/usr/bin/env bash
# One-shot set-up on a fresh machine: a virtual environment in .venv with torch, WarehouseSTL
# with all extras and the developer tools, and Rerun analytics off.
#
#   bash scripts/setup.sh            # the CPU build of torch
#   bash scripts/setup.sh --cuda     # the CUDA build (multi-GB); the same as WSTL_TORCH=cuda
#   bash scripts/setup.sh --dry-run  # say which torch would be installed from where, and stop
#
# The CPU build comes from PyTorch's CPU index (WSTL_TORCH_CPU_INDEX) when the machine reaches
# it, else from a CPU wheel pip already finds in its configured sources (find-links, a local
# index); with neither, the script stops and says so. A plain `pip install torch` from PyPI
# would pull the CUDA build and its CUDA packages on Linux: that happens only when asked.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
TORCH_SPEC=${WSTL_TORCH_SPEC:-torch==2.13.0}
CPU_INDEX=${WSTL_TORCH_CPU_INDEX:-https://download.pytorch.org/whl/cpu}
FLAVOUR=${WSTL_TORCH:-cpu}
DRY_RUN=0
for arg in "$@"; do
  case "$arg" in
    --cuda) FLAVOUR=cuda ;;
    --cpu) FLAVOUR=cpu ;;
    --dry-run) DRY_RUN=1 ;;
    *) echo "setup.sh: unknown argument $arg (use --cpu, --cuda, --dry-run)" >&2; exit 2 ;;
  esac
done

# Whether PyTorch's CPU index answers (10 s at most).
cpu_index_reachable() {
  "$PYTHON" - "$CPU_INDEX" <<'EOF'
import sys
import urllib.request

try:
    urllib.request.urlopen(sys.argv[1].rstrip("/") + "/torch/", timeout=10).close()
except Exception:
    sys.exit(1)
EOF
}

# The CPU wheel pip resolves TORCH_SPEC to from its configured sources, as "VERSION URL";
# nothing when it resolves to none or to a build that is not a CPU one.
local_cpu_wheel() {
  "$PYTHON" -m pip install --dry-run --ignore-installed --no-deps --quiet --report - \
    "$TORCH_SPEC" 2>/dev/null | "$PYTHON" -c '
import json, sys
try:
    items = json.load(sys.stdin)["install"]
except (ValueError, KeyError):
    sys.exit(0)
for item in items:
    version, url = item["metadata"]["version"], item["download_info"]["url"]
    if item["metadata"]["name"].lower() == "torch" and version.endswith("+cpu"):
        print(version, url)
' || true
}

# Sets TORCH_ARGS (the pip arguments) and TORCH_FROM (where the wheel comes from).
choose_torch() {
  case "$FLAVOUR" in
    cuda)
      TORCH_ARGS=("$TORCH_SPEC")
      TORCH_FROM="the CUDA build from PyPI (with its CUDA packages)"
      ;;
    cpu)
      if cpu_index_reachable; then
        TORCH_ARGS=("$TORCH_SPEC" --index-url "$CPU_INDEX")
        TORCH_FROM="the CPU build from PyTorch's CPU index $CPU_INDEX"
        return
      fi
      local found
      found=$(local_cpu_wheel) || true
      if [ -z "$found" ]; then
        echo "setup.sh: PyTorch's CPU index $CPU_INDEX cannot be reached and pip finds no CPU" \
          "build of $TORCH_SPEC in its configured sources; point PIP_FIND_LINKS at a folder" \
          "holding one, or install the CUDA build with --cuda" >&2
        exit 1
      fi
      TORCH_ARGS=("torch==${found%% *}")
      TORCH_FROM="the CPU wheel ${found#* } (pip's configured sources; $CPU_INDEX cannot be reached)"
      ;;
    *)
      echo "setup.sh: WSTL_TORCH must be cpu or cuda, got '$FLAVOUR'" >&2
      exit 2
      ;;
  esac
}

choose_torch
if [ "$DRY_RUN" -eq 1 ]; then
  echo "torch: $TORCH_FROM"
  echo "pip install ${TORCH_ARGS[*]}"
  exit 0
fi

[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -m pip install --quiet "${TORCH_ARGS[@]}"
python -m pip install --quiet -e ".[all,dev]"
rerun analytics disable >/dev/null 2>&1 || true
echo "torch $(python -c 'import torch; print(torch.__version__)') from $TORCH_FROM"
echo "WarehouseSTL is set up in .venv (activate it with: . .venv/bin/activate)"
