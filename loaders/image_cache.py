"""A cache of decoded (and resized) episode images for fast repeated epochs.

Entries are keyed by what is on disk — the episode file's size and the CRCs of its data and
summary sections (:func:`schemas.episode.file_identity`, two small reads, no hashing) — and by
the decoding options, so a file replaced in place or other options never hit a stale entry.
The dataset also rebuilds an entry whose shape does not fit the item. Two kinds:

- ``"memory"``: a dict in the process that decodes. With ``num_workers > 0`` every worker
  has its own cache, filled on the first epoch and kept with ``persistent_workers=True``.
- a folder: one uint8 ``.npy`` file per episode and option set, shared by all workers and
  runs. Files are written to a temporary file in the same folder and renamed into place, so
  a reader never sees a partial entry; an unreadable entry counts as a miss and is rewritten.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from schemas.episode import CorruptEpisodeError, file_identity
from schemas.manifest import sha256_file

#: Array types an entry may hold: pixels, and the time steps of stream frames.
CACHE_DTYPES = (np.dtype(np.uint8), np.dtype(np.int64))


def cache_key(file_identity: str, options: dict[str, Any]) -> str:
    """Key of one episode's images: the file's identity (see :meth:`ImageCache.file_identity`)
    and the options that shape the pixels."""
    text = json.dumps(options, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(f"{file_identity}|{text}".encode()).hexdigest()


class ImageCache:
    """Decoded image arrays by key, in memory or in a folder of ``.npy`` files."""

    def __init__(self, where: str | os.PathLike[str]) -> None:
        self.memory = where == "memory"
        self.folder: Path | None = None if self.memory else Path(where).expanduser()
        if self.folder is not None and self.folder.exists() and not self.folder.is_dir():
            raise ValueError(f"cache must be 'memory' or a folder, {self.folder} is a file")
        self._store: dict[str, np.ndarray] = {}
        self._digests: dict[tuple[str, int, int, int], str] = {}
        self.hits = 0  # lookups answered from the cache (in this process)
        self.misses = 0  # lookups that had to decode (in this process)
        self._lock = threading.Lock()  # the threads reading one batch count here together

    def __getstate__(self) -> dict[str, Any]:
        # Workers start empty: nothing decoded travels with the pickled dataset.
        state = self.__dict__.copy()
        state["_store"] = {}
        state["hits"] = state["misses"] = 0
        del state["_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def file_identity(self, path: str | os.PathLike[str]) -> str:
        """What the images of an episode file are cached under: its size and section CRCs
        (:func:`schemas.episode.file_identity`), read afresh at every call, so a file replaced
        in place is noticed. A file without CRCs is hashed (SHA-256), once per process and file
        version (size, mtime, inode). Raises ``OSError`` when the file cannot be read."""
        try:
            return file_identity(path)
        except CorruptEpisodeError:
            pass
        st = os.stat(path)
        ident = (os.fspath(path), st.st_size, st.st_mtime_ns, st.st_ino)
        digest = self._digests.get(ident)
        if digest is None:
            digest = "sha256-" + sha256_file(path)
            self._digests[ident] = digest
        return digest

    def _path(self, key: str) -> Path:
        assert self.folder is not None
        return self.folder / key[:2] / f"{key}.npy"

    def get(self, key: str) -> np.ndarray | None:
        """The array stored under ``key``, or None."""
        if self.memory:
            arr = self._store.get(key)
        else:
            path = self._path(key)
            try:
                arr = np.load(path, allow_pickle=False)
            except (OSError, ValueError, EOFError):
                arr = None
        hit = arr is not None and arr.dtype in CACHE_DTYPES
        with self._lock:
            if hit:
                self.hits += 1
            else:
                self.misses += 1
        return arr if hit else None

    def put(self, key: str, images: np.ndarray) -> None:
        """Store ``images`` (uint8, or int64 frame times) under ``key``, atomically."""
        if images.dtype not in CACHE_DTYPES:
            raise ValueError(f"the image cache holds uint8 or int64 arrays, got {images.dtype}")
        if self.memory:
            self._store[key] = images
            return
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.save(fh, np.ascontiguousarray(images), allow_pickle=False)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def __len__(self) -> int:
        if self.memory:
            return len(self._store)
        if self.folder is None or not self.folder.is_dir():
            return 0
        return sum(1 for _ in self.folder.glob("*/*.npy"))

    def __repr__(self) -> str:
        where = "memory" if self.memory else str(self.folder)
        return f"ImageCache({where!r}, hits={self.hits}, misses={self.misses})"
