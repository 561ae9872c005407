"""Fixtures for the loader tests: small real episode corpora from :mod:`loaders.testing`."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from loaders.testing import damage_static_images, make_episode, write_corpus

__all__ = ["damage_static_images", "make_episode", "write_corpus"]


@pytest.fixture(scope="session")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """train: 10 JPEG episodes (4 views, 96x144); val: 3 PNG episodes with stream frames."""
    root = tmp_path_factory.mktemp("corpus")
    return write_corpus(
        root,
        {"train": 10, "val": 3},
        seed=1,
        per_split={"val": {"image_format": "png", "frame_stride": 20}},
    )


@pytest.fixture
def damage_images() -> Callable[[Path], None]:
    """:func:`damage_static_images`, for tests that damage a file themselves."""
    return damage_static_images


@pytest.fixture
def corrupt_corpus(corpus: Path, tmp_path: Path) -> Path:
    """A copy of ``corpus`` whose train episode 2 has damaged image bytes."""
    root = tmp_path / "corrupt"
    shutil.copytree(corpus, root)
    damage_static_images(root / "train" / "train_000002.mcap")
    return root
