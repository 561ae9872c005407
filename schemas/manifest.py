"""The corpus manifest (``<root>/manifest.json``): what a corpus holds and how to check it.

The manifest lists every episode file with its size and SHA-256; verification, publishing and
downloading all start from it. A corpus may also ship the checkpoints of its reference models
(``models/<name>/best.pt``): files of no split, listed in ``files`` like any other and
described in the optional ``models`` section (:class:`ModelEntry`). A manifest read from
elsewhere is untrusted: :func:`load_manifest` validates its structure and every path before
anything touches the disk.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from schemas.errors import DiskFullError, WarehouseSTLError, is_disk_full
from schemas.json_limits import JsonDepthError, loads_bounded
from schemas.splits import SPLIT_NAMES

MANIFEST_NAME = "manifest.json"
#: File name suffix of an episode file.
EPISODE_SUFFIX = ".mcap"
#: Top-level names a manifest may not list as files: the manifest itself (a listed
#: ``manifest.json`` would be fetched over the verified one a download writes last).
RESERVED_NAMES: frozenset[str] = frozenset({MANIFEST_NAME})
#: Version of the manifest and of the corpus format it describes (equal to the episode format).
MANIFEST_FORMAT_VERSION = 4
#: Manifest versions read here (2 and 3: corpora of format-2 and format-3 episodes, read as
#: before).
READ_MANIFEST_VERSIONS: tuple[int, ...] = (2, 3, 4)
#: Folder of the reference models' checkpoints in a corpus: ``models/<name>/best.pt``.
MODELS_DIR = "models"
#: File name of a reference model's checkpoint in :data:`MODELS_DIR`.
MODEL_FILE_NAME = "best.pt"
#: Longest text a ``models`` entry may hold in one field.
MAX_MODEL_TEXT = 200
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_SEGMENT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_HASH_BLOCK = 1 << 20


class ManifestError(WarehouseSTLError, ValueError):
    """A manifest is malformed or unsafe."""


#: Longest manifest path and path segment, in bytes (file systems refuse longer names).
MAX_PATH_BYTES = 1024
MAX_SEGMENT_BYTES = 255


def safe_relative_path(path: str) -> PurePosixPath:
    """Validate a manifest path: relative, POSIX, no ``..``, no hidden or odd segments, no
    segment longer than :data:`MAX_SEGMENT_BYTES` nor path than :data:`MAX_PATH_BYTES`."""
    if not isinstance(path, str) or not path:
        raise ManifestError(f"manifest path must be a non-empty string, got {path!r}")
    if len(path.encode("utf-8", "replace")) > MAX_PATH_BYTES:
        raise ManifestError(f"manifest path longer than {MAX_PATH_BYTES} bytes: {path[:60]!r}...")
    if "\\" in path or "\x00" in path or path.startswith("/") or re.match(r"^[A-Za-z]:", path):
        raise ManifestError(f"manifest path must be relative POSIX: {path!r}")
    parts = path.split("/")
    for part in parts:
        if part in ("", ".", "..") or not _SEGMENT.match(part):
            raise ManifestError(f"unsafe manifest path {path!r} (segment {part!r})")
        if len(part.encode()) > MAX_SEGMENT_BYTES:
            raise ManifestError(
                f"manifest path {path[:60]!r}... has a segment longer than "
                f"{MAX_SEGMENT_BYTES} bytes"
            )
    return PurePosixPath(path)


def resolve_inside(root: str | os.PathLike[str], path: str) -> Path:
    """The local path of manifest entry ``path`` under ``root``; refuses escapes and links."""
    rel = safe_relative_path(path)
    base = Path(root).resolve()
    target = base.joinpath(*rel.parts)
    # A symlinked folder inside root could still point elsewhere: check every existing level.
    probe = base
    for part in rel.parts:
        probe = probe / part
        if probe.is_symlink():
            raise ManifestError(f"refusing to follow a link inside the corpus: {probe}")
    if base not in target.resolve().parents:
        raise ManifestError(f"manifest path escapes the corpus folder: {path!r}")
    return target


def entry_problem(root: str | os.PathLike[str], entry: FileEntry) -> tuple[Path | None, str]:
    """The local path of manifest ``entry`` under ``root`` and what is wrong with it there
    (an unsafe path, a missing file or another size; ``""`` when nothing is). Its content is
    not read."""
    try:
        path = resolve_inside(root, entry.path)
    except ManifestError as exc:
        return None, f"{entry.path}: {exc}"
    if not path.is_file():
        return path, f"{entry.path}: listed in the manifest but missing"
    size = path.stat().st_size
    if size != entry.bytes:
        return path, f"{entry.path}: {size} bytes, manifest says {entry.bytes}"
    return path, ""


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(_HASH_BLOCK):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class FileEntry:
    """One file of the corpus."""

    path: str  # POSIX path relative to the corpus root, e.g. "ood2/ood2_000004.mcap"
    bytes: int  # exact size in bytes
    sha256: str  # hex digest of the content
    split: str = ""  # split the file belongs to ("" for corpus-level files)
    subset: str = ""  # STL subset of the episode ("" for non-episode files)

    def __post_init__(self) -> None:
        safe_relative_path(self.path)
        if self.path.casefold() in {n.casefold() for n in RESERVED_NAMES}:
            raise ManifestError(f"{self.path!r} is a reserved name, not a corpus file")
        if not isinstance(self.bytes, int) or isinstance(self.bytes, bool) or self.bytes < 0:
            raise ManifestError(f"{self.path}: bytes must be a non-negative integer")
        if not isinstance(self.sha256, str) or not _SHA256.match(self.sha256):
            raise ManifestError(f"{self.path}: sha256 must be 64 lowercase hex digits")
        for name in ("split", "subset"):
            if not isinstance(getattr(self, name), str):
                raise ManifestError(
                    f"{self.path}: {name} must be a string, got {getattr(self, name)!r}"
                )
        if self.split and self.split not in SPLIT_NAMES:
            raise ManifestError(
                f"{self.path}: unknown split {self.split[:40]!r} (expected one of "
                f"{', '.join(SPLIT_NAMES)}, or none for a corpus-level file)"
            )


@dataclass(frozen=True)
class ModelEntry:
    """A reference model a corpus ships: its checkpoint (a file of no split, listed in
    :attr:`Manifest.files` too) and what it is, for people choosing one."""

    name: str  # the model's name in the corpus, e.g. "smsp" (a path segment)
    path: str  # its checkpoint, e.g. "models/smsp/best.pt"
    model: str = ""  # the architecture the checkpoint holds (its model_name)
    config: str = ""  # the name of the run configuration it was trained with
    step: int | None = None  # the optimiser step it was saved at
    selected_by: str = ""  # what picked it among the run's checkpoints ("success", "loss")
    selection_value: float | None = None  # that metric's value (success in %, or the loss)
    description: str = ""  # one line for people

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _SEGMENT.match(self.name):
            raise ManifestError(
                f"model name {str(self.name)[:40]!r} must be letters, digits, '.', '_' or '-' "
                "(starting with a letter or digit)"
            )
        if len(self.name) > MAX_MODEL_TEXT:
            raise ManifestError(f"model name {self.name[:40]!r}... is too long")
        safe_relative_path(self.path)
        for key in ("model", "config", "selected_by", "description"):
            value = getattr(self, key)
            if not isinstance(value, str):
                raise ManifestError(f"model {self.name}: {key} must be a string")
            if len(value) > MAX_MODEL_TEXT or any(ord(c) < 32 for c in value):
                raise ManifestError(
                    f"model {self.name}: {key} must be one line of at most {MAX_MODEL_TEXT} "
                    "characters"
                )
        step = self.step
        if step is not None and (type(step) is not int or step < 0):
            raise ManifestError(f"model {self.name}: step must be a non-negative integer")
        value = self.selection_value
        if value is not None and (type(value) not in (int, float) or not math.isfinite(value)):
            raise ManifestError(f"model {self.name}: selection_value must be a finite number")

    def to_json(self) -> dict[str, Any]:
        """The entry's object in ``manifest.json`` (its name is the key)."""
        return {
            "path": self.path,
            "model": self.model,
            "config": self.config,
            "step": self.step,
            "selected_by": self.selected_by,
            "selection_value": self.selection_value,
            "description": self.description,
        }

    @classmethod
    def from_json(cls, name: str, data: Any) -> ModelEntry:
        """Parse one entry of the ``models`` section (validated as :class:`ModelEntry`)."""
        if not isinstance(data, dict):
            raise ManifestError(f"manifest 'models' entry {str(name)[:40]!r} must be an object")
        try:
            return cls(
                name=name,
                path=data["path"],
                model=data.get("model", ""),
                config=data.get("config", ""),
                step=data.get("step"),
                selected_by=data.get("selected_by", ""),
                selection_value=data.get("selection_value"),
                description=data.get("description", ""),
            )
        except KeyError:
            raise ManifestError(f"model {str(name)[:40]!r}: no 'path' in the manifest") from None


