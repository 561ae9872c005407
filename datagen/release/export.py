"""``datagen export``: the corpus as Parquet shards for Hugging Face ``datasets``, the Hub's
dataset viewer and any Parquet reader, with its Croissant description.

One row per episode: its metadata, task, start pose, expert trajectory, certificate figures,
arena, zones, obstacles, cameras and the t = 0 camera views, one image column per camera in
the ``datasets.Image`` layout (a struct of ``bytes`` and ``path``; the bytes are the episode's
JPEG or PNG files as stored, never re-encoded). The stream frames with the robot stay in the
MCAP files. Rows are in episode order; shards are named ``<split>-NNNNN-of-MMMMM.parquet``
(the Hub's convention) and hold :data:`DEFAULT_SHARD_ROWS` rows unless told otherwise.

The same corpus gives the same bytes: fixed row order and row groups, fixed compression, no
timestamps; the features schema of ``datasets`` is embedded under the ``huggingface`` key of
the Parquet metadata, so ``datasets.load_dataset("parquet", ...)`` decodes the views as images.
Each shard also records, under :data:`SOURCE_KEY`, the digest of the episodes of its split it
was made from, which ``datagen verify`` compares with the manifest.

When the output folder is inside the corpus, the shards are listed in ``manifest.json`` as
files of their split (so a download of a split brings them) and ``croissant.json``
(:mod:`datagen.release.croissant`) as a file of no split.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from datagen.release.croissant import CROISSANT_NAME, update_croissant, write_croissant
from datagen.release.parquet_columns import (
    COLUMNS,
    Column,
    columns_for,
    parse_shard_name,
    shard_entries,
    shard_name,
)
from schemas.certify import Certificate
from schemas.cli import add_corpus_argument, add_quiet_argument, add_split_argument
from schemas.episode import Episode, read_episode
from schemas.episode_names import is_episode_path
from schemas.errors import WarehouseSTLError
from schemas.geometry import Shape
from schemas.json_limits import JsonDepthError, loads_bounded
from schemas.locks import folder_lock
from schemas.manifest import (
    FileEntry,
    Manifest,
    load_manifest,
    save_manifest,
    sha256_file,
    write_atomic_with,
)
from schemas.splits import SPLIT_NAMES

#: Export formats ``datagen export --format`` knows.
EXPORT_FORMATS: tuple[str, ...] = ("parquet",)
#: Default output folder, relative to the corpus root.
DATA_DIR = "data"
#: Rows (episodes) per shard unless told otherwise.
DEFAULT_SHARD_ROWS = 1000
#: Rows per Parquet row group: small groups let the Hub's viewer page through image rows.
ROW_GROUP_ROWS = 100
#: Compression of every column (the views are JPEG or PNG already; zstd packs the rest).
COMPRESSION = "zstd"
COMPRESSION_LEVEL = 3
#: Key of the Parquet metadata that records what a shard was exported from.
SOURCE_KEY = "warehouse_stl"
_EXTENSIONS = {"jpeg": "jpg", "png": "png"}


class ExportError(WarehouseSTLError, ValueError):
    """The corpus cannot be exported as asked (unknown split, mixed cameras, bad options)."""


# -- the columns ---------------------------------------------------------------------------------


def arrow_type(col: Column) -> Any:
    """The Arrow type of ``col`` (as ``datasets`` lays out the same feature)."""
    import pyarrow as pa  # pyarrow is the [export] extra

    scalar = {
        "text": pa.string(),
        "int": pa.int64(),
        "float": pa.float64(),
        "bool": pa.bool_(),
        "image": pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
    }
    if col.kind == "struct":
        typ = pa.struct([(m.name, arrow_type(m)) for m in col.members])
    else:
        typ = scalar[col.kind]
    for size in reversed(col.shape):
        typ = pa.list_(typ, size) if size > 0 else pa.list_(typ)
    return typ


def hf_feature(col: Column) -> dict[str, Any]:
    """The ``datasets`` feature of ``col``, in the JSON form of ``Features.to_dict()``."""
    dtypes = {"text": "string", "int": "int64", "float": "float64", "bool": "bool"}
    feature: dict[str, Any]
    if col.kind == "image":
        feature = {"_type": "Image"}
    elif col.kind == "struct":
        feature = {m.name: hf_feature(m) for m in col.members}
    else:
        feature = {"dtype": dtypes[col.kind], "_type": "Value"}
    for size in reversed(col.shape):
        inner: dict[str, Any] = {"feature": feature}
        if size > 0:
            inner["length"] = size
        feature = {**inner, "_type": "List"}
    return feature


def arrow_schema(cameras: Sequence[str]) -> Any:
    """The Arrow schema of an export, with the ``datasets`` features under ``huggingface``."""
    import pyarrow as pa  # pyarrow is the [export] extra

    cols = columns_for(cameras)
    features = {c.name: hf_feature(c) for c in cols}
    meta = {b"huggingface": json.dumps({"info": {"features": features}}).encode()}
    return pa.schema([(c.name, arrow_type(c)) for c in cols], metadata=meta)


# -- rows ----------------------------------------------------------------------------------------


def _floats(values: Iterable[Any]) -> list[Any]:
    return [_floats(v) if isinstance(v, (list, tuple)) else float(v) for v in values]


#: Fields of :class:`~schemas.episode_model.Episode` and of its certificate: a column named
#: after one (and not made in :func:`episode_row` from it) holds that field as it is.
EPISODE_FIELDS: frozenset[str] = frozenset(f.name for f in dataclasses.fields(Episode))
CERTIFICATE_FIELDS: frozenset[str] = frozenset(f.name for f in dataclasses.fields(Certificate))


def episode_row(ep: Episode) -> dict[str, Any]:
    """The export row of an episode (Python values of the Arrow layout).

    A column named after a field of the episode (its metadata and task figures) or of its
    certificate holds that field; the others are made here from the episode's arrays, arena,
    zones, obstacles, cameras and images.
    """
    made: dict[str, Any] = {
        "start_pose": _floats(ep.start_pose),
        "trajectory": ep.trajectory.tolist(),
        "speed": ep.v.tolist(),
        "turn_rate": ep.w.tolist(),
        "arena": {
            "x_min": ep.arena.x_min,
            "x_max": ep.arena.x_max,
            "y_min": ep.arena.y_min,
            "y_max": ep.arena.y_max,
        },
        "zones": [
            {
                "name": r.name,
                "shape": Shape(r.shape).name.lower(),
                "center": _floats(r.center),
                "radius": r.radius,
                "size": _floats(r.size),
                "vertices": _floats(r.vertices),
                "color": _floats(r.color),
            }
            for r in ep.regions
        ],
        "obstacles": [
            {"kind": o.kind, "vertices": _floats(o.vertices), "height": o.height}
            for o in ep.obstacles
        ],
        "cameras": [
            {
                "name": c.name,
                "width": c.width,
                "height": c.height,
                "K": c.K.tolist(),
                "world_from_camera": c.world_from_camera.tolist(),
            }
            for c in ep.cameras
        ],
    }
    row: dict[str, Any] = {}
    for col in COLUMNS:
        if col.name in made:
            row[col.name] = made[col.name]
        elif col.name in EPISODE_FIELDS:
            row[col.name] = getattr(ep, col.name)
        elif col.name in CERTIFICATE_FIELDS:
            row[col.name] = getattr(ep.certificate, col.name)
        else:  # pragma: no cover - a column nothing fills (tests/datagen checks them all)
            raise KeyError(f"no value for export column {col.name!r}")
    for name, image in ep.images.items():
        path = f"{ep.episode_id}_{name}.{_EXTENSIONS[image.format]}"
        row[f"image_{name}"] = {"bytes": image.data, "path": path}
    return row


# -- shards --------------------------------------------------------------------------------------


def episodes_digest(entries: Iterable[FileEntry]) -> str:
    """SHA-256 over the paths and digests of episode entries: what a split's shards hold."""
    lines = sorted(f"{e.path} {e.sha256}\n" for e in entries)
    return hashlib.sha256("".join(lines).encode()).hexdigest()


