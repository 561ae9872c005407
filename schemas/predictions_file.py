"""Predictions files: trajectories made by any planner, in a format the evaluator and the
renderer read.

A predictions file maps every episode to its predicted trajectory:

- ``.npz`` (``numpy.savez``): one array per episode, named by its ``episode_id``
  (``test_000012``), of shape ``(T + 1, 3)`` = ``(81, 3)``: the poses ``(x, y, yaw)`` at
  t = 0..T in the world frame, metres and radians, exactly like the episode's expert
  trajectory (``schemas.episode.Episode.trajectory``); pose 0 is the episode's start pose.
- ``.parquet``: one row per episode, columns ``episode_id`` (string) and ``poses`` (a list of
  T + 1 lists of 3 floats, the same poses).

Values are float64 or float32 (widened to float64) and finite. :func:`load_predictions` checks
every entry from what the file declares before decoding it (see ``docs/format.md``) and
:func:`write_predictions` writes either format, the same predictions as the same bytes.
``smsp eval --predictions`` (:mod:`models.predict`) and ``datagen render
--predictions`` read through here. Parquet needs pyarrow (the ``[export]`` extra).
"""

from __future__ import annotations

import io
import math
import os
import zipfile
import zlib
from collections import Counter
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from schemas.errors import WarehouseSTLError
from schemas.manifest import write_atomic_with

__all__ = [
    "FORMATS",
    "MAX_MEMBERS",
    "MAX_MEMBER_BYTES",
    "MAX_POSES",
    "NAMED",
    "POSE_SIZE",
    "PredictionsError",
    "load_predictions",
    "name_some",
    "predictions_format",
    "predictions_names",
    "write_predictions",
]

FloatArray = NDArray[np.float64]
#: File name suffixes of the two formats.
FORMATS: tuple[str, ...] = (".npz", ".parquet")
#: Pose components per step.
POSE_SIZE = 3
#: Most poses (T + 1) of one predicted trajectory.
MAX_POSES = 100_000
#: Most bytes one ``.npy`` member may declare: :data:`MAX_POSES` float64 poses and a header.
MAX_MEMBER_BYTES = MAX_POSES * POSE_SIZE * 8 + 4096
#: Most members (episodes) of one ``.npz`` predictions file.
MAX_MEMBERS = 1_000_000
#: Names listed per kind of problem in an error.
NAMED = 4
_DTYPES = (np.float32, np.float64)
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed member times: the same predictions, the same bytes


class PredictionsError(WarehouseSTLError, ValueError):
    """A predictions file that cannot be scored (unreadable, incomplete or malformed)."""


def name_some(items: Iterable[str]) -> str:
    """Up to :data:`NAMED` of ``items``, sorted, and how many more there are."""
    items = sorted(items)
    shown = ", ".join(items[:NAMED])
    return shown + (f", … ({len(items) - NAMED} more)" if len(items) > NAMED else "")


def predictions_format(path: Path) -> str:
    """The format of ``path`` by its suffix, ``.npz`` or ``.parquet``; any other refused."""
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise PredictionsError(
            f"{path}: predictions must be a {' or '.join(FORMATS)} file, got {suffix or 'none'}"
        )
    return suffix


def _check_array(value: Any, what: str) -> str:
    """What is wrong with one prediction ("" when nothing is): dtype, shape, values."""
    if not isinstance(value, np.ndarray) or value.dtype.type not in _DTYPES:
        dtype = getattr(value, "dtype", type(value).__name__)
        return f"{what} (dtype {dtype}, expected float32 or float64)"
    if value.ndim != 2 or value.shape[1] != POSE_SIZE or value.shape[0] < 2:
        return f"{what} (shape {value.shape}, expected (T+1, 3))"
    if not np.all(np.isfinite(value)):
        return f"{what} (non-finite values)"
    return ""


