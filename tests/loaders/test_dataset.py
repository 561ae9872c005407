"""EpisodeDataset, collate_episodes, the image cache and normalisation over real MCAP files."""

from __future__ import annotations

import dataclasses
import os
import pickle
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from loaders import (
    EpisodeDataset,
    ImagesToFloat,
    NormalizePoses,
    collate_episodes,
    compute_normalization,
    make_loader,
)
from loaders.collate import CollateError
from loaders.dataset import jpeg_size, reduction_factor
from loaders.image_cache import ImageCache
from schemas import stl
from schemas.episode import CorruptEpisodeError, read_episode, write_episode
from schemas.manifest import load_manifest
from tests.helpers import fuzz_kit

REPO = Path(__file__).resolve().parents[2]


def _decode(data: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).transpose(2, 0, 1))


def _assert_items_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert a[key].dtype == b[key].dtype, key
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


# ----------------------------------------------------------------------------- items


def test_items_equal_read_episode(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train")
    assert len(ds) == 10
    for i, f in enumerate(ds.files):
        ep = read_episode(f.path, stream=False)
        item = ds[i]
        V = len(ep.cameras)
        assert item["images"].dtype == torch.uint8
        assert item["images"].shape == (V, 3, 96, 144)
        for v, cam in enumerate(ep.cameras):
            assert np.array_equal(item["images"][v].numpy(), _decode(ep.images[cam.name].data))
            assert torch.equal(item["K"][v], torch.tensor(cam.K, dtype=torch.float32))
            assert torch.allclose(
                item["world_from_camera"][v],
                torch.tensor(cam.world_from_camera, dtype=torch.float32),
                atol=1e-6,
            )
        assert item["cameras"] == [c.name for c in ep.cameras]
        start = torch.tensor(ep.start_pose, dtype=torch.float32)
        assert torch.equal(item["start_pose"], start)
        assert torch.equal(start, torch.tensor(ep.trajectory[0], dtype=torch.float32))
        expert = torch.tensor(ep.trajectory[1:], dtype=torch.float32)
        assert item["trajectory"].shape == (ep.horizon, 3)
        assert torch.equal(item["trajectory"][:, :2], expert[:, :2])
        assert torch.allclose(item["trajectory"][:, 2], expert[:, 2], atol=1e-6, rtol=0)
        assert item["formula"] == ep.formula
        assert item["stl_tokens"] == stl.structural_tokens(stl.parse(ep.formula))
        assert item["regions"] == ep.regions
        assert len(item["obstacles"]) == len(ep.obstacles)
        for o, ob in enumerate(ep.obstacles):
            n = len(ob.vertices)
            assert torch.equal(item["obstacles"][o, :n], torch.tensor(ob.polygon).float())
            assert item["vertex_mask"][o].sum() == n
            assert not item["obstacles"][o, n:].any()
        assert item["obstacle_mask"].all()
        a = ep.arena
        assert item["arena"].tolist() == pytest.approx([a.x_min, a.y_min, a.x_max, a.y_max])
        limits = [ep.d_max, ep.dpsi_max, ep.robot_radius]
        assert torch.equal(item["limits"], torch.tensor(limits, dtype=torch.float32))
        for key in ("subset", "episode_id", "split", "layout_id", "template_id", "horizon"):
            assert item[key] == getattr(ep, key), key


def test_views_by_name_and_count(corpus: Path) -> None:
    full = EpisodeDataset(corpus, "train")[0]
    by_name = EpisodeDataset(corpus, "train", views=["cam2", "cam0"])[0]
    assert by_name["cameras"] == ["cam2", "cam0"]
    assert torch.equal(by_name["images"], full["images"][[2, 0]])
    assert torch.equal(by_name["K"], full["K"][[2, 0]])
    assert torch.equal(by_name["world_from_camera"], full["world_from_camera"][[2, 0]])
    by_count = EpisodeDataset(corpus, "train", views=3)[0]
    assert by_count["cameras"] == ["cam0", "cam1", "cam2"]
    assert torch.equal(by_count["images"], full["images"][:3])
    with pytest.raises(CorruptEpisodeError, match="cam9"):
        EpisodeDataset(corpus, "train", views=["cam9"])[0]


def test_resize_matches_inter_area_and_scales_intrinsics(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 60), reduced_decode=False)
    item = ds[1]
    ep = read_episode(ds.files[1].path, stream=False)
    assert item["images"].shape == (4, 3, 48, 60)
    for v, cam in enumerate(ep.cameras):
        rgb = _decode(ep.images[cam.name].data).transpose(1, 2, 0)
        want = cv2.resize(rgb, (60, 48), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
        assert np.array_equal(item["images"][v].numpy(), want)
        # A world point projects to the same place in the resized image.
        p_world = np.array([1.0, 2.0, 0.0, 1.0])
        p_cam = np.linalg.inv(cam.world_from_camera) @ p_world
        u, w_, z = cam.K @ p_cam[:3]
        u0, v0 = u / z, w_ / z
        uk, vk, zk = item["K"][v].double().numpy() @ p_cam[:3]
        assert uk / zk == pytest.approx((u0 + 0.5) * 60 / 144 - 0.5, abs=1e-4)
        assert vk / zk == pytest.approx((v0 + 0.5) * 48 / 96 - 0.5, abs=1e-4)


def test_reduced_decoding_is_close_to_full_decode_and_area_resize(corpus: Path) -> None:
    # 96x144 JPEGs: 48x72 and 40x60 take the 1/2 scale, 24x36 the 1/4, 12x18 the 1/8.
    for size in ((48, 72), (40, 60), (24, 36), (12, 18)):
        fast = EpisodeDataset(corpus, "train", image_size=size)
        exact = EpisodeDataset(corpus, "train", image_size=size, reduced_decode=False)
        for i in (0, 3):
            a, b = fast[i]["images"].numpy(), exact[i]["images"].numpy()
            assert a.shape == b.shape == (4, 3, *size)
            diff = np.abs(a.astype(np.int16) - b.astype(np.int16))
            assert diff.mean() <= 2.0, (size, diff.mean())
            assert not np.array_equal(a, b)  # the reduced path really ran
            assert torch.equal(fast[i]["K"], exact[i]["K"])


def test_reduced_decoding_only_for_jpeg_at_fitting_sizes(corpus: Path) -> None:
    assert reduction_factor((96, 144), (48, 72)) == 2
    assert reduction_factor((96, 144), (49, 72)) == 1  # not 2x smaller in height
    assert reduction_factor((96, 144), (48, 73)) == 1
    assert reduction_factor((480, 720), (96, 144)) == 4
    assert reduction_factor((480, 720), (60, 90)) == 8
    assert reduction_factor((96, 144), (96, 144)) == 1
    ep = read_episode(EpisodeDataset(corpus, "train").files[0].path, stream=False)
    jpeg = ep.images["cam0"].data
    assert jpeg_size(jpeg) == (96, 144)
    png = read_episode(EpisodeDataset(corpus, "val").files[0].path, stream=False)
    assert jpeg_size(png.images["cam0"].data) is None
    assert jpeg_size(b"\xff\xd8\xff") is None  # truncated header
    # Sizes that do not fit a factor decode in full: identical to the exact path.
    for size in ((60, 90), (96, 144)):
        fast = EpisodeDataset(corpus, "train", image_size=size)[2]["images"]
        exact = EpisodeDataset(corpus, "train", image_size=size, reduced_decode=False)[2]
        assert torch.equal(fast, exact["images"])
    # PNG views never take the reduced path, even where the size would allow it.
    fast = EpisodeDataset(corpus, "val", image_size=(24, 36))[0]["images"]
    exact = EpisodeDataset(corpus, "val", image_size=(24, 36), reduced_decode=False)[0]
    assert torch.equal(fast, exact["images"])
    with pytest.raises(ValueError, match="reduced_decode"):
        EpisodeDataset(corpus, "train", reduced_decode="yes")  # type: ignore[arg-type]


def test_stream_frames(corpus: Path) -> None:
    static = EpisodeDataset(corpus, "val")
    ds = EpisodeDataset(corpus, "val", frames="stream", views=["cam1", "cam3"])
    assert "stream_images" not in static[0]
    for i, f in enumerate(ds.files):
        ep = read_episode(f.path)
        item = ds[i]
        times = sorted({fr.t for fr in ep.stream})
        assert item["stream_t"].tolist() == times == [20, 40, 60, 80]
        assert item["stream_images"].shape == (4, 2, 3, 96, 144)
        for s, t in enumerate(times):
            frames = {fr.camera: fr for fr in ep.stream if fr.t == t}
            for v, name in enumerate(["cam1", "cam3"]):
                got = item["stream_images"][s, v].numpy()
                assert np.array_equal(got, _decode(frames[name].data))
        assert torch.equal(item["images"], static[i]["images"][[1, 3]])


def test_geometry_only_episodes_give_items_without_images(corpus: Path, tmp_path: Path) -> None:
    root = tmp_path / "geometry"
    shutil.copytree(corpus, root)
    for path in (root / "val").glob("*.mcap"):
        ep = read_episode(path)
        write_episode(path, dataclasses.replace(ep, images={}, stream=[]))
    (root / "manifest.json").unlink()  # its digests are the rendered files'
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no manifest: the split folder is globbed
        rendered = EpisodeDataset(corpus, "val")
        for kw in ({}, {"frames": "stream"}, {"cache": "memory"}, {"views": 2}):
            ds = EpisodeDataset(root, "val", **kw)  # type: ignore[arg-type]
            for i in range(len(ds)):
                item, full = ds[i], rendered[i]
                assert not {"images", "stream_images", "stream_t"} & item.keys(), kw
                assert set(full) - set(item) == {"images"}
                for key in ("trajectory", "obstacles", "start_pose", "arena", "limits"):
                    assert torch.equal(item[key], full[key]), key
                n = 2 if kw.get("views") else 4
                assert item["K"].shape == (n, 3, 3) and item["cameras"] == full["cameras"][:n]
        batch = collate_episodes([ds[0], ds[1]])
        assert "images" not in batch and batch["trajectory"].shape[0] == 2


# ----------------------------------------------------------------------------- listing


def test_subsets_filter_uses_manifest(corpus: Path) -> None:
    manifest = load_manifest(corpus)
    want = sorted(e.path for e in manifest.select(["train"]) if e.subset in ("only-AND", "and-or"))
    ds = EpisodeDataset(corpus, "train", subsets=["only-AND", "and-or"])
    assert len(ds) == len(want) > 0
    assert sorted(Path(f.path).relative_to(corpus).as_posix() for f in ds.files) == want
    assert {ds[i]["subset"] for i in range(len(ds))} == {"only-AND", "and-or"}
    with pytest.raises(ValueError, match="unknown subsets"):
        EpisodeDataset(corpus, "train", subsets=["only-NOT"])


def test_without_manifest_globs_with_a_warning(corpus: Path, tmp_path: Path) -> None:
    root = tmp_path / "bare"
    shutil.copytree(corpus / "train", root / "train")
    with pytest.warns(UserWarning, match="manifest"):
        ds = EpisodeDataset(root, "train", subsets=["single-G"])
    assert len(ds) == 2
    assert all(ds[i]["subset"] == "single-G" for i in range(len(ds)))
    with pytest.warns(UserWarning), pytest.raises(ValueError, match="no episodes"):
        EpisodeDataset(root, "val")


def test_bad_arguments(corpus: Path) -> None:
    with pytest.raises(ValueError, match="frames"):
        EpisodeDataset(corpus, "train", frames="video")
    with pytest.raises(ValueError, match="on_error"):
        EpisodeDataset(corpus, "train", on_error="ignore")
    with pytest.raises(ValueError, match="image_size"):
        EpisodeDataset(corpus, "train", image_size=(0, 10))
    with pytest.raises(ValueError, match="views"):
        EpisodeDataset(corpus, "train", views=0)
    with pytest.raises(ValueError, match="unknown split"):
        EpisodeDataset(corpus, "training")
    with pytest.raises(ValueError, match="not in"):
        EpisodeDataset(corpus, "ood2")
    with pytest.raises(FileNotFoundError):
        EpisodeDataset(corpus / "nowhere", "train")
    ds = EpisodeDataset(corpus, "train")
    with pytest.raises(IndexError):
        ds[len(ds)]
    assert ds[-1]["episode_id"] == ds[len(ds) - 1]["episode_id"]


# ----------------------------------------------------------------------------- errors


def test_corrupt_file_raise_names_the_file(corrupt_corpus: Path) -> None:
    ds = EpisodeDataset(corrupt_corpus, "train")
    with pytest.raises(CorruptEpisodeError, match="train_000002.mcap"):
        ds[2]
    ds[3]  # the others still read


def test_corrupt_file_skip_takes_the_next_valid(corrupt_corpus: Path) -> None:
    ds = EpisodeDataset(corrupt_corpus, "train", on_error="skip")
    with pytest.warns(UserWarning, match="train_000002.mcap"):
        item = ds[2]
    assert item["episode_id"] == "train_000003"
    _assert_items_equal(item, ds[3])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert ds[2]["episode_id"] == "train_000003"  # remembered: no second warning


def test_missing_file_is_an_episode_error(corpus: Path, tmp_path: Path) -> None:
    root = tmp_path / "c"
    shutil.copytree(corpus, root)
    (root / "train" / "train_000009.mcap").unlink()
    with pytest.raises(CorruptEpisodeError, match="train_000009"):
        EpisodeDataset(root, "train")[9]
    with pytest.warns(UserWarning):
        assert EpisodeDataset(root, "train", on_error="skip")[9]["episode_id"] == "train_000000"


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("uncompressed_size", 1 << 40),
        ("both uncompressed_size", 1375 << 30),  # the reader once allocated 1.3 TiB for it
        ("chunk_length", 1 << 40),  # once a MemoryError
        ("chunk_start_offset", 1 << 62),  # once a raw OSError (EINVAL) from the seek
        ("message_index_offsets[0].offset", 1 << 40),
    ],
)
def test_forged_chunk_index_is_an_episode_error_and_skipped(
    corpus: Path, tmp_path: Path, name: str, value: int
) -> None:
    """Sizes forged with every CRC (and the manifest's SHA-256) recomputed."""
    root = tmp_path / "c"
    shutil.copytree(corpus, root)
    victim = root / "train" / "train_000002.mcap"
    data = victim.read_bytes()
    if name.startswith("both "):  # the chunk's own header too (the data CRC recomputed)
        name = name.removeprefix("both ")
        header = (fuzz_kit.field_named(data, f"chunk[0].{name}"), value)
        forged = fuzz_kit.forge(
            data, fuzz_kit.field_named(data, f"chunk_index[0].{name}"), value, header
        )
    else:
        forged = fuzz_kit.forge(data, fuzz_kit.field_named(data, f"chunk_index[0].{name}"), value)
    victim.write_bytes(forged)
    for frames in ("static", "stream"):
        with pytest.raises(CorruptEpisodeError, match="train_000002.mcap"):
            EpisodeDataset(root, "train", frames=frames)[2]
        ds = EpisodeDataset(root, "train", frames=frames, on_error="skip")
        with pytest.warns(UserWarning, match="train_000002.mcap"):
            assert ds[2]["episode_id"] == "train_000003"
        ds = EpisodeDataset(root, "train", frames=frames, on_error="skip")
        with pytest.warns(UserWarning, match="train_000002.mcap"):
            batch = ds.__getitems__([1, 2])
        assert [it["episode_id"] for it in batch] == ["train_000001", "train_000003"]


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("episode_id", "train_000007"),
        ("split", "val"),
        ("subset", "only-OR"),
        ("layout_id", "elsewhere"),
        ("template_id", "tpl-9"),
        ("dt", "2.0"),
    ],
)
def test_metadata_values_are_checked_against_the_file(
    corpus: Path, tmp_path: Path, key: str, value: str
) -> None:
    """The metadata record has no CRC of its own: a changed value once reached the item."""
    root = tmp_path / "c"
    shutil.copytree(corpus, root)
    victim = root / "train" / "train_000002.mcap"
    data = victim.read_bytes()
    victim.write_bytes(fuzz_kit.rewrite_metadata(data, lambda meta: {**meta, key: value}))
    with pytest.raises(CorruptEpisodeError, match="train_000002.mcap.*metadata record"):
        EpisodeDataset(root, "train")[2]
    # A byte changed in place (the data section's CRC now wrong) fails read_episode too.
    record = next(r for r in fuzz_kit.data_records(data) if r.op == fuzz_kit.OP_METADATA)
    at = data.index(b"train_000002", record.at)
    flipped = bytearray(data)
    flipped[at + len("train_00000")] ^= 0x01  # train_000002 -> train_000003
    victim.write_bytes(bytes(flipped))
    with pytest.raises(CorruptEpisodeError, match="names episode 'train_000003'"):
        EpisodeDataset(root, "train")[2]
    with pytest.raises(CorruptEpisodeError, match="data section CRC"):
        read_episode(victim, stream=False)


