"""Fetch the published corpus for training or evaluation.

``download`` is :func:`schemas.transfer.download` (verified, resumable, parallel);
:func:`ensure_corpus` makes a folder hold the wanted splits, touching the network only when
something is missing. From a shell::

    python -m loaders.download [SOURCE] --split test,ood1 --to data/warehouse-stl-v1
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from schemas.cli import EXIT_ERROR, ArgumentParser, add_version_argument, run_command
from schemas.manifest import ManifestError, entry_problem, load_manifest, sha256_file
from schemas.transfer import (
    DEFAULT_SOURCE,
    DownloadError,
    DownloadReport,
    add_download_arguments,
    default_target,
    download,
    resolve_source,
    run_download,
)

__all__ = [
    "DEFAULT_SOURCE",
    "DownloadError",
    "DownloadReport",
    "default_target",
    "download",
    "ensure_corpus",
    "main",
    "resolve_source",
]


def ensure_corpus(
    to: str | os.PathLike[str],
    splits: Sequence[str] | None = None,
    source: str = DEFAULT_SOURCE,
    *,
    workers: int = 4,
    progress: bool = True,
    verify: bool = False,
) -> Path:
    """Return ``to`` once it holds a complete, verified download of ``splits``.

    When the local manifest already lists every wanted split, and every file it lists for
    them is there (a regular file inside the folder, of the listed size; with ``verify`` also
    of the listed SHA-256), the folder is used as is. Otherwise, and always with
    ``splits=None``, the source is asked: files already present are checked and skipped.
    """
    root = Path(to).expanduser()
    if splits is not None and _complete(root, splits, verify):
        return root
    download(source, root, splits=splits, workers=workers, progress=progress)
    return root


def _complete(root: Path, splits: Sequence[str], verify: bool) -> bool:
    """Whether the local manifest lists ``splits`` and its files of them are all intact."""
    try:
        manifest = load_manifest(root)
    except (ManifestError, OSError):
        return False
    if not set(splits) <= set(manifest.splits):
        return False
    for entry in manifest.files:
        if entry.split and entry.split not in splits:
            continue
        path, problem = entry_problem(root, entry)
        if problem or path is None or (verify and sha256_file(path) != entry.sha256):
            return False
    return True


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: download SOURCE into a folder; one summary line, exit 2 on errors."""
    parser = ArgumentParser(
        prog="python -m loaders.download", description="Download the WarehouseSTL corpus."
    )
    add_version_argument(parser)
    add_download_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a usage error already printed
        return int(exc.code) if isinstance(exc.code, int) else EXIT_ERROR
    return run_command("download", run_download, args)


if __name__ == "__main__":
    raise SystemExit(main())
