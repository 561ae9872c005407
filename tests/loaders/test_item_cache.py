"""Items without camera views (``images=False``) and the in-memory item cache
(:class:`loaders.item_cache.CachedItems`), over real MCAP files."""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path

import pytest
import torch

import loaders.dataset as dataset_module
from loaders import CachedItems, EpisodeDataset, collate_episodes, make_loader
from loaders.item_cache import item_nbytes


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


# ----------------------------------------------------------------------------- CachedItems


def test_cached_items_equal_the_datasets_and_come_from_memory(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 72))
    cached = CachedItems(EpisodeDataset(corpus, "train", image_size=(48, 72)))
    assert len(cached) == len(ds)
    for _ in range(2):
        for i in range(len(ds)):
            _assert_same(cached[i], ds[i])
    assert (cached.misses, cached.hits, cached.cached) == (len(ds), len(ds), len(ds))
    assert cached.nbytes == sum(item_nbytes(ds[i]) for i in range(len(ds)))
    _assert_same(cached[-1], ds[len(ds) - 1])
    with pytest.raises(IndexError):
        cached[len(ds)]


def test_cached_batches_equal_uncached_ones(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 72))
    cached = CachedItems(EpisodeDataset(corpus, "train", image_size=(48, 72)))
    for epoch in range(2):
        plain = list(make_loader(ds, batch_size=3, shuffle=True, seed=epoch))
        fast = list(make_loader(cached, batch_size=3, shuffle=True, seed=epoch))
        assert len(plain) == len(fast)
        for a, b in zip(plain, fast, strict=True):
            _assert_same(a, b)
    assert cached.misses == len(ds) and cached.hits == len(ds)
    # A batch naming one missing episode twice reads it once and gives two equal copies.
    twice = CachedItems(ds).__getitems__([4, 4, 5])
    _assert_same(twice[0], twice[1])
    assert twice[0]["images"].data_ptr() != twice[1]["images"].data_ptr()


def test_what_a_caller_does_to_an_item_does_not_reach_the_cache(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 72))
    cached = CachedItems(ds)
    item = cached[0]
    item["images"].zero_()
    item["trajectory"] += 1.0
    item["regions"].clear()
    _assert_same(cached[0], ds[0])


def test_the_cache_keeps_no_more_than_its_bound(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 72))
    one = item_nbytes(ds[0])
    cached = CachedItems(ds, max_bytes=3 * one + one // 2)
    assert cached.fill() == 3 and cached.nbytes <= cached.max_bytes
    for i in range(len(ds)):  # items beyond the bound are read each time, and still right
        _assert_same(cached[i], ds[i])
    assert cached.cached == 3
    nothing = CachedItems(ds, max_bytes=0)
    _assert_same(nothing[2], ds[2])
    assert nothing.cached == 0
    with pytest.raises(ValueError, match="max_bytes"):
        CachedItems(ds, max_bytes=-1)


def test_workers_share_a_cache_filled_before_they_start(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 72))
    cached = CachedItems(EpisodeDataset(corpus, "train", image_size=(48, 72)))
    assert cached.fill() == len(ds)
    # The files are out of reach now: the workers can only serve the items from the cache.
    inner = cached.dataset
    inner.files = [dataclasses.replace(f, path=f.path + ".gone") for f in inner.files]
    plain = list(make_loader(ds, batch_size=4))
    for a, b in zip(plain, make_loader(cached, batch_size=4, num_workers=2), strict=True):
        _assert_same(dict(a), dict(b))
    # A pickled copy (what a spawned worker gets) starts empty and reads what it needs.
    copy = pickle.loads(pickle.dumps(CachedItems(ds)))
    copy.fill()
    again = pickle.loads(pickle.dumps(copy))
    assert again.cached == 0 and again.nbytes == 0
    _assert_same(again[1], ds[1])


def test_the_cache_applies_its_transform_to_every_item(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 72))
    calls = []

    def mark(item: dict) -> dict:
        calls.append(item["episode_id"])
        item["marked"] = True
        return item

    cached = CachedItems(ds, transform=mark)
    assert cached[0]["marked"] and cached[0]["marked"] and len(calls) == 2
    assert "marked" not in ds[0]
