"""Channels-last images, the JPEG decoder, and batches from DataLoader workers."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from loaders import EpisodeDataset, collate_episodes, make_loader
from loaders.collate import memory_order
from loaders.dataset import decode_rgb
from schemas.episode import read_episode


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


@pytest.mark.parametrize("size", [None, (48, 64)])
def test_worker_batches_equal_batches_loaded_here(corpus: Path, size) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=size)
    want = list(make_loader(ds, batch_size=4))
    loader = make_loader(ds, batch_size=4, num_workers=2)
    for _ in range(2):  # persistent workers: the second epoch reuses them
        got = list(loader)
        assert [b["episode_id"] for b in got] == [b["episode_id"] for b in want]
        for g, w in zip(got, want, strict=True):
            for key, value in w.items():
                if isinstance(value, torch.Tensor):
                    assert torch.equal(g[key], value) and g[key].stride() == value.stride(), key
                else:
                    assert g[key] == value, key
            # Small tensors travel inside the pickled batch, large ones in shared memory.
            assert g["images"].is_shared() and not g["trajectory"].is_shared()
            assert type(g) is dict


def test_chunk_crc_is_the_zlib_crc32() -> None:
    import zlib

    from schemas.mcap_index import crc32

    rng = np.random.default_rng(0)
    for n in (0, 1, 1000, 209_000):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32(data) == zlib.crc32(data)
        assert crc32(memoryview(data)) == zlib.crc32(data)
