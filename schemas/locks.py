"""One lock per writable folder: a corpus, an export, a publish target, a download, a run.

Every command that writes into a folder (``datagen build``, ``export``, ``publish`` to a
folder, ``download``, ``smsp train``) holds an exclusive ``flock`` on the file
:data:`LOCK_NAME` in it for the whole run; a second writer is refused at once with
``<folder> is in use by PID N (<command>)``. A reader (``datagen verify``) takes a shared
lock, so that it checks a folder no writer is changing, or says that it cannot.

The lock file is opened relative to a descriptor of the folder with ``O_NOFOLLOW``: a
symbolic link planted in its place is refused, never followed (a link to a file outside
the folder would have had its target truncated). The file holds the PID and the command
of its holder, for the message a second writer prints; it stays when the run ends and is
no file of the corpus (verify and publish leave it out).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
from collections.abc import Iterator
from pathlib import Path

from schemas.errors import WarehouseSTLError

__all__ = ["LOCK_NAME", "LOCK_NAMES", "FolderInUseError", "LockError", "folder_lock"]

#: The lock file of a folder.
LOCK_NAME = ".wstl.lock"
#: Lock files that are no file of a corpus: this one and the builder's former one.
LOCK_NAMES = frozenset({LOCK_NAME, ".build.lock"})

#: Folders this process holds, by (device, inode): a writer that calls another in the same
#: process (a release script: build, then export) takes the lock once.
_HELD: dict[tuple[int, int], tuple[int, bool]] = {}


class LockError(WarehouseSTLError, OSError):
    """The lock file of a folder cannot be used (a link, not a regular file)."""


class FolderInUseError(LockError):
    """Another process holds the folder's lock."""


def _holder(fd: int) -> str:
    """``PID N (command)`` from the lock file, or a phrase when it names nobody."""
    try:
        text = os.pread(fd, 256, 0).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    pid, _, what = text.partition(" ")
    if not pid.isdigit():
        return "another process"
    return f"PID {pid}" + (f" ({what.strip()})" if what.strip() else "")


def _open_lock_file(root: Path, create: bool) -> int | None:
    """A descriptor of the lock file in ``root``, opened without following a link; None when
    there is none and ``create`` is false."""
    dir_flags = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_CLOEXEC", 0)
    dir_fd = os.open(root, dir_flags)
    try:
        flags = os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        flags |= (os.O_RDWR | os.O_CREAT) if create else os.O_RDONLY
        try:
            fd = os.open(LOCK_NAME, flags, 0o644, dir_fd=dir_fd)
        except FileNotFoundError:
            if create:
                raise
            return None
        except OSError as exc:
            if exc.errno in (errno.ELOOP, errno.EMLINK):
                raise LockError(
                    f"{root / LOCK_NAME} is a symbolic link; remove it (the lock is never "
                    "taken through a link)"
                ) from None
            raise
    finally:
        os.close(dir_fd)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise LockError(f"{root / LOCK_NAME} is not a regular file; remove it")
    return fd


@contextlib.contextmanager
def folder_lock(root: str | os.PathLike[str], what: str, *, shared: bool = False) -> Iterator[None]:
    """Hold the lock of the folder ``root`` for the ``with`` block.

    Args:
        root: the folder; created (with its parents) for an exclusive lock.
        what: the command that holds it, shown to a second writer (``datagen build``).
        shared: take a reader's lock: refused while a writer holds the folder, held beside
            other readers; a folder without a lock file (read-only, never written), or no
            folder at all, is read without one.

    Raises:
        FolderInUseError: another process holds the folder (for a writer: any holder; for a
            reader: a writer).
        LockError: the lock file is a symbolic link or not a regular file.
    """
    base = Path(root)
    if not shared:
        base.mkdir(parents=True, exist_ok=True)
    elif not base.is_dir():
        yield  # nothing to read: the reader reports the missing folder itself
        return
    info = base.stat()
    key = (info.st_dev, info.st_ino)
    held = _HELD.get(key)
    if held is not None and (shared or not held[1]):
        yield  # this process holds it already, at least as strongly
        return
    fd = _open_lock_file(base, create=not shared)
    if fd is None:
        yield
        return
    try:
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            doing = "read" if shared else "write into"
            raise FolderInUseError(
                f"{base} is in use by {_holder(fd)}; cannot {doing} it until that ends"
            ) from None
        if not shared:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {what}\n".encode(), 0)
        previous = _HELD.get(key)
        _HELD[key] = (fd, shared)
        try:
            yield
        finally:
            if previous is None:
                _HELD.pop(key, None)
            else:
                _HELD[key] = previous
    finally:
        os.close(fd)  # releases the flock
