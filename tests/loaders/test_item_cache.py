"""Items without camera views (``images=False``), over real MCAP files."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import loaders.dataset as dataset_module
from loaders import EpisodeDataset, collate_episodes, make_loader


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert a[key].dtype == b[key].dtype, key
            assert a[key].shape == b[key].shape, key
            assert a[key].stride() == b[key].stride(), key
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


# ----------------------------------------------------------------------------- images=False


def test_items_without_images_are_the_items_less_their_views(corpus: Path) -> None:
    full = EpisodeDataset(corpus, "train", image_size=(48, 72))
    bare = EpisodeDataset(corpus, "train", image_size=(48, 72), images=False)
    for i in range(len(full)):
        item = full[i]
        del item["images"]
        _assert_same(bare[i], item)
    batch = collate_episodes([bare[0], bare[1]])
    assert "images" not in batch and batch["obstacles"].shape[0] == 2
    assert "images=False" in repr(bare)


def test_items_without_images_decode_nothing(corpus: Path, monkeypatch) -> None:
    def no_decoding(*args, **kwargs):
        raise AssertionError("a view was decoded")

    monkeypatch.setattr(dataset_module, "decode_rgb", no_decoding)
    bare = EpisodeDataset(corpus, "train", images=False)
    for batch in make_loader(bare, batch_size=4):  # the threaded batch path too
        assert "images" not in batch
    with pytest.raises(AssertionError, match="decoded"):
        EpisodeDataset(corpus, "train")[0]


def test_images_option_is_checked(corpus: Path) -> None:
    with pytest.raises(ValueError, match="images must be True or False"):
        EpisodeDataset(corpus, "train", images=0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="stream"):
        EpisodeDataset(corpus, "val", frames="stream", images=False)
