"""The one-command reproduction runs end to end: the gpu-short profile at smoke size."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_short_profile_at_smoke_size_builds_trains_and_evaluates(tmp_path):
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--profile", "gpu-short"]
        + ["--smoke", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    table = (out / "table1.md").read_text()
    rows = ("Retrieval", "S-MSP, retrieval residual + TSP", "S-MSP, geometry tokens (privileged)")
    for row in rows:
        assert f"| {row} | strict |" in table
    for rung in ("baseline", "smsp", "smsp-residual", "smsp-geometry"):
        results = json.loads((out / "eval" / rung / "results.json").read_text())
        assert results["splits"][0] == "test"
        assert (out / "runs" / rung / "checkpoints" / "best.pt").is_file()
    assert (out / "learning_curves.png").stat().st_size > 0
