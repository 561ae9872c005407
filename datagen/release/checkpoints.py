"""``datagen models``: ship the checkpoints of reference models with a corpus.

``datagen models CORPUS --add NAME=CHECKPOINT`` copies a checkpoint to
``<root>/models/<name>/best.pt`` (through a temporary file in the same folder, renamed into
place once whole), lists it in ``manifest.json`` as a file of no split and describes it in the
manifest's ``models`` section (:class:`schemas.manifest.ModelEntry`): the architecture, the run
configuration's name, the step it was saved at and the metric it was selected on, read from
the checkpoint itself; ``datagen models CORPUS`` lists them. ``datagen publish`` then carries
them like any listed file, ``datagen verify`` checks their sizes and SHA-256, ``datagen
download --models`` fetches them, and ``smsp eval --checkpoint CORPUS/models/<name>/best.pt``
evaluates one.

The checkpoint is read without torch (datagen builds on :mod:`schemas` only): a checkpoint is
a zip archive whose ``data.pkl`` holds a dict of plain values and tensors. That pickle is read
with an unpickler that builds no object of any class but placeholders (tensors and storages
become :class:`_Opaque`, nothing else is allowed), so reading cannot run code; only the plain
metadata (``model_name``, ``config``, ``step``, ``best``) is kept.
"""

from __future__ import annotations

import argparse
import io
import math
import os
import pickle
import shutil
import zipfile
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from schemas.cli import add_corpus_argument
from schemas.errors import WarehouseSTLError
from schemas.locks import folder_lock
from schemas.manifest import (
    FileEntry,
    Manifest,
    ManifestError,
    ModelEntry,
    load_manifest,
    model_path,
    resolve_inside,
    save_manifest,
    sha256_file,
    write_atomic_with,
)

#: Largest ``data.pkl`` read for a checkpoint's metadata (a best.pt of ours holds ~0.1 MiB).
MAX_PICKLE_BYTES = 64 << 20


class CheckpointInfoError(WarehouseSTLError, ValueError):
    """A file given as a model checkpoint is not one, or cannot be added to the corpus."""


class _Opaque:
    """What a tensor, a storage or any other torch object of a checkpoint becomes."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        pass

    def __setstate__(self, state: object) -> None:
        pass


class _MetadataUnpickler(pickle.Unpickler):
    """Builds dicts, lists and numbers; every torch object is an :class:`_Opaque`, and any
    other class is refused."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("collections", "OrderedDict"):
            return OrderedDict
        if module == "torch" or module.startswith("torch."):
            return _Opaque
        raise pickle.UnpicklingError(f"refusing {module}.{name}")

    def persistent_load(self, pid: object) -> object:
        return None  # a tensor's storage: its bytes are never read


@dataclass(frozen=True)
class CheckpointInfo:
    """The metadata of an S-MSP checkpoint that describes it to people."""

    model: str  # its model_name (smsp, baseline, ...)
    config: str  # the name of its run configuration
    step: int | None  # the optimiser step it was saved at
    selected_by: str  # "success" or "loss" (the run's select_by)
    selection_value: float | None  # success in % or the loss it was selected on

    def description(self) -> str:
        """One line: ``smsp (config cpu), step 3000, selected on success 81.2 %``."""
        text = self.model + (f" (config {self.config})" if self.config else "")
        if self.step is not None:
            text += f", step {self.step}"
        if self.selection_value is not None and self.selected_by:
            value = self.selection_value
            shown = f"{value:.1f} %" if self.selected_by == "success" else f"{value:.4g}"
            text += f", selected on {self.selected_by} {shown}"
        return text