def test_forged_message_index_is_an_episode_error(corpus: Path, tmp_path: Path) -> None:
    root = tmp_path / "c"
    shutil.copytree(corpus, root)
    victim = root / "train" / "train_000001.mcap"
    data = victim.read_bytes()
    fields = [f for f in fuzz_kit.int_fields(data) if f.name.startswith("message_index[")]
    refused = 0
    for field in fields:
        for value in (1 << 40, (1 << 64) - 1):
            victim.write_bytes(fuzz_kit.forge(data, field, value))
            try:
                EpisodeDataset(root, "train", frames="stream")[1]
            except CorruptEpisodeError as exc:
                assert "train_000001.mcap" in str(exc)
                refused += 1
    assert refused > len(fields)  # the other forgeries hit indexes of topics never read


# ----------------------------------------------------------------------------- workers


def test_dataloader_workers_match_in_process(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 72))
    blob = pickle.dumps(ds)
    ds[0]
    assert len(pickle.dumps(ds)) == len(blob) < 8000  # nothing decoded travels to workers
    want = [collate_episodes([ds[i] for i in range(b, min(b + 4, 10))]) for b in (0, 4, 8)]
    loader = make_loader(ds, batch_size=4, num_workers=2, persistent_workers=True)
    for _epoch in range(2):
        got = list(loader)
        assert len(got) == 3
        for g, w in zip(got, want, strict=True):
            assert g["episode_id"] == w["episode_id"]
            for key in ("images", "trajectory", "obstacles", "stl_ids", "K"):
                assert torch.equal(g[key], w[key]), key