def is_episode(entry: FileEntry) -> bool:
    """Whether a manifest entry is an episode file: an episode name of its split."""
    return (
        bool(entry.split)
        and is_episode_path(entry.path)
        and entry.path.startswith(f"{entry.split}/")
    )


@dataclass(frozen=True)
class Shard:
    """One written shard."""

    split: str
    path: Path  # where it is
    rows: int
    bytes: int
    sha256: str


@dataclass
class ExportReport:
    """What :func:`export_parquet` wrote."""

    root: Path
    out: Path
    shards: list[Shard] = field(default_factory=list)
    removed: list[Path] = field(default_factory=list)  # shards of an earlier export replaced
    croissant: Path | None = None
    manifest: Path | None = None  # the manifest updated (None when out is outside the corpus)

    @property
    def rows(self) -> int:
        return sum(s.rows for s in self.shards)

    def format(self) -> str:
        """One line: what was written where."""
        splits = sorted({s.split for s in self.shards}, key=SPLIT_NAMES.index)
        size = sum(s.bytes for s in self.shards) / (1 << 20)
        text = (
            f"exported {self.rows} episode(s) of {', '.join(splits)} to {len(self.shards)} "
            f"shard(s) in {self.out} ({size:.1f} MiB)"
        )
        if self.croissant is not None:
            text += f"; Croissant {self.croissant}"
        if self.manifest is not None:
            text += f"; listed in {self.manifest}"
        return text