def read_checkpoint_info(path: str | os.PathLike[str]) -> CheckpointInfo:
    """The metadata of the checkpoint at ``path``, read without torch and without running
    any of its code.

    Raises:
        CheckpointInfoError: the file is not a checkpoint of ``smsp train`` (not a torch zip
            archive, or its content is not a dict naming a model).
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            members = [
                m
                for m in archive.infolist()
                if m.filename.count("/") == 1 and m.filename.endswith("/data.pkl")
            ]
            if len(members) != 1 or members[0].file_size > MAX_PICKLE_BYTES:
                raise CheckpointInfoError(f"{path}: not a torch checkpoint (no data.pkl)")
            data = archive.read(members[0])
    except FileNotFoundError:
        raise CheckpointInfoError(f"no checkpoint at {path}") from None
    except IsADirectoryError:
        raise CheckpointInfoError(f"{path} is a folder, not a checkpoint") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError) as exc:
        raise CheckpointInfoError(f"{path}: not a torch checkpoint ({exc})") from None
    try:
        state = _MetadataUnpickler(io.BytesIO(data)).load()
    except Exception as exc:  # unpickling fails in many ways on a foreign file
        raise CheckpointInfoError(f"{path}: cannot read its metadata ({exc})") from None
    if not isinstance(state, dict) or not isinstance(state.get("model_name"), str):
        raise CheckpointInfoError(f"{path}: not a checkpoint of smsp train (no model_name)")
    return _info(state)


def _info(state: dict[str, Any]) -> CheckpointInfo:
    config = state.get("config") if isinstance(state.get("config"), dict) else {}
    train = config.get("train") if isinstance(config.get("train"), dict) else {}
    name = config.get("name")
    step = state.get("step")
    selected_by = train.get("select_by")
    selected_by = selected_by if isinstance(selected_by, str) else ""
    best = state.get("best")
    value: float | None = None
    if isinstance(best, (list, tuple)) and best and type(best[0]) in (int, float):
        first = float(best[0])
        if math.isfinite(first) and selected_by in ("success", "loss"):
            value = -first if selected_by == "success" else first  # a key minimised
    return CheckpointInfo(
        model=state["model_name"][:80],
        config=name[:80] if isinstance(name, str) else "",
        step=step if type(step) is int and step >= 0 else None,
        selected_by=selected_by[:80],
        selection_value=value,
    )


@dataclass
class AddModelsReport:
    """What one :func:`add_models` call did."""

    root: Path  # the corpus folder
    added: list[ModelEntry] = field(default_factory=list)  # the models written, in order
    replaced: list[str] = field(default_factory=list)  # names the manifest had already
    manifest: Path | None = None  # the manifest written

    def lines(self) -> list[str]:
        """One line per model, then the manifest."""
        lines = []
        for model in self.added:
            again = " (replaced)" if model.name in self.replaced else ""
            lines.append(f"{model.path}: {model.description}{again}")
        return [*lines, f"manifest {self.manifest}"]


def add_models(
    root: str | os.PathLike[str], models: Mapping[str, str | os.PathLike[str]]
) -> AddModelsReport:
    """Copy checkpoints into the corpus at ``root`` and list them in its manifest.

    Args:
        root: the corpus folder (holds ``manifest.json``).
        models: name -> checkpoint file; each goes to ``models/<name>/best.pt``, replacing
            the checkpoint a model of that name had.

    The corpus is locked for the run (:func:`schemas.locks.folder_lock`) like ``datagen
    export``: a build, export or publish meanwhile is refused. Every checkpoint is read
    (:func:`read_checkpoint_info`) before anything is written; each is written through a
    temporary file and hashed before it takes its name, and the manifest goes last.

    Raises:
        CheckpointInfoError: no model given, a bad name, or a file that is no checkpoint.
        ManifestError: no manifest, or a model path that clashes with a listed file.
    """
    base = Path(root)
    if not models:
        raise CheckpointInfoError("no model given (--add NAME=CHECKPOINT)")
    load_manifest(base)  # no corpus, no folder made
    with folder_lock(base, "datagen models"):
        return _add_locked(base, models)


def _add_locked(base: Path, models: Mapping[str, str | os.PathLike[str]]) -> AddModelsReport:
    manifest = load_manifest(base)
    report = AddModelsReport(root=base)
    planned: dict[str, tuple[Path, ModelEntry]] = {}
    for name, source in models.items():
        src = Path(source).expanduser()
        probe = ModelEntry(name=name, path=model_path(name))  # a bad name is refused here
        if not src.is_file():
            raise CheckpointInfoError(f"model {name}: no checkpoint file at {src}")
        info = read_checkpoint_info(src)
        planned[name] = (src, _entry(probe, info))
    # The new paths must fit the manifest (no file of it is a folder of them, nor the other
    # way round) before a byte is written.
    placeholders = [FileEntry(m.path, 0, "0" * 64) for _, m in planned.values()]
    _merged(manifest, placeholders, [m for _, m in planned.values()])
    entries: list[FileEntry] = []
    for name, (src, model) in planned.items():
        dest = resolve_inside(base, model.path)
        old = manifest.models.get(name)
        written: dict[str, Any] = {}

        def write(tmp: str, src: Path = src, written: dict[str, Any] = written) -> None:
            shutil.copyfile(src, tmp)
            written["info"] = read_checkpoint_info(tmp)  # what is shipped is what is described
            written["sha256"] = sha256_file(tmp)
            written["bytes"] = Path(tmp).stat().st_size

        write_atomic_with(dest, write)
        model = _entry(model, written["info"])
        entries.append(FileEntry(model.path, written["bytes"], written["sha256"]))
        report.added.append(model)
        if old is not None:
            report.replaced.append(name)
    report.manifest = save_manifest(base, _merged(manifest, entries, report.added))
    return report


def _entry(model: ModelEntry, info: CheckpointInfo) -> ModelEntry:
    return ModelEntry(
        name=model.name,
        path=model.path,
        model=info.model,
        config=info.config,
        step=info.step,
        selected_by=info.selected_by,
        selection_value=info.selection_value,
        description=info.description(),
    )


def _merged(manifest: Manifest, files: list[FileEntry], models: list[ModelEntry]) -> Manifest:
    """``manifest`` with ``files`` and ``models`` in place of the entries of their paths and
    names (validated as any manifest)."""
    new = {e.path for e in files}
    kept = [e for e in manifest.files if e.path not in new]
    merged = {**manifest.models, **{m.name: m for m in models}}
    try:
        return Manifest(
            generator_version=manifest.generator_version,
            config=manifest.config,
            files=sorted([*kept, *files], key=lambda e: e.path),
            format_version=manifest.format_version,
            models=merged,
        )
    except ManifestError as exc:
        raise ManifestError(f"cannot add the models: {exc}") from None


# -- command line --------------------------------------------------------------------------------


def parse_model_args(values: Sequence[str]) -> dict[str, Path]:
    """``NAME=CHECKPOINT`` arguments as a mapping; a name given twice is refused."""
    out: dict[str, Path] = {}
    for value in values:
        name, sep, path = value.partition("=")
        if not sep or not name or not path:
            raise CheckpointInfoError(f"--add {value!r}: expected NAME=CHECKPOINT")
        if name in out:
            raise CheckpointInfoError(f"--add {name} is given twice")
        out[name] = Path(path)
    return out


def model_lines(root: str | os.PathLike[str]) -> list[str]:
    """One line per reference model of the corpus at ``root``: name, checkpoint, size and
    description (one line saying so when it ships none)."""
    manifest = load_manifest(root)
    sizes = {e.path: e.bytes for e in manifest.files}
    if not manifest.models:
        return [f"{root}: no reference models (datagen models {root} --add NAME=CHECKPOINT)"]
    return [
        f"{name}: {m.path} ({sizes[m.path] / (1 << 20):.1f} MiB) {m.description}".rstrip()
        for name, m in sorted(manifest.models.items())
    ]


def run_models(args: argparse.Namespace) -> int:
    """Add the checkpoints given with ``--add`` and print one line per model added, or list
    the corpus's models."""
    if args.add:
        print("\n".join(add_models(args.dir, parse_model_args(args.add)).lines()))
    else:
        print("\n".join(model_lines(args.dir)))
    return 0


def add_models_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``datagen models``."""
    p = subparsers.add_parser(
        "models",
        help="list a corpus's reference models, or ship checkpoints with it (models/NAME/best.pt)",
    )
    add_corpus_argument(p, dest="dir", type=Path)
    p.add_argument(
        "--add",
        action="append",
        default=[],
        metavar="NAME=CHECKPOINT",
        help="copy a checkpoint into the corpus as model NAME and list it in the manifest, "
        "e.g. smsp=runs/smsp/checkpoints/best.pt (repeat for more)",
    )
    p.set_defaults(run=run_models)
    return p


__all__ = [
    "MAX_PICKLE_BYTES",
    "AddModelsReport",
    "CheckpointInfo",
    "CheckpointInfoError",
    "add_models",
    "add_models_parser",
    "model_lines",
    "parse_model_args",
    "read_checkpoint_info",
    "run_models",
]
