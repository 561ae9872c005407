"""Channels-last images, the JPEG decoder, and the way worker batches reach the main process."""

from __future__ import annotations

import contextlib
import os
import sys
import time
from multiprocessing.reduction import ForkingPickler
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.multiprocessing  # noqa: F401  (registers the tensor reductions)

from loaders import EpisodeDataset, collate_episodes, make_loader
from loaders.dataset import decode_rgb
from loaders.shm import (
    HEADER,
    INLINE_MAX_BYTES,
    KEPT_BLOCKS,
    POOL_SIZE,
    SharedBlocks,
    WorkerBatch,
    memory_order,
)
from schemas.episode import read_episode

_REBUILD_STORAGE_FD = torch.multiprocessing.reductions.rebuild_storage_fd


def _hwc_contiguous(images: torch.Tensor) -> bool:
    n = images.ndim
    return images.permute(*range(n - 3), n - 2, n - 1, n - 3).is_contiguous()


@pytest.mark.parametrize("size", [None, (48, 64)])
def test_channels_last_items_equal_channels_first_items(corpus: Path, size) -> None:
    last = EpisodeDataset(corpus, "train", image_size=size)
    first = EpisodeDataset(corpus, "train", image_size=size, channels_last=False)
    for i in range(3):
        a, b = last[i]["images"], first[i]["images"]
        assert a.shape == b.shape and a.shape[1] == 3
        assert _hwc_contiguous(a) and not a.is_contiguous()
        assert b.is_contiguous()
        assert torch.equal(a, b)


def test_channels_last_batches_keep_their_layout(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 64))
    # Items loaded one by one are not views of one batch: collate copies, keeping the layout.
    items = [ds[i] for i in range(3)]
    batch = collate_episodes(items)["images"]
    assert batch.shape == (3, *items[0]["images"].shape)
    assert _hwc_contiguous(batch)
    assert torch.equal(batch, torch.stack([it["images"] for it in items]))
    for workers in (0, 2):
        got = next(iter(make_loader(ds, batch_size=3, num_workers=workers)))["images"]
        assert got.stride() == batch.stride(), workers
        assert torch.equal(got, batch), workers
    # Models see the layout as a channels-last 4-D tensor after merging batch and views.
    assert got.flatten(0, 1).is_contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize("size", [None, (48, 64)])
def test_stream_frames_and_cache_in_both_layouts(corpus: Path, tmp_path: Path, size) -> None:
    kw = {"frames": "stream", "image_size": size}  # val: PNG views with stream frames
    want = EpisodeDataset(corpus, "val", channels_last=False, **kw)[0]
    assert len(want["stream_images"]) == 4
    for channels_last in (True, False):
        cache = tmp_path / f"cache-{channels_last}"
        ds = EpisodeDataset(corpus, "val", channels_last=channels_last, cache=cache, **kw)
        for _ in range(2):  # fills the cache, then reads it
            item = ds[0]
            assert torch.equal(item["images"], want["images"])
            assert torch.equal(item["stream_images"], want["stream_images"])
            assert _hwc_contiguous(item["stream_images"]) == channels_last
        assert any(cache.iterdir())


def test_decode_rgb_matches_opencv_into_given_buffers(corpus: Path) -> None:
    ep = read_episode(next((corpus / "train").glob("*.mcap")), stream=False)
    data = next(iter(ep.images.values())).data
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(decode_rgb(data), bgr[..., ::-1])
    out = np.empty_like(bgr)
    assert decode_rgb(data, out=out) is not None
    assert np.array_equal(out, bgr[..., ::-1])
    reduced = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
    assert np.array_equal(decode_rgb(data, 2), reduced[..., ::-1])
    with pytest.raises(ValueError, match="does not fit"):
        decode_rgb(data, out=np.empty((2, 2, 3), np.uint8))
    with pytest.raises(ValueError):
        decode_rgb(data[: len(data) // 2])
    png = cv2.imencode(".png", bgr)[1].tobytes()
    assert np.array_equal(decode_rgb(png), bgr[..., ::-1])
    with pytest.raises(ValueError, match="needs a JPEG"):
        decode_rgb(png, 2)


def test_memory_order() -> None:
    x = torch.zeros(2, 3, 4, 5)
    assert memory_order(x) == [0, 1, 2, 3]
    assert memory_order(x.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)) == [0, 2, 3, 1]
    assert memory_order(x[:, :2]) is None  # not dense
    assert memory_order(x.expand(2, 3, 4, 5)[:, :, :, :1].expand(2, 3, 4, 5)) is None


def _send(batch: WorkerBatch) -> dict:
    """What the main process gets for ``batch`` (pickled as a worker's result queue does)."""
    return ForkingPickler.loads(bytes(ForkingPickler.dumps(batch)))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="shared memory via fds")
