"""The one-command reproduction runs end to end: the gpu-short profile at smoke size."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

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


def _load_reproduce():
    import importlib.util

    spec = importlib.util.spec_from_file_location("reproduce", ROOT / "scripts" / "reproduce.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["reproduce"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_an_evaluation_is_reused_only_while_newer_than_its_corpus_and_checkpoint(tmp_path):
    import os

    from models.evaluate import CRITERIA, RESULTS_FORMAT

    reproduce = _load_reproduce()
    corpus, out = tmp_path / "corpus", tmp_path / "eval" / "retrieval"
    corpus.mkdir()
    out.mkdir(parents=True)
    manifest, results = corpus / "manifest.json", out / "results.json"
    manifest.write_text("{}")
    done = {"format": RESULTS_FORMAT, "splits": ["test", "val"], **{c: {} for c in CRITERIA}}
    results.write_text(json.dumps(done))
    ran: list[list[str]] = []
    reproduce.run = lambda cmd, log, threads=None: ran.append(cmd)
    profile = reproduce.PROFILES["smoke"]

    def evaluate() -> None:
        reproduce.evaluate(
            profile, corpus, out, tmp_path / "log", "retrieval", None, "test,val", "cpu", False
        )

    os.utime(manifest, (1_000, 1_000))
    evaluate()
    assert ran == []  # newer than the corpus: reused
    os.utime(manifest, (results.stat().st_mtime + 10,) * 2)
    evaluate()  # the corpus was rebuilt after the evaluation: evaluated again
    assert len(ran) == 1 and "retrieval" in ran[0]
    os.utime(manifest, (1_000, 1_000))
    reproduce.evaluate(
        profile, corpus, out, tmp_path / "log", "retrieval", None, "test,val", "cpu", True
    )
    assert len(ran) == 2 and "--tsp" in ran[1]  # asked with TSP, found without: evaluated again


@pytest.mark.slow
def test_design_ablations_alone_train_the_geometry_model_and_write_table_two(tmp_path):
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--profile", "smoke"]
        + ["--ablations", "design", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    table = (out / "table2.md").read_text()
    assert "d) reading the formula" in table and "a) margin" not in table
    assert "| K = 1 candidate |" in table and "Test STL met" in table
    for run in (out / "runs").glob("ablation-*"):
        assert json.loads((run / "config.json").read_text())["model"]["encoder"] == "geometry"
    assert len(list((out / "runs").glob("ablation-*"))) == 6
