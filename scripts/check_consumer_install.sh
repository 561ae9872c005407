#!/usr/bin/env bash
# The consumer install, checked from the built distribution: build the wheel and sdist
# (python -m build), install the wheel with only the [hub] extra in a clean virtual
# environment, and there download a small corpus the developer environment built and
# published to a folder, then `datagen info`, a Python read of an episode and
# `datagen verify --files-only`; a verb that needs the generator must say so in one line.
#
# Run it in the developer environment (bash scripts/setup.sh; . .venv/bin/activate).
# WORK (default: a temporary folder, removed afterwards) holds everything it makes;
# DIST (default: WORK/dist) receives the wheel and the sdist.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
KEEP=${WORK:+1}
WORK=${WORK:-$(mktemp -d)}
DIST=${DIST:-$WORK/dist}
[ -n "$KEEP" ] || trap 'rm -rf "$WORK"' EXIT
mkdir -p "$WORK"
step() { echo "== $*"; }

step "build the wheel and the sdist into $DIST"
python -m build --outdir "$DIST" . >"$WORK/build.log" 2>&1 || { cat "$WORK/build.log"; exit 1; }
WHEEL=$(ls "$DIST"/warehouse_stl-*.whl)
ls "$DIST"

step "build and publish a small corpus to a folder (developer environment)"
TINY=$(python -c "from datagen.build import tiny_build_args; print(*tiny_build_args(episodes_per_layout=2))")
# shellcheck disable=SC2086 # TINY is a list of options
datagen build --preset mini --episodes 2 $TINY --workers 2 --out "$WORK/corpus" --quiet
datagen publish "$WORK/corpus" --to "$WORK/published" --quiet

step "consumer install: $(basename "$WHEEL")[hub] in a clean virtual environment"
python -m venv "$WORK/consumer"
CONSUMER=$WORK/consumer/bin
"$CONSUMER/python" -m pip install --quiet --upgrade pip
"$CONSUMER/python" -m pip install --quiet "$WHEEL[hub]"
"$CONSUMER/python" -m pip show --quiet warehouse-stl >/dev/null
# Nothing of the clone may be read from here on: run outside it, with its PYTHONPATH cleared.
cd "$WORK"
unset PYTHONPATH
for module in cv2 pybullet ompl trimesh torch; do
  if "$CONSUMER/python" -c "import $module" 2>/dev/null; then
    echo "the [hub] install holds $module" >&2
    exit 1
  fi
done
"$CONSUMER/python" -c "import datagen, pathlib, sys; sys.exit(str(pathlib.Path('$ROOT')) in datagen.__file__)"

step "datagen download from the published folder"
"$CONSUMER/datagen" download "$WORK/published" --split test,val --to "$WORK/downloaded" --quiet

step "datagen info"
"$CONSUMER/datagen" info "$WORK/downloaded"
# Into a closed pipe: it ends quietly (no traceback on stderr).
{ "$CONSUMER/datagen" info "$WORK/downloaded" --json 2>"$WORK/pipe.err" || true; } | head -c 1 >/dev/null
if [ -s "$WORK/pipe.err" ]; then cat "$WORK/pipe.err" >&2; exit 1; fi

step "read an episode in Python"
"$CONSUMER/python" - "$WORK/downloaded" <<'EOF'
import sys
from pathlib import Path

from schemas import stl
from schemas.episode import read_episode

path = sorted(Path(sys.argv[1]).glob("test/*.mcap"))[0]
ep = read_episode(path)  # as docs/loading.md reads one
rho = stl.robustness(stl.parse(ep.formula), stl.predicate_signals(ep.trajectory, ep.regions))
assert rho > 0, f"{path}: the expert does not satisfy its formula (robustness {rho})"
print(f"{path.name}: {ep.formula}; {len(ep.trajectory)} poses, robustness {rho:.3f}")
EOF

step "datagen verify --files-only"
"$CONSUMER/datagen" verify "$WORK/downloaded" --files-only --quiet

step "a verb that needs the generator names the extra in one line"
set +e
"$CONSUMER/datagen" verify "$WORK/downloaded" --quiet 2>"$WORK/err"
rc=$?
set -e
cat "$WORK/err"
if [ "$rc" -ne 2 ] || [ "$(wc -l <"$WORK/err")" -ne 1 ] || ! grep -q "\[gen\] extra" "$WORK/err"; then
  echo "datagen verify without [gen] did not end in one line naming the extra (exit $rc)" >&2
  exit 1
fi
echo "the consumer install works"
