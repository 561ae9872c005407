"""A format-2 corpus (``tests/data/format2``, built by generator 0.2.0) still verifies, loads,
trains and evaluates; the builder refuses to add format-3 episodes to it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from datagen.build import BuildConfig, BuildError, check_compatible
from datagen.release.verify import verify_corpus
from loaders import EpisodeDataset
from models.cli import main
from schemas.episode import read_episode

FORMAT2 = Path(__file__).resolve().parents[1] / "data" / "format2"

torch.set_num_threads(1)


def test_a_format2_corpus_verifies() -> None:
    report = verify_corpus(FORMAT2)
    assert report.ok, report.format()
    assert report.files_checked == report.episodes_decoded == 4


@pytest.mark.parametrize("frames", ["static", "stream"])
def test_a_format2_corpus_loads(frames: str) -> None:
    data = EpisodeDataset(FORMAT2, "train", frames=frames)
    assert len(data) == 2
    for i, f in enumerate(data.files):
        item = data[i]
        ep = read_episode(f.path, stream=False)
        assert item["episode_id"] == ep.episode_id
        assert np.array_equal(np.asarray(item["trajectory"]), ep.trajectory[1:].astype(np.float32))
        assert tuple(item["images"].shape) == (4, 3, 32, 48)
        if frames == "stream":
            assert list(np.asarray(item["stream_t"])) == [80]


def test_a_format2_corpus_trains_and_evaluates(tmp_path: Path) -> None:
    run, out = tmp_path / "run", tmp_path / "eval"
    common = [str(FORMAT2), "--quiet"]
    assert main(["train", "--config", "tiny", "--out", str(run), "--max-steps", "2"]
                + ["--batch-size", "2", "--num-workers", "0", *common]) == 0  # fmt: skip
    best = run / "checkpoints" / "best.pt"
    assert best.is_file()
    assert main(["eval", "--checkpoint", str(best), "--split", "test", "--out", str(out),
                 *common]) == 0  # fmt: skip
    scores = json.loads((out / "results.json").read_text())
    assert "test" in json.dumps(scores)


def test_the_builder_refuses_to_add_to_a_format2_corpus(tmp_path: Path) -> None:
    root = tmp_path / "format2"
    shutil.copytree(FORMAT2, root)
    config = BuildConfig(
        out=root,
        splits=("train",),
        episodes=3,
        seed=5,
        height=32,
        width=48,
        frame_stride=80,
        episodes_per_layout=2,
        train_layouts=1,
        progress=False,
    )
    with pytest.raises(BuildError, match="another config"):
        check_compatible(config)
