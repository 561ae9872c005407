"""Format-2 files read exactly as before.

``tests/data/format2`` is a corpus built by generator 0.2.0 (format 2, before the viewers'
point clouds): ``datagen build --split S --episodes N --views 4 --height 32 --width 48
--frame-stride 80 --episodes-per-layout 2 --seed 5`` for train (2), val (1) and test (1). The
digests below are of what the 0.2.0 reader returned for its files.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schemas.episode import (
    FORMAT_VERSION,
    VIEWER_TOPICS,
    read_episode,
    read_metadata,
    read_summary,
    write_episode,
)
from schemas.manifest import MANIFEST_FORMAT_VERSION, load_manifest

FORMAT2 = Path(__file__).resolve().parents[1] / "data" / "format2"
#: (with the stream, without) digests of read_episode under generator 0.2.0.
READ_BY_0_2_0 = {
    "test/test_000000.mcap": ("2aa83c859ca9eae6", "d6f93fa11f5c7014"),
    "train/train_000000.mcap": ("b4aa82031a26e992", "1dbe4c25368e1fce"),
    "train/train_000001.mcap": ("0fa7e277276bca23", "cb15b127738b082a"),
    "val/val_000000.mcap": ("4e82d5bf1d17484e", "b5dc06517b9f698a"),
}


def _canonical(obj: Any, out: list[bytes]) -> None:
    if isinstance(obj, np.ndarray):
        out.append(f"nd{obj.dtype.str}{obj.shape}".encode())
        out.append(np.ascontiguousarray(obj).tobytes())
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out.append(type(obj).__name__.encode())
        for f in dataclasses.fields(obj):
            out.append(f.name.encode())
            _canonical(getattr(obj, f.name), out)
    elif isinstance(obj, dict):
        for key in sorted(obj):
            out.append(repr(key).encode())
            _canonical(obj[key], out)
    elif isinstance(obj, (list, tuple)):
        out.append(f"seq{len(obj)}".encode())
        for item in obj:
            _canonical(item, out)
    else:
        out.append(repr(obj).encode())


def digest(obj: Any) -> str:
    """A short digest of every field of ``obj``, arrays by their bytes."""
    parts: list[bytes] = []
    _canonical(obj, parts)
    return hashlib.sha256(b"\0".join(parts)).hexdigest()[:16]


@pytest.mark.parametrize("rel", sorted(READ_BY_0_2_0))
def test_format2_episodes_read_as_generator_0_2_0_read_them(rel: str) -> None:
    path = FORMAT2 / rel
    assert read_metadata(path)["format_version"] == "2"
    with open(path, "rb") as f:
        summary = read_summary(f)
    assert not set(VIEWER_TOPICS) & set(summary.channels)
    with_stream, without = READ_BY_0_2_0[rel]
    assert digest(read_episode(path)) == with_stream
    assert digest(read_episode(path, stream=False)) == without


def test_format2_manifest_loads() -> None:
    manifest = load_manifest(FORMAT2)
    assert manifest.format_version == 2 < MANIFEST_FORMAT_VERSION
    assert manifest.generator_version == "0.2.0"
    assert sorted(e.path for e in manifest.files) == sorted(READ_BY_0_2_0)
    assert manifest.splits["train"]["all"] == 2


def test_a_format2_episode_rewritten_is_current_format_same_content(tmp_path: Path) -> None:
    old = read_episode(FORMAT2 / "train/train_000000.mcap")
    path = tmp_path / "train_000000.mcap"
    write_episode(path, old)
    assert read_metadata(path)["format_version"] == str(FORMAT_VERSION) == "4"
    with open(path, "rb") as f:
        assert set(VIEWER_TOPICS) <= set(read_summary(f).channels)
    assert read_episode(path) == old
