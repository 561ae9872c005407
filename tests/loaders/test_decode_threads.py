"""Batches decoded by several threads: same items, same errors, safe across forks."""

from __future__ import annotations

import dataclasses
import os
import shutil
import threading
import time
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
        for _ in range(3):  # pooled batch buffers and decoding threads are reused
            got = ds.__getitems__(indices)
            assert [g["episode_id"] for g in got] == [w["episode_id"] for w in want]
            batch = collate_episodes(got)["images"]
            assert batch.data_ptr() == got[0]["images"].data_ptr()  # still one batch tensor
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
    for it in items:  # the replacement's pixels are in its slot; no other slot is touched
        want = fresh[int(it["episode_id"][-1])]["images"]
        assert torch.equal(it["images"], want)
    batch = collate_episodes(items)["images"]
    assert batch.data_ptr() == items[0]["images"].data_ptr()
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


def test_first_reads_of_a_batch_read_ahead_harmlessly(corpus: Path, tmp_path: Path) -> None:
    from loaders.dataset import _read_ahead

    _read_ahead(str(tmp_path / "absent.mcap"))  # best effort: nothing to read, no error
    root = tmp_path / "gone"
    shutil.copytree(corpus, root)
    (root / "train" / "train_000003.mcap").unlink()
    ds = EpisodeDataset(root, "train", on_error="skip")
    with pytest.warns(UserWarning, match=r"train_000003\.mcap"):
        items = ds.__getitems__([2, 3, 4, -1])
    assert [it["episode_id"] for it in items] == [
        "train_000002",
        "train_000004",
        "train_000004",
        "train_000009",
    ]


def _counting_decodes(ds: EpisodeDataset) -> list[int]:
    """Count the views ``ds`` decodes (from any thread) in the returned list's length."""
    decoded: list[int] = []
    decode = ds._decode_view

    def counted(*args, **kwargs) -> None:
        decode(*args, **kwargs)
        decoded.append(1)

    ds._decode_view = counted  # type: ignore[method-assign]
    return decoded


def _reaches(decoded: list[int], count: int, timeout: float = 10.0) -> int:
    """The count once it has reached ``count`` (or ``timeout`` has passed) and then stayed
    for 0.3 s."""
    deadline = time.monotonic() + timeout
    while len(decoded) < count and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.3)
    return len(decoded)


@pytest.mark.parametrize("shuffle", [False, True])
def test_loader_decodes_the_next_batch_ahead_with_the_same_batches(
    corpus: Path, shuffle: bool
) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 64), decode_threads=2)
    views = len(ds[0]["cameras"])
    generator = torch.Generator().manual_seed(3)
    plain = DataLoader(
        ds, batch_size=3, shuffle=shuffle, generator=generator, collate_fn=collate_episodes
    )
    want = [(b["episode_id"], b["images"].clone(), b["trajectory"]) for b in plain]
    loader = make_loader(ds, batch_size=3, shuffle=shuffle, seed=3)
    assert len(loader) == len(want)
    decoded = _counting_decodes(ds)
    batches = iter(loader)
    first = next(batches)
    # The second batch decodes while the first is in use, before it is asked for.
    two_batches = views * (len(first["episode_id"]) + len(want[1][0]))
    assert _reaches(decoded, two_batches) == two_batches
    got = [first, *batches]
    assert [b["episode_id"] for b in got] == [w[0] for w in want]
    for b, (_, images, trajectory) in zip(got, want, strict=True):
        assert torch.equal(b["images"], images) and torch.equal(b["trajectory"], trajectory)
    assert len(decoded) == views * len(ds)  # each episode decoded once