def model_path(name: str) -> str:
    """Where the checkpoint of the reference model ``name`` lives in a corpus."""
    return f"{MODELS_DIR}/{name}/{MODEL_FILE_NAME}"


@dataclass
class Manifest:
    """The parsed ``manifest.json``."""

    generator_version: str  # version of warehouse-stl that built the corpus
    config: dict[str, Any]  # the build configuration (preset, seed, counts, rendering options)
    files: list[FileEntry] = field(default_factory=list)  # every episode file, sorted by path
    format_version: int = MANIFEST_FORMAT_VERSION  # version of the episode/manifest format
    models: dict[str, ModelEntry] = field(default_factory=dict)  # reference models, by name

    def __post_init__(self) -> None:
        # Paths are compared case-folded: on a case-insensitive file system "A" and "a" would
        # be one file. A path may not be a folder of another either.
        seen: dict[str, str] = {}
        for entry in self.files:
            key = entry.path.casefold()
            if key in seen:
                raise ManifestError(f"duplicate manifest path {entry.path!r} ({seen[key]!r})")
            seen[key] = entry.path
        for key, path in seen.items():
            parts = key.split("/")
            for k in range(1, len(parts)):
                folder = "/".join(parts[:k])
                if folder in seen:
                    raise ManifestError(
                        f"manifest path {seen[folder]!r} is a file and a folder of {path!r}"
                    )
        self._check_models()

    def _check_models(self) -> None:
        """Every model's checkpoint is a listed file of no split, and of one model only."""
        by_path = {e.path: e for e in self.files}
        owners: dict[str, str] = {}
        for name, model in self.models.items():
            if not isinstance(model, ModelEntry) or model.name != name:
                raise ManifestError(f"model {str(name)[:40]!r}: entry named {model!r}")
            entry = by_path.get(model.path)
            if entry is None or entry.split:
                raise ManifestError(
                    f"model {name}: its checkpoint {model.path!r} is not listed in 'files' as a "
                    "file of no split"
                )
            if model.path in owners:
                raise ManifestError(
                    f"models {owners[model.path]} and {name} name one checkpoint {model.path!r}"
                )
            owners[model.path] = name

    @property
    def model_paths(self) -> set[str]:
        """The paths of the reference models' checkpoints."""
        return {m.path for m in self.models.values()}

    @property
    def splits(self) -> dict[str, dict[str, int]]:
        """Episode counts per split and subset (plus ``"all"`` per split); the other files
        of a split (its Parquet shards) are not episodes and are not counted."""
        counts: dict[str, dict[str, int]] = {}
        for entry in self.files:
            if not entry.split or not entry.path.endswith(EPISODE_SUFFIX):
                continue
            per = counts.setdefault(entry.split, {"all": 0})
            per["all"] += 1
            if entry.subset:
                per[entry.subset] = per.get(entry.subset, 0) + 1
        return counts

    def select(self, splits: Iterable[str] | None = None) -> list[FileEntry]:
        """Entries of the given splits (all entries when ``splits`` is None; the models'
        checkpoints belong to no split)."""
        if splits is None:
            return list(self.files)
        wanted = set(splits)
        unknown = wanted - set(self.splits)
        if unknown:
            raise ManifestError(
                f"split(s) {', '.join(sorted(unknown))} not in manifest "
                f"(has {', '.join(sorted(self.splits)) or 'none'})"
            )
        return [e for e in self.files if e.split in wanted]

    def with_files(self, files: list[FileEntry]) -> Manifest:
        """This manifest listing only ``files``, and the models whose checkpoint is one."""
        paths = {e.path for e in files}
        models = {n: m for n, m in self.models.items() if m.path in paths}
        return Manifest(
            generator_version=self.generator_version,
            config=self.config,
            files=list(files),
            format_version=self.format_version,
            models=models,
        )

    def to_json(self) -> dict[str, Any]:
        """The ``manifest.json`` object; ``models`` only when the corpus ships some, so a
        manifest without models reads as before."""
        data = {
            "format_version": self.format_version,
            "generator_version": self.generator_version,
            "config": self.config,
            "splits": self.splits,
            "total_bytes": sum(e.bytes for e in self.files),
            "files": [
                {
                    "path": e.path,
                    "bytes": e.bytes,
                    "sha256": e.sha256,
                    "split": e.split,
                    "subset": e.subset,
                }
                for e in sorted(self.files, key=lambda e: e.path)
            ],
        }
        if self.models:
            data["models"] = {n: self.models[n].to_json() for n in sorted(self.models)}
        return data

    @classmethod
    def from_json(cls, data: Any) -> Manifest:
        if not isinstance(data, dict):
            raise ManifestError("manifest must be a JSON object")
        try:
            version = data["format_version"]
            files = data["files"]
            if not isinstance(files, list) or not isinstance(data.get("config", {}), dict):
                raise ManifestError("manifest 'files' must be a list and 'config' an object")
            if not all(isinstance(f, dict) for f in files):
                raise ManifestError("manifest 'files' must hold objects")
            entries = [
                FileEntry(
                    path=f["path"],
                    bytes=f["bytes"],
                    sha256=f["sha256"],
                    split=f.get("split", ""),
                    subset=f.get("subset", ""),
                )
                for f in files
            ]
        except (KeyError, TypeError) as exc:
            raise ManifestError(f"manifest is missing a field: {exc}") from None
        models = data.get("models", {})
        if not isinstance(models, dict):
            raise ManifestError("manifest 'models' must be an object")
        model_entries = {n: ModelEntry.from_json(n, m) for n, m in models.items()}
        if not isinstance(data.get("generator_version", ""), str):
            raise ManifestError("manifest 'generator_version' must be a string")
        if type(version) is not int or version not in READ_MANIFEST_VERSIONS:
            raise ManifestError(
                f"manifest format_version {version!r} is not supported (expected one of "
                f"{', '.join(map(str, READ_MANIFEST_VERSIONS))})"
            )
        return cls(
            generator_version=str(data.get("generator_version", "")),
            config=dict(data.get("config", {})),
            files=entries,
            format_version=version,
            models=model_entries,
        )


