"""Predictions files: trajectories made by any planner, scored by ``smsp eval --predictions``
with exactly the criteria and tables of the built-in predictors.

A predictions file maps every evaluated episode to its predicted trajectory:

- ``.npz`` (``numpy.savez``): one array per episode, named by its ``episode_id``
  (``test_000012``), of shape ``(T + 1, 3)`` = ``(81, 3)``: the poses ``(x, y, yaw)`` at
  t = 0..T in the world frame, metres and radians, exactly like the episode's expert
  trajectory (``schemas.episode.Episode.trajectory``); pose 0 is the episode's start pose.
- ``.parquet``: one row per episode, columns ``episode_id`` (string) and ``poses`` (a list of
  T + 1 lists of 3 floats, the same poses).

Values are float64 or float32 (widened to float64) and finite. The file must hold one entry
for every episode evaluated (every episode of ``--split``, or the first ``--limit`` of each)
and none for an episode outside those splits; :class:`PredictionsError` names what is missing,
extra, duplicated or malformed. :func:`write_predictions` writes either format and
``smsp predict`` writes the predictions of any built-in predictor, so that the round trip
``smsp predict --predictor retrieval --out p.npz`` then ``smsp eval --predictions p.npz``
reproduces ``smsp eval --predictor retrieval`` figure for figure.
"""

from __future__ import annotations

import argparse
import io
import math
import os
import sys
import zipfile
import zlib
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

from models.predictors import (
    PREDICTORS,
    Predictor,
    PredictorError,
    make_predictor,
    split_episode_files,
)
from schemas.cli import add_corpus_argument, add_quiet_argument, add_split_argument
from schemas.episode import CorruptEpisodeError, Episode, read_episode, read_metadata
from schemas.manifest import write_atomic_with
from schemas.splits import EVAL_SPLITS, split_spec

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


class PredictionsError(PredictorError):
    """A predictions file that cannot be scored (unreadable, incomplete or malformed)."""


def _names(items: Iterable[str]) -> str:
    items = sorted(items)
    shown = ", ".join(items[:NAMED])
    return shown + (f", … ({len(items) - NAMED} more)" if len(items) > NAMED else "")


def _format_of(path: Path) -> str:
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
        raise PredictionsError(f"{path}: not a readable .npz file ({exc})") from None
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
        raise PredictionsError(f"{path}: not a readable .npz file ({exc})") from None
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
    kind = _format_of(file)
    if not file.is_file():
        raise PredictionsError(f"no predictions file at {file}")
    wanted = None if episodes is None else set(episodes)
    names, arrays, bad = (_read_npz if kind == ".npz" else _read_parquet)(file, wanted)
    duplicated = [n for n, k in Counter(names).items() if k > 1]
    bad += [p for n, a in arrays.items() if (p := _check_array(a, n))]
    problems = []
    if duplicated:
        problems.append(f"{len(duplicated)} duplicated: {_names(duplicated)}")
    if bad:
        problems.append(f"{len(bad)} malformed: {_names(bad)}")
    if problems:
        raise PredictionsError(f"{file}: {'; '.join(problems)}")
    return {n: np.asarray(a, dtype=np.float64) for n, a in arrays.items()}


def predictions_names(path: str | os.PathLike[str]) -> list[str]:
    """The episode ids a predictions file names, in file order, none of its arrays read."""
    file = Path(path)
    kind = _format_of(file)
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
    kind = _format_of(target)
    arrays = {k: np.asarray(predictions[k], dtype=np.float64) for k in sorted(predictions)}
    bad = [p for n, a in arrays.items() if (p := _check_array(a, n))]
    if bad:
        raise PredictionsError(f"cannot write {target}: {len(bad)} malformed: {_names(bad)}")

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


class PredictionsPredictor:
    """The trajectories of a predictions file, as a :class:`models.predictors.Predictor`.

    :func:`models.evaluate.evaluate` calls :meth:`check_coverage` with the episodes it is about
    to score before the first prediction, so an incomplete file fails at once.
    """

    def __init__(self, path: str | os.PathLike[str], name: str | None = None) -> None:
        self.checkpoint = str(path)  # where the trajectories came from
        self.name = name or Path(path).stem
        self.names = set(predictions_names(path))  # what the file holds, nothing decoded
        self.predictions: dict[str, FloatArray] = {}  # read by check_coverage: scored only

    def check_coverage(
        self, evaluated: Mapping[str, Sequence[Path]], in_splits: Iterable[str]
    ) -> None:
        """Refuse a file that lacks an evaluated episode, names an episode outside the
        evaluated splits or has a trajectory of another length than its episode's horizon.

        Args:
            evaluated: split → episode files to score.
            in_splits: ids of every episode of the evaluated splits (with ``--limit``, the
                episodes past it may be in the file; they are not scored).
        """
        wanted = {p.stem: p for paths in evaluated.values() for p in paths}
        missing = [i for i in wanted if i not in self.names]
        extra = [i for i in self.names if i not in set(in_splits)]
        # Only the scored episodes are decoded (and checked): an entry outside them,
        # whatever it declares, costs nothing.
        self.predictions = load_predictions(self.checkpoint, set(wanted) & self.names)
        wrong = []
        for episode_id, path in wanted.items():
            poses = self.predictions.get(episode_id)
            if poses is None:
                continue
            try:
                steps = int(read_metadata(path)["horizon"]) + 1
            except (CorruptEpisodeError, KeyError, ValueError) as exc:
                raise PredictionsError(str(exc)) from None
            if poses.shape[0] != steps:
                wrong.append(f"{episode_id} (shape {poses.shape}, expected ({steps}, 3))")
        problems = []
        if missing:
            problems.append(f"{len(missing)} missing: {_names(missing)}")
        if extra:
            problems.append(
                f"{len(extra)} not in the evaluated splits {', '.join(evaluated)}: {_names(extra)}"
            )
        if wrong:
            problems.append(f"{len(wrong)} malformed: {_names(wrong)}")
        if problems:
            raise PredictionsError(f"{self.checkpoint}: {'; '.join(problems)}")

    def predict(self, episodes: Sequence[Episode], paths: Sequence[Path]) -> FloatArray:
        """The file's poses of ``episodes``, ``[B, T+1, 3]``."""
        needed = {ep.episode_id for ep in episodes} - set(self.predictions)
        if needed:
            self.predictions.update(load_predictions(self.checkpoint, needed & self.names))
        try:
            return np.stack([self.predictions[ep.episode_id] for ep in episodes])
        except KeyError as exc:
            raise PredictionsError(f"{self.checkpoint}: no prediction for {exc}") from None


