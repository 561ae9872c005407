"""A small real corpus for the fuzz campaigns, built once per session (tiny rendering)."""

from __future__ import annotations

from pathlib import Path

import pytest

from datagen.build import TINY_CONTENT, BuildConfig, build


@pytest.fixture(scope="session")
def real_corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """train and ood2, 5 episodes each, built by ``datagen.build`` (a few seconds)."""
    root = tmp_path_factory.mktemp("fuzz") / "corpus"
    splits = ("train", "ood2")
    build(BuildConfig(out=root, splits=splits, episodes=5, seed=11, progress=False, **TINY_CONTENT))
    return root
