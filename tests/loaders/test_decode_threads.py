"""Batches read by several threads: same items, same errors, and workers forked after them."""

from __future__ import annotations

import dataclasses
import shutil
import warnings
from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from loaders import EpisodeDataset, collate_episodes, make_loader
from loaders.dataset import DECODE_THREADS_MAX, available_cpus
from schemas.episode import CorruptEpisodeError, EncodedImage, read_episode, write_episode


@pytest.fixture
def undecodable_corpus(corpus: Path, tmp_path: Path) -> Path:
    """A copy of ``corpus`` whose train episode 2 has a truncated JPEG in view 1: the file
    and its CRCs are sound, the header gives the right size, decoding fails."""
    root = tmp_path / "undecodable"
    shutil.copytree(corpus, root)
    path = root / "train" / "train_000002.mcap"
    ep = read_episode(path)
    name = ep.cameras[1].name
    data = ep.images[name].data
    images = {**ep.images, name: EncodedImage(data[: len(data) // 2], "jpeg")}
    write_episode(path, dataclasses.replace(ep, images=images))
    return root


@pytest.mark.parametrize("channels_last", [True, False])
@pytest.mark.parametrize("size", [None, (48, 64)])
def test_threads_give_the_same_batches(corpus: Path, size, channels_last: bool) -> None:
    kw = {"image_size": size, "channels_last": channels_last}
    one = EpisodeDataset(corpus, "train", decode_threads=1, **kw)
    indices = [7, 0, 3, 3, 9, 1]
    want = one.__getitems__(indices)
    for threads in (2, 3, 5):
        ds = EpisodeDataset(corpus, "train", decode_threads=threads, **kw)
        assert ds.threads() == threads
        for _ in range(3):  # the threads are reused
            got = ds.__getitems__(indices)
            assert [g["episode_id"] for g in got] == [w["episode_id"] for w in want]
            batch = collate_episodes(got)["images"]
            assert batch.stride() == collate_episodes(want)["images"].stride()
            for g, w in zip(got, want, strict=True):
                assert torch.equal(g["images"], w["images"])
                assert torch.equal(g["K"], w["K"]) and torch.equal(g["trajectory"], w["trajectory"])


def test_default_threads_one_per_cpu_here_and_one_in_workers(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train")
    assert ds.decode_threads is None
    assert ds.threads() == min(DECODE_THREADS_MAX, available_cpus())
    in_worker = DataLoader(_Threads(ds), batch_size=None, num_workers=1)
    assert [int(t) for t in in_worker] == [1, 1]
    explicit = EpisodeDataset(corpus, "train", decode_threads=3)
    assert [int(t) for t in DataLoader(_Threads(explicit), batch_size=None, num_workers=1)] == [
        3,
        3,
    ]


class _Threads(Dataset):
    """What ``EpisodeDataset.threads`` says in the process that loads."""

    def __init__(self, ds: EpisodeDataset) -> None:
        self.ds = ds

    def __len__(self) -> int:
        return 2

    def __getitem__(self, index: int) -> int:
        return self.ds.threads()


@pytest.mark.parametrize("bad", [0, -1, True, 1.5, "2"])
def test_bad_decode_threads(corpus: Path, bad) -> None:
    with pytest.raises(ValueError, match="decode_threads"):
        EpisodeDataset(corpus, "train", decode_threads=bad)


@pytest.mark.parametrize("threads", [1, 3])
def test_undecodable_view_is_skipped_in_a_batch(undecodable_corpus: Path, threads: int) -> None:
    ds = EpisodeDataset(undecodable_corpus, "train", on_error="skip", decode_threads=threads)
    with pytest.warns(UserWarning, match=r"train_000002\.mcap.*view 1"):
        items = ds.__getitems__([1, 2, 4, 3])
    ids = [it["episode_id"] for it in items]
    assert ids == ["train_000001", "train_000003", "train_000004", "train_000003"]
    fresh = EpisodeDataset(undecodable_corpus, "train", decode_threads=1)
    for it in items:  # the replacement's own pixels
        want = fresh[int(it["episode_id"][-1])]["images"]
        assert torch.equal(it["images"], want)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # remembered: skipped without a second warning
        assert [it["episode_id"] for it in ds.__getitems__([2, 0])] == [
            "train_000003",
            "train_000000",
        ]


@pytest.mark.parametrize("threads", [1, 3])
def test_undecodable_view_raises_naming_the_file(undecodable_corpus: Path, threads: int) -> None:
    ds = EpisodeDataset(undecodable_corpus, "train", decode_threads=threads)
    with pytest.raises(CorruptEpisodeError, match=r"train_000002\.mcap.*does not decode"):
        ds.__getitems__([0, 1, 2, 3, 4])
    # The dataset goes on working, and the batches after the error are intact.
    good = ds.__getitems__([0, 1, 3])
    one = EpisodeDataset(undecodable_corpus, "train", decode_threads=1)
    for it, i in zip(good, (0, 1, 3), strict=True):
        assert torch.equal(it["images"], one[i]["images"])


def test_threads_in_forked_workers_after_threads_ran_here(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 64), decode_threads=2)
    want = [b["images"].clone() for b in make_loader(ds, batch_size=3)]
    loader = make_loader(ds, batch_size=3, num_workers=2, timeout=60)
    for _ in range(2):
        got = [b["images"] for b in loader]
        assert len(got) == len(want)
        assert all(torch.equal(g, w) for g, w in zip(got, want, strict=True))


@pytest.mark.parametrize("threads", [1, 2])
def test_a_missing_file_in_a_batch_is_skipped(corpus: Path, tmp_path: Path, threads: int) -> None:
    root = tmp_path / "gone"
    shutil.copytree(corpus, root)
    (root / "train" / "train_000003.mcap").unlink()
    ds = EpisodeDataset(root, "train", on_error="skip", decode_threads=threads)
    with pytest.warns(UserWarning, match=r"train_000003\.mcap"):
        items = ds.__getitems__([2, 3, 4, -1])
    assert [it["episode_id"] for it in items] == [
        "train_000002",
        "train_000004",
        "train_000004",
        "train_000009",
    ]


def test_threads_fill_and_read_the_image_cache(corpus: Path) -> None:
    one = EpisodeDataset(corpus, "train", image_size=(48, 64), decode_threads=1)
    ds = EpisodeDataset(corpus, "train", image_size=(48, 64), cache="memory", decode_threads=2)
    indices = list(range(len(ds)))
    for epoch in range(2):
        items = ds.__getitems__(indices)
        for it, i in zip(items, indices, strict=True):
            assert torch.equal(it["images"], one[i]["images"]), (epoch, i)
    assert (ds.cache.hits, ds.cache.misses) == (len(ds), len(ds))
