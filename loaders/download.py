"""Fetch the published corpus for training or evaluation.

``download`` is :func:`schemas.transfer.download` (verified, resumable, parallel);
:func:`ensure_corpus` makes a folder hold the wanted splits, touching the network only when
something is missing. From a shell::

    python -m loaders.download [SOURCE] --split test ood1 --to data/warehouse-stl-v1
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from schemas.manifest import ManifestError, load_manifest
from schemas.transfer import (
    DEFAULT_SOURCE,
    DownloadError,
    DownloadReport,
    default_target,
    download,
    resolve_source,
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
) -> Path:
    """Return ``to`` once it holds a complete, verified download of ``splits``.

    When the local manifest already lists every wanted split the folder is used as is (a
    manifest is only written after every listed file was verified). With ``splits=None`` the
    source is always asked, and files already present are checked and skipped.
    """
    root = Path(to).expanduser()
    if splits is not None:
        try:
            have = set(load_manifest(root).splits)
        except ManifestError:
            have = set()
        if set(splits) <= have:
            return root
    download(source, root, splits=splits, workers=workers, progress=progress)
    return root


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: download SOURCE into a folder; one summary line, exit 2 on errors."""
    parser = argparse.ArgumentParser(
        prog="python -m loaders.download", description="Download the WarehouseSTL corpus."
    )
    parser.add_argument("source", nargs="?", default=DEFAULT_SOURCE, help="URL, folder or hf://")
    parser.add_argument("--split", dest="splits", action="extend", nargs="+", metavar="SPLIT")
    parser.add_argument("--to", default=None, help="target folder (default: source name)")
    parser.add_argument("--workers", type=int, default=4)
    parser.add_argument("--retries", type=int, default=3)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    to = args.to or default_target(args.source)
    try:
        report = download(
            args.source,
            to,
            splits=args.splits,
            workers=args.workers,
            retries=args.retries,
            progress=not args.no_progress,
        )
    except (ManifestError, DownloadError, OSError, ValueError) as exc:
        print(f"download: error: {exc}", file=sys.stderr)
        return 2
    print(report.summary())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
