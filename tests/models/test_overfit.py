"""The learning machinery works: S-MSP's autoregressive decoder, with the formula bound to the
zones, overfits 8 training episodes of one layout in 400 steps (slow, ~10 min).

The ``tiny`` default decodes in parallel with 6 candidates and a summed barrier: better on the
corpus, but it fits 8 episodes far more slowly (``benchmarks/bench_overfit.py``), so the
memorisation check runs the autoregressive decoder, with the paper's averaged barrier.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from torch.utils.data import DataLoader

from datagen.build import tiny_build_args
from loaders.collate import collate_episodes
from models.checkpoint import load_model
from models.config import get_config
from models.scoring import batch_certificates
from models.train import Trainer, open_split

pytestmark = pytest.mark.slow


#: The tiny preset with the autoregressive decoder (teacher forcing falling over the run,
#: two-pass sampling), one candidate and the averaged barrier.
AUTOREGRESSIVE = {
    "model": {"decoding": "autoregressive", "head": "bounded", "candidates": 1},
    "loss": {"obs_reduce": "mean", "w_obs": 1.0},
}


def test_tiny_smsp_overfits_eight_episodes_of_one_layout(tmp_path):
    corpus = tmp_path / "corpus"
    build = [sys.executable, "-m", "datagen.cli", "build", "--split", "train", "--out", str(corpus)]
    build += ["--episodes", "8", *tiny_build_args(episodes_per_layout=8)]
    subprocess.run([*build, "--quiet"], check=True, timeout=600)
    torch.set_num_threads(1)  # the benchmark's setting: same figures
    cfg = get_config("tiny").replace(train={"max_steps": 400, "seed": 0}, **AUTOREGRESSIVE)
    data = open_split(corpus, "train", cfg)
    Trainer("smsp", cfg, tmp_path / "run", progress=False).fit(data)
    model = load_model(tmp_path / "run" / "checkpoints" / "best.pt")
    batch = next(iter(DataLoader(data, batch_size=8, collate_fn=collate_episodes)))
    certs = batch_certificates(model.generate(batch).trajectory, batch)
    assert sum(c.success for c in certs) >= 6, [(c.stl_ok, c.collision_free) for c in certs]