def test_worker_batches_send_small_tensors_inline_and_images_through_a_block(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Sender and receiver are this one process, which must not keep its own blocks mapped
    # (they would never look free): this is the path of a receiver without pidfds.
    monkeypatch.setattr(KEPT_BLOCKS, "keep", lambda *args: False)
    blocks = SharedBlocks(size=2)
    shape = (2, 256, 256, 3)  # larger than INLINE_MAX_BYTES
    assert np.prod(shape) > INLINE_MAX_BYTES
    images = blocks.tensor(shape)
    images.fill_(7)
    batch = WorkerBatch(
        images=images.permute(0, 3, 1, 2), trajectory=torch.arange(6.0), formula=["F[0,1](x)"]
    )
    fn, (keys, tensors, arrays, lent, named, token, dropped) = batch.__reduce__()
    assert keys == ["images", "trajectory", "formula"]
    assert set(arrays) == {"trajectory"} and lent == named == {} and "images" in tensors
    del fn, tensors, arrays  # they hold the images
    # A block is lent only by the batch pickling of the pool that owns it.
    with _pool(blocks):
        got = _send(batch)
    assert type(got) is dict and list(got) == keys
    assert torch.equal(got["images"], batch["images"])
    assert got["images"].stride() == batch["images"].stride()
    assert torch.equal(got["trajectory"], torch.arange(6.0)) and got["formula"] == ["F[0,1](x)"]
    block = blocks.blocks[0]
    assert block.state[0] == 1  # the main process holds the batch
    ptr = images.untyped_storage().data_ptr()
    del images, batch
    assert blocks.tensor(shape).untyped_storage().data_ptr() != ptr
    view = got["images"][1]  # a view keeps the block held after the batch is gone
    del got
    assert block.state[0] == 1
    del view
    assert block.state[0] == 0
    again = blocks.tensor((1, 8, 8, 3))  # fits the released block: reused
    assert again.untyped_storage().data_ptr() == ptr
    assert again.storage_offset() == HEADER


@contextlib.contextmanager
def _pool(blocks: SharedBlocks):
    """``blocks`` as this process's worker pool (the one whose blocks batches are lent from)."""
    import loaders.shm as shm

    owner, shm.WORKER_BLOCKS = shm.WORKER_BLOCKS, blocks
    try:
        yield
    finally:
        shm.WORKER_BLOCKS = owner


_DESCRIPTORS_RECEIVED: list[int] = []


def _counting_rebuild_storage_fd(*args):
    _DESCRIPTORS_RECEIVED.append(1)
    return _REBUILD_STORAGE_FD(*args)


def _count_descriptors(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """From now on, one entry per shared-memory descriptor this process receives (unpickling
    looks torch's rebuild function up by name; workers forked after this pickle a reference
    to the module-level wrapper)."""
    import torch.multiprocessing.reductions as reductions

    _DESCRIPTORS_RECEIVED.clear()
    monkeypatch.setattr(reductions, "rebuild_storage_fd", _counting_rebuild_storage_fd)
    return _DESCRIPTORS_RECEIVED


def _unmapped(tokens: set, timeout: float) -> bool:
    """Whether this process keeps no block of the workers of ``tokens`` within ``timeout``."""
    deadline = time.monotonic() + timeout
    while any(key[0] in tokens for key in KEPT_BLOCKS.blocks):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def _worker(conn) -> None:
    """A stand-in ``DataLoader`` worker (a forked child): fills blocks of its own pool on
    request and sends them as a worker's batches."""
    from loaders.shm import WORKER_BLOCKS

    torch.set_num_threads(1)  # as a DataLoader worker: the parent's OpenMP pool is gone
    WORKER_BLOCKS.size = 2
    while True:
        cmd = conn.recv()
        if cmd is None:
            return
        shape, value = cmd
        images = WORKER_BLOCKS.tensor(shape)
        images.numpy()[...] = _pattern(shape, value)
        conn.send(WorkerBatch(images=images.permute(0, 3, 1, 2), pose=torch.zeros(3)))
        serial = next(
            b.serial
            for b in WORKER_BLOCKS.blocks
            if b.storage.data_ptr() == images.untyped_storage().data_ptr()
        )
        del images
        conn.send((serial, sorted(b.serial for b in WORKER_BLOCKS.blocks)))


def _pattern(shape: tuple[int, ...], value: int) -> np.ndarray:
    return ((np.arange(int(np.prod(shape))) % 251 + value) % 256).astype(np.uint8).reshape(shape)


def _expected(shape: tuple[int, ...], value: int) -> torch.Tensor:
    return torch.from_numpy(_pattern(shape, value)).permute(0, 3, 1, 2)


@pytest.mark.skipif(not hasattr(os, "pidfd_open"), reason="blocks are kept where pidfds exist")
def test_a_worker_passes_a_block_once_and_later_batches_name_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    here, there = ctx.Pipe()
    child = ctx.Process(target=_worker, args=(there,), daemon=True)
    child.start()
    passed = _count_descriptors(monkeypatch)

    def receive():
        assert here.poll(30), "the worker did not answer"
        return here.recv()

    try:

        def batch(shape, value):
            here.send((shape, value))
            got, (serial, serials) = receive(), receive()
            assert torch.equal(got["images"], _expected(shape, value))
            assert got["images"].stride() == _expected(shape, value).stride()
            return got, serial, serials

        shape = (3, 200, 200, 3)
        got, first, _ = batch(shape, 1)
        assert len(passed) == 1
        held = got["images"][1]  # a view holds the block: the next batch needs another
        del got
        got2, second, _ = batch(shape, 2)
        assert second != first and len(passed) == 2
        assert torch.equal(held, _expected(shape, 1)[1])  # not overwritten
        del held, got2
        for value in range(3, 9):  # both blocks released: reused, named, no descriptor
            got, serial, serials = batch(shape, value)
            assert serial in (first, second) and serials == [first, second]
            del got
        assert len(passed) == 2
        # A larger batch makes the full pool drop a block; its batch tells the receiver,
        # which unmaps the dropped block.
        batch((2, 2, 2, 3), 0)  # small: inline
        got, _, serials = batch((1, 500, 500, 3), 5)
        assert len(passed) == 3 and len(serials) == 2
        dropped = ({first, second} - set(serials)).pop()
        token = next(key[0] for key in KEPT_BLOCKS.blocks if key[0][0] == child.pid)
        assert {s for t, s in KEPT_BLOCKS.blocks if t == token} == set(serials)
        assert (token, dropped) not in KEPT_BLOCKS.blocks
        del got
    finally:
        here.send(None)
        child.join(10)
    # The worker has exited: its blocks are unmapped here too.
    assert _unmapped({token}, timeout=10)


def test_unsent_blocks_are_reused_once_the_worker_drops_them() -> None:
    blocks = SharedBlocks(size=1)
    a = blocks.tensor((4, 4))
    ptr = a.untyped_storage().data_ptr()
    b = blocks.tensor((4, 4))  # ``a`` is alive: another block (not pooled, the pool is full)
    assert b.untyped_storage().data_ptr() != ptr and len(blocks.blocks) == 1
    del a
    assert blocks.tensor((2, 4)).untyped_storage().data_ptr() == ptr


def test_worker_batches_held_by_the_main_process_are_never_overwritten(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train")
    loader = make_loader(ds, batch_size=2, num_workers=2)
    want = [b["images"].clone() for b in loader]
    held = []
    for epoch in range(4):
        for k, batch in enumerate(loader):
            assert torch.equal(batch["images"], want[k]), (epoch, k)
            if epoch == 0 and k == 0:
                held.append(batch["images"])
            if epoch == 1 and k == 1:
                held.append(batch["images"][1])
            del batch
    assert torch.equal(held[0], want[0])
    assert torch.equal(held[1], want[1][1])


@pytest.mark.skipif(not hasattr(os, "pidfd_open"), reason="blocks are kept where pidfds exist")
def test_workers_pass_each_block_once_and_their_blocks_are_unmapped_when_they_exit(
    corpus: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    passed = _count_descriptors(monkeypatch)
    known = set(KEPT_BLOCKS.blocks)
    ds = EpisodeDataset(corpus, "train", image_size=(192, 288))
    loader = make_loader(ds, batch_size=2, num_workers=2)
    want = [b["images"].clone() for b in loader]
    assert want[0].nbytes > INLINE_MAX_BYTES
    batches = 0
    for _ in range(4):
        for k, batch in enumerate(loader):
            assert torch.equal(batch["images"], want[k])
            batches += 1
    assert len(passed) <= 2 * POOL_SIZE < batches  # each worker passes each block once
    tokens = {key[0] for key in set(KEPT_BLOCKS.blocks) - known}
    assert len(tokens) == 2  # both workers' blocks are kept here
    del loader, batch  # the workers exit
    assert _unmapped(tokens, timeout=20), "blocks outlived the workers"


def test_chunk_crc_is_the_zlib_crc32() -> None:
    import zlib

    from schemas.mcap_index import crc32

    rng = np.random.default_rng(0)
    for n in (0, 1, 1000, 209_000):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32(data) == zlib.crc32(data)
        assert crc32(memoryview(data)) == zlib.crc32(data)