def test_a_batch_asked_for_other_than_expected_is_read_afresh(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", decode_threads=2)
    one = EpisodeDataset(corpus, "train", decode_threads=1)
    ds.expect_next([5, 6])
    ds.__getitems__([0, 1])
    for indices in ([2, 3], [5, 6], [5, 6]):  # the batch read ahead is given up, not lent
        items = ds.__getitems__(indices)
        assert [it["episode_id"] for it in items] == [f"train_{i:06d}" for i in indices]
        for it, i in zip(items, indices, strict=True):
            assert torch.equal(it["images"], one[i]["images"])


@pytest.mark.parametrize("threads", [2, 3])
def test_an_unreadable_episode_ahead_counts_when_its_batch_comes(
    undecodable_corpus: Path, threads: int
) -> None:
    ds = EpisodeDataset(undecodable_corpus, "train", on_error="skip", decode_threads=threads)
    ds.expect_next([2, 3])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing is said about episode 2 yet
        assert [it["episode_id"] for it in ds.__getitems__([0, 1])] == [
            "train_000000",
            "train_000001",
        ]
    with pytest.warns(UserWarning, match=r"train_000002\.mcap.*view 1"):
        items = ds.__getitems__([2, 3])
    assert [it["episode_id"] for it in items] == ["train_000003", "train_000003"]
    strict = EpisodeDataset(undecodable_corpus, "train", decode_threads=threads)
    strict.expect_next([1, 2])
    strict.__getitems__([0])  # the error belongs to the batch that holds episode 2
    with pytest.raises(CorruptEpisodeError, match=r"train_000002\.mcap.*does not decode"):
        strict.__getitems__([1, 2])
    assert [it["episode_id"] for it in strict.__getitems__([3])] == ["train_000003"]


def test_forked_workers_ignore_a_batch_read_ahead_here(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 64), decode_threads=2)
    want = [b["images"].clone() for b in make_loader(ds, batch_size=3)]
    next(iter(make_loader(ds, batch_size=3)))  # left with the second batch read ahead
    loader = DataLoader(ds, batch_size=3, collate_fn=collate_episodes, num_workers=2, timeout=60)
    got = [b["images"] for b in loader]
    assert len(got) == len(want)
    assert all(torch.equal(g, w) for g, w in zip(got, want, strict=True))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_forked_child_reads_afresh_a_batch_still_decoding_in_the_parent(corpus: Path) -> None:
    from tests.loaders.test_dataset import _exit_code

    ds = EpisodeDataset(corpus, "train", image_size=(48, 64), decode_threads=2)
    one = EpisodeDataset(corpus, "train", image_size=(48, 64), decode_threads=1)
    want = [one[i]["images"] for i in (2, 3)]
    episodes = [read_episode(ds.files[i].path) for i in (2, 3)]
    ahead = {bytes(im.data) for ep in episodes for im in ep.images.values()}
    parent, gate, blocked = os.getpid(), threading.Event(), threading.Event()
    decode = ds._decode_view

    def held(img, *args) -> None:  # the parent's helper stops on the batch read ahead
        helper = threading.current_thread() is not threading.main_thread()
        if os.getpid() == parent and helper and bytes(img.data) in ahead:
            blocked.set()
            gate.wait(30)
        decode(img, *args)

    ds._decode_view = held  # type: ignore[method-assign]
    ds.expect_next([2, 3])
    ds.__getitems__([0, 1])
    try:
        assert blocked.wait(10), "no view of the batch read ahead reached the helper"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # fork with threads running
            pid = os.fork()
        if pid == 0:  # child: the parent's helper never finishes that batch here
            code = 1
            try:
                torch.set_num_threads(1)
                items = ds.__getitems__([2, 3])
                same = all(torch.equal(it["images"], w) for it, w in zip(items, want, strict=True))
                code = 0 if same else 2
            finally:
                os._exit(code)
        assert _exit_code(pid, "the child waited for the parent's decoding threads") == 0
    finally:
        gate.set()
    items = ds.__getitems__([2, 3])  # the parent's own batch read ahead, now finished
    assert all(torch.equal(it["images"], w) for it, w in zip(items, want, strict=True))


def test_decoding_threads_finish_queued_jobs_and_stop_at_exit():
    from loaders.dataset import _Decoders, _Jobs

    decoders = _Decoders(2)  # a pool of its own: the module's shared ones stay untouched
    jobs = _Jobs(decoders)
    out = []
    for k in range(6):
        jobs.submit(lambda k=k: (time.sleep(0.01), out.append(torch.ones(4).sum() + k)))
    decoders.stop()  # what interpreter exit runs (atexit): queued jobs first, then stop
    assert sorted(int(v) for v in out) == [4, 5, 6, 7, 8, 9]
    assert not any(t.is_alive() for t in decoders.threads)
