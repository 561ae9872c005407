"""A reference model shipped with a corpus: trained, added, published, downloaded, evaluated."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from datagen.build import TINY_CONTENT, BuildConfig, build
from datagen.cli import main as datagen
from datagen.release.checkpoints import read_checkpoint_info
from datagen.release.publish import publish
from datagen.release.verify import verify_corpus
from models.checkpoint import load_checkpoint
from models.cli import main as smsp
from schemas.manifest import load_manifest, sha256_file

torch.set_num_threads(1)


def test_a_downloaded_reference_model_evaluates(tmp_path, capsys):
    root = tmp_path / "corpus"
    splits = ("train", "val", "test")
    build(BuildConfig(out=root, splits=splits, episodes=4, seed=3, progress=False, **TINY_CONTENT))
    run = tmp_path / "run"
    argv = ["train", str(root), "--out", str(run), "--max-steps", "2"]
    assert smsp([*argv, "--batch-size", "2", "--quiet"]) == 0
    best = run / "checkpoints" / "best.pt"
    # What datagen reads without torch is what torch reads.
    state = load_checkpoint(best)
    info = read_checkpoint_info(best)
    assert (info.model, info.config, info.step) == ("smsp", state["config"]["name"], state["step"])
    assert info.selected_by == "success" and info.selection_value == -state["best"][0]

    assert datagen(["models", str(root), "--add", f"smsp={best}"]) == 0
    capsys.readouterr()
    assert verify_corpus(root).ok
    published = tmp_path / "published"
    publish(root, str(published), progress=False, deep=False)
    back = tmp_path / "back"
    assert datagen(["download", str(published), "--split", "test", "--models", "--to", str(back),
                    "--quiet"]) == 0  # fmt: skip
    capsys.readouterr()
    shipped = back / "models" / "smsp" / "best.pt"
    assert sha256_file(shipped) == sha256_file(best)
    assert load_manifest(back).models["smsp"].step == state["step"]

    out = tmp_path / "eval"
    argv = ["eval", str(back), "--checkpoint", str(shipped), "--split", "test"]
    assert smsp([*argv, "--out", str(out), "--quiet"]) == 0
    assert "| S-MSP |" in capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    assert results["checkpoint"] == str(shipped)
    assert Path(results["checkpoint"]).is_file()