def _write_parquet(target: Path, table: Any) -> None:
    """Write ``table`` to ``target`` through a hidden temporary file, synced, then renamed."""
    import pyarrow.parquet as pq  # pyarrow is the [export] extra

    write_atomic_with(
        target,
        lambda tmp: pq.write_table(
            table,
            tmp,
            row_group_size=ROW_GROUP_ROWS,
            compression=COMPRESSION,
            compression_level=COMPRESSION_LEVEL,
            use_dictionary=True,
            write_statistics=True,
            store_schema=True,
            write_page_index=False,
            write_page_checksum=True,  # CRC-32 of every page: a flipped bit is an error on read
        ),
    )


def _table(rows: list[dict[str, Any]], schema: Any, source: dict[str, Any]) -> Any:
    import pyarrow as pa  # pyarrow is the [export] extra

    arrays = [pa.array([r[f.name] for r in rows], type=f.type) for f in schema]
    meta = {**schema.metadata, SOURCE_KEY.encode(): json.dumps(source, sort_keys=True).encode()}
    return pa.Table.from_arrays(arrays, schema=schema.with_metadata(meta))


def _cameras_of(ep: Episode) -> list[str]:
    """The cameras with an image column: none for a geometry-only episode."""
    return [c.name for c in ep.cameras if c.name in ep.images]


def _split_episodes(manifest: Manifest, splits: Sequence[str] | None) -> dict[str, list[FileEntry]]:
    have = {s: [e for e in manifest.files if is_episode(e) and e.split == s] for s in SPLIT_NAMES}
    have = {s: sorted(v, key=lambda e: e.path) for s, v in have.items() if v}
    if splits is None:
        return have
    unknown = [s for s in splits if s not in SPLIT_NAMES]
    if unknown:
        raise ExportError(
            f"unknown split(s) {', '.join(unknown)} (expected some of {', '.join(SPLIT_NAMES)})"
        )
    missing = [s for s in splits if s not in have]
    if missing:
        raise ExportError(
            f"split(s) {', '.join(missing)} have no episodes in the manifest "
            f"(it has {', '.join(have) or 'none'})"
        )
    return {s: have[s] for s in SPLIT_NAMES if s in splits}


def _relative_inside(root: Path, out: Path) -> str | None:
    """``out`` relative to ``root`` as a POSIX path when it lies inside it, else None."""
    try:
        rel = out.resolve().relative_to(root.resolve())
    except ValueError:
        return None
    if not rel.parts:
        raise ExportError(f"--out {out} is the corpus root; choose a folder inside it, e.g. data")
    return rel.as_posix()