def episode_files(
    data_root: str | os.PathLike[str], splits: Sequence[str], limit: int | None = None
) -> dict[str, list[Path]]:
    """The episode files :func:`models.evaluate.evaluate` scores: per split, sorted by name,
    the first ``limit`` of each."""
    root = Path(data_root)
    if not root.is_dir():
        raise PredictionsError(f"corpus folder does not exist: {root}")
    files = {}
    for split in dict.fromkeys(splits):
        try:
            split_spec(split)
        except ValueError as exc:
            raise PredictionsError(str(exc)) from None
        files[split] = split_episode_files(root, split)[:limit]
        if not files[split]:
            raise PredictionsError(f"no episode files (*.mcap) in {root / split}")
    return files


def predict_to_file(
    predictor: Predictor,
    data_root: str | os.PathLike[str],
    out: str | os.PathLike[str],
    splits: Sequence[str] = EVAL_SPLITS,
    *,
    limit: int | None = None,
    batch_size: int = 8,
    progress: bool = False,
) -> Path:
    """Write ``predictor``'s trajectories for the episodes that :func:`models.evaluate.evaluate`
    would score (the same splits and ``limit``) as a predictions file at ``out``."""
    files = episode_files(data_root, splits, limit)
    bar = None
    if progress:
        bar = tqdm(total=sum(map(len, files.values())), desc="predict", unit="ep", file=sys.stderr)
    predictions: dict[str, FloatArray] = {}
    try:
        for paths in files.values():
            for start in range(0, len(paths), batch_size):
                chunk = paths[start : start + batch_size]
                episodes = [read_episode(p, stream=False) for p in chunk]
                # Episodes of one call share a horizon, as the evaluator's batches do.
                i = 0
                while i < len(episodes):
                    j = i + 1
                    while j < len(episodes) and episodes[j].horizon == episodes[i].horizon:
                        j += 1
                    preds = np.asarray(predictor.predict(episodes[i:j], chunk[i:j]), np.float64)
                    for ep, poses in zip(episodes[i:j], preds, strict=True):
                        predictions[ep.episode_id] = poses
                    i = j
                if bar is not None:
                    bar.update(len(chunk))
    finally:
        if bar is not None:
            bar.close()
    return write_predictions(out, predictions)


# -- command line ------------------------------------------------------------------------------


def add_predict_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``smsp predict``."""
    p = subparsers.add_parser(
        "predict", help="write a predictor's trajectories as a predictions file for smsp eval"
    )
    add_corpus_argument(
        p, dest="data", aliases=("--data",), help="corpus folder (CORPUS/<split>/*.mcap)"
    )
    p.add_argument("--out", required=True, help="predictions file to write (.npz or .parquet)")
    p.add_argument(
        "--predictor",
        choices=PREDICTORS,
        default="model",
        help="a checkpoint, the expert, standing still, or retrieval (CORPUS/train)",
    )
    p.add_argument("--checkpoint", default=None, help="checkpoint of the model predictor")
    add_split_argument(
        p,
        default=",".join(EVAL_SPLITS),
        corpus="data",
        help="splits to predict: a comma list, repeatable, or all (the corpus's)",
    )
    p.add_argument(
        "--limit", type=int, default=None, help="first N episodes of each split (default: all)"
    )
    p.add_argument("--device", default="cpu", help="model predictor device: cpu, cuda, cuda:N")
    p.add_argument("--batch-size", type=int, default=8, help="episodes per prediction batch")
    add_quiet_argument(p)
    p.set_defaults(run=run_predict)
    return p


def run_predict(args: argparse.Namespace) -> int:
    """Write a predictor's trajectories as a predictions file for ``smsp eval``."""
    out = Path(args.out)
    _format_of(out)
    if args.limit is not None and args.limit < 1:
        raise PredictionsError(f"--limit must be a positive integer, got {args.limit}")
    if args.batch_size < 1:
        raise PredictionsError(f"--batch-size must be a positive integer, got {args.batch_size}")
    predictor = make_predictor(args.predictor, args.checkpoint, args.device, data_root=args.data)
    splits = args.splits
    path = predict_to_file(
        predictor,
        args.data,
        out,
        splits,
        limit=args.limit,
        batch_size=args.batch_size,
        progress=not args.quiet,
    )
    count = len(load_predictions(path))
    print(f"wrote {count} {predictor.name} trajectories of {', '.join(splits)} to {path}")
    return 0