def _npz_members(path: Path) -> list[zipfile.ZipInfo]:
    """The members of an ``.npz``, each checked from the archive's directory before any is
    read: at most :data:`MAX_MEMBERS`, neither encrypted nor compressed other than stored or
    deflated, and named in readable text."""
    try:
        with zipfile.ZipFile(path) as archive:
            infos = archive.infolist()
    except (zipfile.BadZipFile, OSError, UnicodeDecodeError, ValueError) as exc:
        raise PredictionsError(f"{path}: not a readable .npz predictions file ({exc})") from None
    if len(infos) > MAX_MEMBERS:
        raise PredictionsError(
            f"{path}: {len(infos)} members, more than the {MAX_MEMBERS} a predictions file may hold"
        )
    for info in infos:
        if info.flag_bits & 0x1:
            raise PredictionsError(f"{path}: member {info.filename!r} is encrypted")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise PredictionsError(
                f"{path}: member {info.filename!r} uses compression method "
                f"{info.compress_type} (numpy.savez writes stored or deflated members)"
            )
    return infos


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> np.ndarray:
    """One ``.npy`` member, its declared size and header shape checked before its data are
    read (a few KB of zeros may declare gigabytes)."""
    if info.file_size > MAX_MEMBER_BYTES:
        raise ValueError(
            f"declares {info.file_size} bytes, more than the {MAX_MEMBER_BYTES} of "
            f"{MAX_POSES} poses"
        )
    with archive.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        read_header = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, _, dtype = read_header(fh)
    if (
        len(shape) != 2
        or shape[0] > MAX_POSES
        or math.prod(shape) * dtype.itemsize > (MAX_MEMBER_BYTES)
    ):
        raise ValueError(f"shape {shape}, more than {MAX_POSES} poses of {POSE_SIZE}")
    with archive.open(info) as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


def _read_npz(
    path: Path, wanted: set[str] | None = None
) -> tuple[list[str], dict[str, Any], list[str]]:
    """Names in file order, arrays by name (those of ``wanted`` only, when given), and the
    unreadable entries."""
    infos = _npz_members(path)
    names = [i.filename.removesuffix(".npy") for i in infos]
    arrays: dict[str, Any] = {}
    bad: list[str] = []
    try:
        with zipfile.ZipFile(path) as archive:
            for info, name in zip(infos, names, strict=True):
                if name in arrays or (wanted is not None and name not in wanted):
                    continue
                try:
                    arrays[name] = _read_member(archive, info)
                except (
                    ValueError,
                    OSError,
                    EOFError,
                    KeyError,
                    RuntimeError,
                    NotImplementedError,
                    zipfile.BadZipFile,
                    zlib.error,
                ) as exc:
                    text = str(exc).splitlines()[0][:80] if str(exc) else type(exc).__name__
                    bad.append(f"{name} ({text})")
    except (zipfile.BadZipFile, OSError, UnicodeDecodeError) as exc:
        raise PredictionsError(f"{path}: not a readable .npz predictions file ({exc})") from None
    return names, arrays, bad


def _read_parquet(
    path: Path, wanted: set[str] | None = None
) -> tuple[list[str], dict[str, Any], list[str]]:
    try:
        import pyarrow.compute as pc  # pyarrow is the [export] extra
        import pyarrow.parquet as pq
    except ImportError:
        raise PredictionsError(
            "reading .parquet predictions needs pyarrow: pip install 'warehouse-stl[export]'"
        ) from None
    try:
        reader = pq.ParquetFile(path)
        columns = set(reader.schema_arrow.names)
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        raise PredictionsError(f"{path}: not a readable Parquet file ({exc})") from None
    missing = {"episode_id", "poses"} - columns
    if missing:
        raise PredictionsError(
            f"{path}: needs the columns episode_id and poses (missing {', '.join(sorted(missing))})"
        )
    meta = reader.metadata
    for g in range(meta.num_row_groups):
        group = meta.row_group(g)
        size = sum(
            group.column(c).total_uncompressed_size
            for c in range(group.num_columns)
            if group.column(c).path_in_schema.split(".")[0] == "poses"
        )
        if size > max(group.num_rows, 1) * MAX_MEMBER_BYTES:
            raise PredictionsError(
                f"{path}: row group {g} declares {size} bytes of poses for {group.num_rows} "
                f"row(s), more than {MAX_POSES} poses a row"
            )
    ids: list[str] = []
    arrays: dict[str, Any] = {}
    bad: list[str] = []
    try:
        for g in range(meta.num_row_groups):
            names = reader.read_row_group(g, columns=["episode_id"]).column("episode_id")
            group_ids = names.to_pylist()
            if not all(isinstance(i, str) for i in group_ids):
                raise PredictionsError(f"{path}: episode_id must be a string column without nulls")
            ids += group_ids
            keep = [
                i
                for i, name in enumerate(group_ids)
                if name not in arrays and (wanted is None or name in wanted)
            ]
            if not keep:
                continue
            poses = reader.read_row_group(g, columns=["poses"]).column("poses").take(keep)
            lengths = pc.list_value_length(poses).to_pylist()
            for i, n, value in zip(keep, lengths, poses, strict=True):
                episode_id = group_ids[i]
                if episode_id in arrays:
                    continue
                if n is not None and n > MAX_POSES:
                    bad.append(f"{episode_id} ({n} poses, more than {MAX_POSES})")
                    continue
                try:
                    arrays[episode_id] = np.array(value.as_py(), dtype=np.float64)
                except (TypeError, ValueError):
                    bad.append(f"{episode_id} (poses are not a (T+1, 3) list of numbers)")
    except UnicodeDecodeError:
        raise PredictionsError(f"{path}: episode_id holds text that is not UTF-8") from None
    except (OSError, ValueError, TypeError) as exc:
        raise PredictionsError(f"{path}: not a readable Parquet file ({exc})") from None
    return ids, arrays, bad