def export_parquet(
    root: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    *,
    splits: Sequence[str] | None = None,
    shard_rows: int = DEFAULT_SHARD_ROWS,
    progress: bool = False,
    croissant: bool = True,
) -> ExportReport:
    """Export the episodes of ``splits`` (default: every split in the manifest) as Parquet.

    Args:
        root: the corpus folder (its ``manifest.json`` lists the episodes).
        out: the folder of the shards (default ``<root>/data``). Inside the corpus, the shards
            are listed in the manifest as files of their split and replace those of an earlier
            export of the same splits.
        splits: the splits to export, in any order (written in table order).
        shard_rows: rows (episodes) per shard.
        progress: show a progress bar.
        croissant: also write ``croissant.json`` (into the corpus root when ``out`` is inside
            it, else into ``out``), describing every shard listed or written.

    Returns:
        What was written, removed and updated.
    """
    root = Path(root)
    if isinstance(shard_rows, bool) or not isinstance(shard_rows, int) or shard_rows < 1:
        raise ExportError(f"shard size must be a positive number of rows, got {shard_rows!r}")
    _split_episodes(load_manifest(root), splits)  # reported before any folder is made
    out_dir = Path(out) if out is not None else root / DATA_DIR
    rel = _relative_inside(root, out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"--out {out_dir} is a file, not a folder")
    with contextlib.ExitStack() as locks:
        # The manifest is read, changed and written back under the corpus lock: a second
        # export (or a build) cannot lose this one's shards, nor this one theirs.
        locks.enter_context(folder_lock(root, "datagen export"))
        if rel is None:
            locks.enter_context(folder_lock(out_dir, "datagen export"))
        return _export_locked(root, out_dir, rel, splits, shard_rows, progress, croissant)


def _export_locked(
    root: Path,
    out_dir: Path,
    rel: str | None,
    splits: Sequence[str] | None,
    shard_rows: int,
    progress: bool,
    croissant: bool,
) -> ExportReport:
    manifest = load_manifest(root)
    chosen = _split_episodes(manifest, splits)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = ExportReport(root=root, out=out_dir)
    bar = _progress(sum(map(len, chosen.values())), progress)
    try:
        for split, entries in chosen.items():
            report.shards += _export_split(root, out_dir, split, entries, shard_rows, bar)
    finally:
        if bar is not None:
            bar.close()
    written = {s.path.name for s in report.shards}
    for path in sorted(out_dir.iterdir()):
        parsed = parse_shard_name(path.name)
        if parsed and parsed[0] in chosen and path.name not in written:
            path.unlink()
            report.removed.append(path)
    if rel is not None:
        manifest = _register(manifest, rel, chosen, report.shards)
    if croissant:
        if rel is not None:
            report.croissant = write_croissant(root, manifest)
            manifest = _with_entry(manifest, _entry(root, CROISSANT_NAME, ""))
        else:
            report.croissant = write_croissant(out_dir, _outside_manifest(manifest, report))
    if rel is not None:
        report.manifest = save_manifest(root, manifest)
    return report


def _export_split(
    root: Path,
    out_dir: Path,
    split: str,
    entries: list[FileEntry],
    shard_rows: int,
    bar: Any,
) -> list[Shard]:
    count = max(1, math.ceil(len(entries) / shard_rows))
    source = {"split": split, "episodes": len(entries), "episodes_sha256": episodes_digest(entries)}
    schema = None
    cameras: list[str] | None = None
    shards = []
    for index in range(count):
        part = entries[index * shard_rows : (index + 1) * shard_rows]
        rows = []
        for entry in part:
            ep = read_episode(root / entry.path, stream=False)
            if ep.split != split or f"{split}/{ep.episode_id}.mcap" != entry.path:
                raise ExportError(f"{entry.path}: holds episode {ep.episode_id} of {ep.split}")
            names = _cameras_of(ep)
            if cameras is None:
                cameras, schema = names, arrow_schema(names)
            elif names != cameras:
                raise ExportError(
                    f"{entry.path}: cameras {names} differ from {cameras} of the split's "
                    "first episode; one export needs one camera set"
                )
            rows.append(episode_row(ep))
            if bar is not None:
                bar.update(1)
        target = out_dir / shard_name(split, index, count)
        table = _table(rows, schema, {**source, "shard": index, "shards": count})
        _write_parquet(target, table)
        shards.append(Shard(split, target, len(rows), target.stat().st_size, sha256_file(target)))
    return shards


def _entry(root: Path, rel: str, split: str) -> FileEntry:
    path = root / rel
    return FileEntry(rel, path.stat().st_size, sha256_file(path), split, "")