def test_shuffled_loader_is_reproducible(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", views=1, image_size=(24, 36))
    order = [b["episode_id"] for b in make_loader(ds, batch_size=3, shuffle=True, seed=7)]
    again = [b["episode_id"] for b in make_loader(ds, batch_size=3, shuffle=True, seed=7)]
    other = [b["episode_id"] for b in make_loader(ds, batch_size=3, shuffle=True, seed=8)]
    assert order == again != other


@pytest.mark.parametrize("workers", [0, 1])
def test_loader_takes_a_sampler_and_a_collate_fn_of_the_callers(corpus: Path, workers: int) -> None:
    ds = EpisodeDataset(corpus, "train", views=1, image_size=(24, 36), decode_threads=2)
    picked = [7, 2, 5, 0, 9]
    loader = make_loader(
        ds,
        batch_size=2,
        num_workers=workers,
        sampler=picked,
        collate_fn=lambda items: [it["episode_id"] for it in items],
    )
    want = [[f"train_{i:06d}" for i in picked[k : k + 2]] for k in range(0, len(picked), 2)]
    assert list(loader) == want
    with pytest.raises(ValueError, match="sampler or shuffle"):
        make_loader(ds, batch_size=2, sampler=picked, shuffle=True)


def test_a_workers_corrupt_episode_reaches_the_caller_as_its_own_type(
    corrupt_corpus: Path,
) -> None:
    from schemas.cli import one_line

    ds = EpisodeDataset(corrupt_corpus, "train", views=1, image_size=(24, 36))
    loader = make_loader(ds, batch_size=2, num_workers=1, sampler=[0, 2])
    with pytest.raises(CorruptEpisodeError) as caught:
        list(loader)
    err = caught.value
    assert "DataLoader worker process" in str(err)  # the worker's traceback is kept
    assert err.path == str(corrupt_corpus / "train" / "train_000002.mcap")
    assert "CRC" in err.reason
    assert one_line(err) == f"{err.path}: {err.reason}"


# ----------------------------------------------------------------------------- cache


def test_memory_cache_is_used_on_the_second_epoch(corpus: Path) -> None:
    plain = EpisodeDataset(corpus, "train", image_size=(48, 72))
    ds = EpisodeDataset(corpus, "train", image_size=(48, 72), cache="memory")
    first = [ds[i] for i in range(len(ds))]
    assert (ds.cache.hits, ds.cache.misses) == (0, 10)
    second = [ds[i] for i in range(len(ds))]
    assert (ds.cache.hits, ds.cache.misses) == (10, 10)
    for a, b, c in zip(first, second, [plain[i] for i in range(10)], strict=True):
        _assert_items_equal(a, b)
        _assert_items_equal(a, c)


def test_folder_cache_is_shared_keyed_and_really_read(corpus: Path, tmp_path: Path) -> None:
    folder = tmp_path / "cache"
    ds = EpisodeDataset(corpus, "val", frames="stream", cache=folder)
    first = [ds[i] for i in range(len(ds))]
    assert len(ImageCache(folder)) == 2 * len(ds)  # images and stream times per episode
    assert not list(folder.rglob("*.tmp"))
    again = EpisodeDataset(corpus, "val", frames="stream", cache=folder)
    for i, item in enumerate(first):
        _assert_items_equal(item, again[i])
    assert (again.cache.hits, again.cache.misses) == (2 * len(ds), 0)
    # Other options are other entries.
    resized = EpisodeDataset(corpus, "val", image_size=(24, 36), cache=folder)
    resized[0]
    assert resized.cache.misses == 1
    # The entry really feeds the item: overwrite it and the item changes.
    entry = sorted(folder.rglob("*.npy"), key=lambda p: p.stat().st_mtime_ns)[-1]
    np.save(entry, np.zeros_like(np.load(entry)))
    fresh = EpisodeDataset(corpus, "val", image_size=(24, 36), cache=folder)
    assert not fresh[0]["images"].any()
    # A damaged entry is a miss and is rewritten.
    entry.write_bytes(b"not an array")
    repaired = EpisodeDataset(corpus, "val", image_size=(24, 36), cache=folder)
    _assert_items_equal(repaired[0], EpisodeDataset(corpus, "val", image_size=(24, 36))[0])
    assert repaired.cache.misses == 1


def test_a_file_replaced_in_place_is_not_served_stale_images(corpus: Path, tmp_path: Path) -> None:
    """The cache was keyed by the manifest's SHA-256: an episode replaced in place (manifest
    untouched) came back with the new trajectory and the old images."""
    root = tmp_path / "c"
    shutil.copytree(corpus, root)
    folder = tmp_path / "cache"
    a, b = root / "train" / "train_000001.mcap", root / "train" / "train_000002.mcap"
    other = dataclasses.replace(read_episode(b), episode_id="train_000001")
    for cache in ("memory", folder):
        ds = EpisodeDataset(root, "train", cache=cache)
        old = ds[1]
        saved = a.read_bytes()
        write_episode(a, other)  # same name and manifest, other bytes
        new = ds[1]
        want = EpisodeDataset(root, "train")[1]
        assert torch.equal(new["trajectory"], want["trajectory"])
        assert torch.equal(new["images"], want["images"])
        assert not torch.equal(new["images"], old["images"])
        a.write_bytes(saved)
        _assert_items_equal(ds[1], old)  # and back: the first entry is still good
        assert ds.cache.hits >= 1


@pytest.mark.parametrize("frames", ["static", "stream"])
def test_a_cache_entry_of_the_wrong_shape_is_rebuilt(
    corpus: Path, tmp_path: Path, frames: str
) -> None:
    folder = tmp_path / "cache"
    split = "val"  # the split with stream frames
    ds = EpisodeDataset(corpus, split, frames=frames, cache=folder)
    want = ds[0]
    entries = sorted(folder.rglob("*.npy"), key=lambda p: p.stat().st_size)
    images = entries[-1]  # the pixels (the stream times are the small entry)
    shape = np.load(images).shape
    bad = [
        np.zeros((1, 2, 3), np.uint8),
        np.zeros(np.load(images).shape[:-1] + (4,), np.uint8),
        np.zeros(np.load(images).shape, np.int64),
    ]
    for wrong in bad:
        np.save(images, wrong)
        again = EpisodeDataset(corpus, split, frames=frames, cache=folder)
        _assert_items_equal(again[0], want)
        rebuilt = np.load(images)  # the entry was written again, right
        assert rebuilt.shape == shape and rebuilt.dtype == np.uint8 and rebuilt.any()
    if frames == "stream":  # stream times that do not fit the frames
        np.save(entries[0], np.zeros(7, np.int64))
        _assert_items_equal(EpisodeDataset(corpus, split, frames=frames, cache=folder)[0], want)


# ----------------------------------------------------------------------------- collate


def test_collate_shapes_and_padding(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train", image_size=(48, 72))
    items = [ds[i] for i in (0, 1, 2, 4)]
    batch = collate_episodes(items)
    B = len(items)
    assert batch["images"].shape == (B, 4, 3, 48, 72) and batch["images"].dtype == torch.uint8
    assert batch["start_pose"].shape == (B, 3)
    assert batch["trajectory"].shape == (B, 80, 3)
    assert batch["arena"].shape == (B, 4) and batch["limits"].shape == (B, 3)
    assert batch["K"].shape == (B, 4, 3, 3) and batch["world_from_camera"].shape == (B, 4, 4, 4)
    assert batch["horizon"] == 80
    n_obs = [len(it["obstacles"]) for it in items]
    assert len(set(n_obs)) > 1  # the batch really needs padding
    O_max = max(n_obs)
    assert batch["obstacles"].shape == (B, O_max, 6, 2)
    assert batch["obstacle_mask"].sum(dim=1).tolist() == n_obs
    for b, it in enumerate(items):
        o, p = it["obstacles"].shape[:2]
        assert torch.equal(batch["obstacles"][b, :o, :p], it["obstacles"])
        assert torch.equal(batch["vertex_mask"][b, :o, :p], it["vertex_mask"])
        assert not batch["vertex_mask"][b, o:].any() and not batch["obstacles"][b, o:].any()
    lengths = [len(it["stl_tokens"]) for it in items]
    L = max(lengths)
    assert len(set(lengths)) > 1
    for key, dtype in [("stl_ids", torch.int64), ("stl_depth", torch.int64),
                       ("stl_arity", torch.int64), ("stl_mask", torch.bool)]:  # fmt: skip
        assert batch[key].shape == (B, L) and batch[key].dtype == dtype, key
    assert batch["stl_intervals"].shape == (B, L, 2)
    assert batch["stl_mask"].sum(dim=1).tolist() == lengths
    for b, it in enumerate(items):
        toks = it["stl_tokens"]
        n = len(toks)
        assert batch["stl_ids"][b, :n].tolist() == [stl.token_id(t) for t in toks]
        assert (batch["stl_ids"][b, n:] == 0).all() and (batch["stl_ids"][b, :n] > 0).all()
        want = torch.tensor([[t.a / 80, t.b / 80] for t in toks], dtype=torch.float32)
        assert torch.equal(batch["stl_intervals"][b, :n], want)
        assert batch["stl_depth"][b, :n].tolist() == [t.depth for t in toks]
        assert batch["stl_arity"][b, :n].tolist() == [t.arity for t in toks]
    for key in ("formula", "regions", "stl_tokens", "subset", "episode_id", "split"):
        assert batch[key] == [it[key] for it in items], key


def test_collate_refuses_mixed_sizes(corpus: Path) -> None:
    small = EpisodeDataset(corpus, "train", image_size=(24, 36))[0]
    big = EpisodeDataset(corpus, "train")[1]
    with pytest.raises(CollateError, match="image_size"):
        collate_episodes([small, big])
    with pytest.raises(CollateError, match="empty"):
        collate_episodes([])


# ----------------------------------------------------------------------------- download


def test_from_source_downloads_the_split(corpus: Path, tmp_path: Path) -> None:
    root = tmp_path / "downloaded"
    ds = EpisodeDataset.from_source(str(corpus), split="val", root=root, progress=False)
    assert sorted(p.name for p in (root / "val").iterdir()) == [
        "val_000000.mcap",
        "val_000001.mcap",
        "val_000002.mcap",
    ]
    assert not (root / "train").exists()
    ref = EpisodeDataset(corpus, "val")
    for i in range(len(ds)):
        _assert_items_equal(ds[i], ref[i])
    with pytest.raises(ValueError, match="unknown split"):
        EpisodeDataset.from_source(str(corpus), split="nope", root=root)


def test_download_imports_without_torch() -> None:
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import loaders, loaders.download\n"
        "assert callable(loaders.download.download)\n"
        "print('ok')"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "ok"


# ----------------------------------------------------------------------------- stats, transforms


def test_compute_normalization_matches_numpy(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train")
    eps = [read_episode(f.path, stream=False) for f in ds.files]
    stats = compute_normalization([ds, EpisodeDataset(corpus, "val")])
    assert sorted(stats) == ["train", "val"]
    norm = stats["train"]
    assert norm.episodes == 10
    starts = np.array([e.start_pose for e in eps])
    trajs = np.concatenate([e.trajectory[1:] for e in eps])
    assert norm.start_mean == pytest.approx(starts.mean(0), abs=1e-9)
    assert norm.start_std == pytest.approx(starts.std(0), abs=1e-9)
    assert norm.trajectory_mean == pytest.approx(trajs.mean(0), abs=1e-9)
    assert norm.trajectory_std == pytest.approx(trajs.std(0), abs=1e-9)
    sub = torch.utils.data.Subset(ds, [0, 1])
    assert compute_normalization(sub)["train"].start_mean == pytest.approx(starts[:2].mean(0))


def test_transforms(corpus: Path) -> None:
    norm = compute_normalization(EpisodeDataset(corpus, "train"))["train"]
    tf = NormalizePoses(norm)
    ds = EpisodeDataset(corpus, "train", transform=tf)
    plain = EpisodeDataset(corpus, "train")[0]
    item = ds[0]
    assert torch.equal(item["trajectory_raw"], plain["trajectory"])
    assert torch.allclose(tf.inverse(item["trajectory"]), plain["trajectory"], atol=1e-5)
    assert torch.allclose(tf.inverse(item["start_pose"], "start_pose"), plain["start_pose"])
    stacked = torch.stack([ds[i]["trajectory"] for i in range(len(ds))]).reshape(-1, 3)
    assert torch.allclose(stacked.mean(0), torch.zeros(3), atol=1e-4)
    assert torch.allclose(stacked.std(0, unbiased=False), torch.ones(3), atol=1e-4)
    f = ImagesToFloat(mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5))(dict(plain))
    assert f["images"].dtype == torch.float32
    want = (plain["images"].float() / 255 - 0.5) / 0.5
    assert torch.allclose(f["images"], want, atol=1e-6)
    with pytest.raises(ValueError, match="std"):
        ImagesToFloat(std=(1.0, 0.0, 1.0))


def test_batched_fetch_gives_the_single_items(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train")
    items = ds.__getitems__([4, 0, 7])
    for item, i in zip(items, (4, 0, 7), strict=True):
        _assert_items_equal(item, ds[i])
    batch = collate_episodes(items)
    assert torch.equal(batch["images"], torch.stack([ds[i]["images"] for i in (4, 0, 7)]))
    assert batch["episode_id"] == ["train_000004", "train_000000", "train_000007"]
    assert ds.__getitems__([]) == []


def test_batched_fetch_skips_like_single_items(corrupt_corpus: Path) -> None:
    ds = EpisodeDataset(corrupt_corpus, "train", on_error="skip")
    with pytest.warns(UserWarning, match="train_000002.mcap"):
        items = ds.__getitems__([1, 2, 3])
    assert [it["episode_id"] for it in items] == ["train_000001", "train_000003", "train_000003"]
    assert torch.equal(items[1]["images"], items[2]["images"])
    with pytest.raises(CorruptEpisodeError, match="train_000002.mcap"):
        EpisodeDataset(corrupt_corpus, "train").__getitems__([1, 2])


# ----------------------------------------------------------------------------- reading


def test_items_of_one_file_do_not_share_mutable_state(corpus: Path) -> None:
    ds = EpisodeDataset(corpus, "train")
    first = ds[3]
    first["trajectory"] += 1.0
    first["obstacles"].zero_()
    first["stl_tokens"].clear()
    first["regions"].append("x")
    again = ds[3]
    ep = read_episode(ds.files[3].path, stream=False)
    assert torch.equal(again["trajectory"], torch.tensor(ep.trajectory[1:], dtype=torch.float32))
    assert again["obstacles"].abs().sum() > 0
    assert again["stl_tokens"] == stl.structural_tokens(stl.parse(ep.formula))
    assert again["regions"] == ep.regions
    start, traj = ds.poses(3)
    want = traj.copy()
    traj += 1.0
    assert np.array_equal(ds.poses(3)[1], want)


def test_changed_file_is_read_again_and_crcs_are_checked_on_cached_reads(
    corpus: Path, tmp_path: Path, damage_images
) -> None:
    root = tmp_path / "copy"
    shutil.copytree(corpus, root)
    ds = EpisodeDataset(root, "train")
    assert ds[0]["episode_id"] == "train_000000"
    one = read_episode(root / "train" / "train_000001.mcap")
    write_episode(
        root / "train" / "train_000000.mcap", dataclasses.replace(one, episode_id="train_000000")
    )
    changed, want = ds[0], ds[1]
    assert torch.equal(changed["images"], want["images"])
    assert torch.equal(changed["trajectory"], want["trajectory"])
    # A copy under another name is not that episode: its metadata names another.
    shutil.copyfile(root / "train" / "train_000001.mcap", root / "train" / "train_000000.mcap")
    with pytest.raises(CorruptEpisodeError, match="names episode 'train_000001'"):
        ds[0]
    # Damage image bytes in place and keep size, inode and mtime: the parsed t = 0 messages
    # stay cached, the chunk CRC still catches the damage.
    path = root / "train" / "train_000002.mcap"
    ds[2]
    st = path.stat()
    damage_images(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_ino == st.st_ino and path.stat().st_mtime_ns == st.st_mtime_ns
    with pytest.raises(CorruptEpisodeError, match="train_000002.mcap.*CRC"):
        ds[2]


def test_parsed_messages_cache_is_bounded(corpus: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import loaders.dataset as dataset

    monkeypatch.setattr(dataset, "HEAD_CACHE_FILES", 3)
    ds = EpisodeDataset(corpus, "train")
    want = [ds[i] for i in range(len(ds))]
    # Files kept and files not kept give the same items, in any order, epoch after epoch.
    for i in (0, 9, 5, 2, 0, 9):
        _assert_items_equal(ds[i], want[i])


def test_static_frames_read_only_the_chunks_of_t0(corpus: Path, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    root = tmp_path / "copy"
    shutil.copytree(corpus, root)
    path = root / "val" / "val_000000.mcap"
    want = EpisodeDataset(root, "val")[0]
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    later = [c for c in summary.chunk_indexes if c.message_start_time > 0]
    assert later
    with open(path, "r+b") as fh:  # damage every chunk after t = 0 (stream frames, poses)
        for c in later:
            fh.seek(c.chunk_start_offset + c.chunk_length // 2)
            fh.write(bytes(32))
    _assert_items_equal(EpisodeDataset(root, "val")[0], want)
    with pytest.raises(CorruptEpisodeError, match="val_000000.mcap"):
        EpisodeDataset(root, "val", frames="stream")[0]


@pytest.mark.parametrize("frames", ["static", "stream"])
def test_a_padded_stream_frame_is_an_episode_error_and_skipped(
    corpus: Path, tmp_path: Path, frames: str
) -> None:
    """A stream image padded with 40 MiB of zeros (a file 1 KiB larger, every CRC right) once
    cost one item 1.6 GB: refused from the chunk index before its chunk is read."""
    root = tmp_path / "c"
    shutil.copytree(corpus, root)
    victim = root / "val" / "val_000001.mcap"
    fuzz_kit.write_padded(victim, read_episode(victim), {1: 40 << 20})
    with pytest.raises(CorruptEpisodeError, match=r"val_000001.mcap: .*at most \d+ bytes"):
        EpisodeDataset(root, "val", frames=frames)[1]
    ds = EpisodeDataset(root, "val", frames=frames, on_error="skip")
    with pytest.warns(UserWarning, match="val_000001.mcap"):
        assert ds[1]["episode_id"] == "val_000002"


def test_an_image_over_the_limit_in_its_message_is_refused() -> None:
    from schemas.episode import MAX_IMAGE_BYTES, MAX_IMAGE_MESSAGE_BYTES
    from schemas.episode_head import image_in

    too_long = memoryview(bytes(MAX_IMAGE_MESSAGE_BYTES + 1))
    with pytest.raises(ValueError, match="an image message of"):
        image_in(too_long, None, 0)  # type: ignore[arg-type]
    size = MAX_IMAGE_BYTES + 1  # field 2 (data), length-delimited
    varint = bytearray()
    while True:
        byte, size = size & 0x7F, size >> 7
        varint.append(byte | (0x80 if size else 0))
        if not size:
            break
    message = memoryview(b"\x12" + bytes(varint) + bytes(MAX_IMAGE_BYTES + 1))
    with pytest.raises(ValueError, match="an image of"):
        image_in(message, None, 0)  # type: ignore[arg-type]