def load_predictions(
    path: str | os.PathLike[str], episodes: Iterable[str] | None = None
) -> dict[str, FloatArray]:
    """Read and check a predictions file: ``episode_id`` → poses ``[T+1, 3]`` (float64).

    Args:
        path: the ``.npz`` or ``.parquet`` file.
        episodes: read only these episodes' trajectories (the others are listed by name, for
            :meth:`PredictionsPredictor.check_coverage`, never decoded); all when None.

    Every entry is checked from what the file declares before it is decoded: at most
    :data:`MAX_MEMBERS` members, :data:`MAX_POSES` poses per trajectory (see
    ``docs/format.md``).

    Raises:
        PredictionsError: the file is unreadable, or names an episode twice, or holds an
            entry of another dtype or shape or with non-finite values (up to :data:`NAMED` of
            each named).
    """
    file = Path(path)
    kind = predictions_format(file)
    if not file.is_file():
        raise PredictionsError(f"no predictions file at {file}")
    wanted = None if episodes is None else set(episodes)
    names, arrays, bad = (_read_npz if kind == ".npz" else _read_parquet)(file, wanted)
    duplicated = [n for n, k in Counter(names).items() if k > 1]
    bad += [p for n, a in arrays.items() if (p := _check_array(a, n))]
    problems = []
    if duplicated:
        problems.append(f"{len(duplicated)} duplicated: {name_some(duplicated)}")
    if bad:
        problems.append(f"{len(bad)} malformed: {name_some(bad)}")
    if problems:
        raise PredictionsError(f"{file}: {'; '.join(problems)}")
    return {n: np.asarray(a, dtype=np.float64) for n, a in arrays.items()}


def predictions_names(path: str | os.PathLike[str]) -> list[str]:
    """The episode ids a predictions file names, in file order, none of its arrays read."""
    file = Path(path)
    kind = predictions_format(file)
    if not file.is_file():
        raise PredictionsError(f"no predictions file at {file}")
    if kind == ".npz":
        return [i.filename.removesuffix(".npy") for i in _npz_members(file)]
    names, _, _ = _read_parquet(file, set())
    return names


def _atomic(target: Path, write: Any) -> None:
    """Write ``target`` through a hidden temporary file in its folder, then rename it."""
    write_atomic_with(target, write)


def write_predictions(path: str | os.PathLike[str], predictions: Mapping[str, ArrayLike]) -> Path:
    """Write ``episode_id`` → poses ``[T+1, 3]`` as a predictions file (``.npz`` or
    ``.parquet``, by the suffix of ``path``), sorted by episode id, as float64.

    The same predictions give the same bytes. Returns the path written.
    """
    target = Path(path)
    kind = predictions_format(target)
    arrays = {k: np.asarray(predictions[k], dtype=np.float64) for k in sorted(predictions)}
    bad = [p for n, a in arrays.items() if (p := _check_array(a, n))]
    if bad:
        raise PredictionsError(f"cannot write {target}: {len(bad)} malformed: {name_some(bad)}")

    def write_npz(tmp: str) -> None:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as archive:
            for name, array in arrays.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.ascontiguousarray(array), allow_pickle=False)
                archive.writestr(zipfile.ZipInfo(f"{name}.npy", _ZIP_TIME), buf.getvalue())

    def write_parquet(tmp: str) -> None:
        try:
            import pyarrow as pa  # pyarrow is the [export] extra
            import pyarrow.parquet as pq
        except ImportError:
            raise PredictionsError(
                "writing .parquet predictions needs pyarrow: pip install 'warehouse-stl[export]'"
            ) from None
        poses = pa.list_(pa.list_(pa.float64(), POSE_SIZE))
        table = pa.table(
            {
                "episode_id": pa.array(list(arrays), pa.string()),
                "poses": pa.array([a.tolist() for a in arrays.values()], poses),
            }
        )
        pq.write_table(table, tmp, compression="zstd")

    _atomic(target, write_npz if kind == ".npz" else write_parquet)
    return target