def loads_manifest(text: str | bytes) -> Manifest:
    """Parse and validate manifest JSON text."""
    try:
        data = loads_bounded(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ManifestError(f"manifest is not valid JSON: {exc}") from None
    except JsonDepthError as exc:
        raise ManifestError(f"manifest JSON nests too deeply: {exc}") from None
    return Manifest.from_json(data)


def load_manifest(root: str | os.PathLike[str]) -> Manifest:
    """Read ``<root>/manifest.json``."""
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        raise ManifestError(f"no {MANIFEST_NAME} in {root}")
    return loads_manifest(path.read_bytes())


def dumps_manifest(manifest: Manifest) -> str:
    """Canonical JSON text of a manifest (sorted keys, stable across runs)."""
    return json.dumps(manifest.to_json(), indent=2, sort_keys=True) + "\n"


def write_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder: the file is
    synced before it is renamed into place, and the folder after."""

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(data)

    write_atomic_with(path, write)


def write_atomic_with(path: str | os.PathLike[str], write: Callable[[str], object]) -> None:
    """:func:`write_atomic` for writers that take a file name (pyarrow, numpy):
    ``write(tmp)`` fills a hidden temporary file in the same folder, which is then synced,
    given the mode ``open`` would give and renamed into place; the folder is synced after.
    A failure leaves ``path`` as it was and no temporary file behind."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; follow the umask like open()
        os.replace(tmp, target)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, Exception) and is_disk_full(exc):
            raise DiskFullError(
                f"{target}: no space left on its device (or in the quota); free some space "
                "there or write elsewhere — the previous file, if any, is kept"
            ) from exc
        raise
    sync_folder(target.parent)


def sync_folder(folder: str | os.PathLike[str]) -> None:
    """Make renames in ``folder`` durable, where the platform can sync a directory."""
    if not hasattr(os, "O_DIRECTORY"):
        return
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def save_manifest(root: str | os.PathLike[str], manifest: Manifest) -> Path:
    """Write ``<root>/manifest.json`` atomically and return its path.

    A manifest file that already holds these bytes is left as it is, so its modification time
    says when the corpus last changed (a resumed build that adds nothing does not touch it).
    """
    path = Path(root) / MANIFEST_NAME
    data = dumps_manifest(manifest).encode()
    try:
        if path.stat().st_size == len(data) and path.read_bytes() == data:
            return path
    except OSError:
        pass  # not there yet, or unreadable: write it
    write_atomic(path, data)
    return path
