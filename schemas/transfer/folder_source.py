"""Download source for a local folder (or a ``file://`` URL)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from schemas.manifest import MANIFEST_NAME, ManifestError, resolve_inside
from schemas.transfer.base import MAX_MANIFEST_BYTES, Fetch, FileFetch
from schemas.transfer.errors import DownloadError, PermanentError


class FolderSource:
    def __init__(self, root: Path, description: str) -> None:
        self.root = root
        self.description = description

    def read_manifest(self) -> bytes:
        path = self.root / MANIFEST_NAME
        if path.is_symlink() or not path.is_file():
            raise DownloadError(f"no {MANIFEST_NAME} in {self.root}")
        if path.stat().st_size > MAX_MANIFEST_BYTES:
            raise ManifestError(f"manifest is larger than {MAX_MANIFEST_BYTES} bytes")
        return path.read_bytes()

    @contextmanager
    def open(self, path: str, offset: int) -> Iterator[Fetch]:
        try:
            local = resolve_inside(self.root, path)
        except ManifestError as exc:
            raise PermanentError(str(exc)) from None
        try:
            fh = open(local, "rb")  # noqa: SIM115 - closed below, after the caller's reads
        except FileNotFoundError:
            raise PermanentError(f"{path} is missing from {self.root}") from None
        with fh:
            size = os.fstat(fh.fileno()).st_size
            start = min(offset, size)
            fh.seek(start)
            yield FileFetch(fh, start, size)