def _with_entry(manifest: Manifest, entry: FileEntry) -> Manifest:
    files = [e for e in manifest.files if e.path != entry.path] + [entry]
    return replace(manifest, files=sorted(files, key=lambda e: e.path))


def _register(
    manifest: Manifest, rel: str, chosen: dict[str, list[FileEntry]], shards: list[Shard]
) -> Manifest:
    """The manifest with ``shards`` listed, in place of earlier shards of the same splits."""
    stale = {e.path for e in shard_entries(manifest) if e.split in chosen}
    files = [e for e in manifest.files if e.path not in stale]
    files += [FileEntry(f"{rel}/{s.path.name}", s.bytes, s.sha256, s.split, "") for s in shards]
    return replace(manifest, files=sorted(files, key=lambda e: e.path))


def _outside_manifest(manifest: Manifest, report: ExportReport) -> Manifest:
    """The shards written outside the corpus as a manifest of their folder (for Croissant)."""
    files = [FileEntry(s.path.name, s.bytes, s.sha256, s.split, "") for s in report.shards]
    return replace(manifest, files=files)


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm import tqdm  # tqdm is not a core dependency
    except ImportError:
        return None
    return tqdm(total=total, unit="ep", desc="export", dynamic_ncols=True)


def read_source(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What a shard records under :data:`SOURCE_KEY` (split, episodes, their digest, shard i
    of n); raises :class:`ExportError` for a file that is not a shard of this exporter."""
    import pyarrow.parquet as pq  # pyarrow is the [export] extra

    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, ValueError) as exc:  # pyarrow raises ArrowInvalid, a ValueError
        raise ExportError(f"{path}: not a readable Parquet file: {exc}") from None
    raw = meta.get(SOURCE_KEY.encode())
    if raw is None:
        raise ExportError(f"{path}: no {SOURCE_KEY!r} record in its Parquet metadata")
    try:
        data = loads_bounded(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ExportError(f"{path}: unreadable {SOURCE_KEY!r} record: {exc}") from None
    except JsonDepthError as exc:
        raise ExportError(f"{path}: its {SOURCE_KEY!r} record nests too deeply ({exc})") from None
    if not isinstance(data, dict):
        raise ExportError(f"{path}: unreadable {SOURCE_KEY!r} record")
    return data


def iter_shards(folder: str | os.PathLike[str]) -> Iterator[Path]:
    """The shard files in ``folder``, sorted by name."""
    base = Path(folder)
    if base.is_dir():
        yield from (p for p in sorted(base.iterdir()) if parse_shard_name(p.name))


# -- command line --------------------------------------------------------------------------------


def run_export(args: argparse.Namespace) -> int:
    """Write the Parquet shards and ``croissant.json``, or only ``croissant.json``."""
    try:  # pyarrow is the [export] extra
        import pyarrow  # noqa: F401
    except ImportError:
        raise ExportError(
            "datagen export needs pyarrow: pip install 'warehouse-stl[export]'"
        ) from None
    if args.format == "croissant":
        print(f"wrote {update_croissant(args.dir)}")
        return 0
    report = export_parquet(
        args.dir,
        args.out,
        splits=args.splits,
        shard_rows=args.shard_size,
        progress=not args.quiet,
    )
    print(report.format())
    return 0


def add_export_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``datagen export``."""
    p = subparsers.add_parser(
        "export", help="export a corpus as Parquet shards (datasets, the Hub viewer) + Croissant"
    )
    add_corpus_argument(p, dest="dir", type=Path)
    p.add_argument(
        "--format",
        default="parquet",
        choices=[*EXPORT_FORMATS, "croissant"],
        help="parquet: the shards and croissant.json; croissant: only croissant.json, for the "
        "shards the manifest lists",
    )
    p.add_argument(
        "--out", type=Path, default=None, help=f"folder of the shards (default: CORPUS/{DATA_DIR})"
    )
    add_split_argument(
        p, default="all", corpus="dir", help="splits to export: a comma list, repeatable, or all"
    )
    p.add_argument(
        "--shard-size",
        type=int,
        default=DEFAULT_SHARD_ROWS,
        metavar="ROWS",
        help="episodes per shard",
    )
    add_quiet_argument(p)
    p.set_defaults(run=run_export)
    return p
