"""What every source shares: the protocol a source and an open file follow, the pace a transfer
must keep, where the bytes of a file arrive before they are verified, and the byte bar that
downloads and publishes show."""

from __future__ import annotations

import time
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Protocol

from schemas.transfer.errors import SlowTransfer

PART_SUFFIX = ".part"
MAX_MANIFEST_BYTES = 64 << 20  # a manifest larger than this is refused unread
#: Seconds without a byte after which a transfer is given up (and resumed by the next try).
STALL_TIMEOUT_S = 60.0
#: Slowest transfer kept going, in bytes/s averaged over :data:`RATE_WINDOW_S` seconds.
MIN_RATE = 1024.0
RATE_WINDOW_S = 30.0
#: Bytes read at a time.
CHUNK = 1 << 20


class Fetch(Protocol):
    """An open response: the body from ``start`` on, and the full length when it is known."""

    start: int
    length: int | None

    def read(self, n: int) -> bytes: ...


class Source(Protocol):
    """A corpus to read: its manifest, and each file from an offset on."""

    description: str  # the source as people are told of it

    def read_manifest(self) -> bytes: ...

    def open(self, path: str, offset: int) -> AbstractContextManager[Fetch]: ...


@dataclass(frozen=True)
class Pace:
    """How slow a transfer may be before it is given up."""

    stall_timeout_s: float = STALL_TIMEOUT_S  # longest wait for any byte
    min_rate: float = MIN_RATE  # bytes/s, averaged over rate_window_s
    rate_window_s: float = RATE_WINDOW_S


class RateCheck:
    """Raises ``TransientError`` once a transfer has averaged less than the pace's minimum
    rate over a whole window."""

    def __init__(self, pace: Pace, what: str) -> None:
        self.pace = pace
        self.what = what
        self.start = time.monotonic()
        self.bytes = 0

    def add(self, n: int, kept: int) -> None:
        """Count ``n`` bytes received (``kept`` bytes of the file held so far)."""
        self.bytes += n
        now = time.monotonic()
        elapsed = now - self.start
        if elapsed < self.pace.rate_window_s:
            return
        if self.bytes < self.pace.min_rate * elapsed:
            raise SlowTransfer(
                f"{self.what}: too slow ({self.bytes} bytes in {elapsed:.1f} s, the minimum is "
                f"{self.pace.min_rate:g} bytes/s); {kept} bytes kept to resume from"
            )
        self.start, self.bytes = now, 0


@dataclass
class FileFetch:
    """An open local file, read from ``start`` on (a folder's file, the Hub cache's copy)."""

    fh: BinaryIO
    start: int
    length: int | None

    def read(self, n: int) -> bytes:
        return self.fh.read(n)


def part_path(target: Path) -> Path:
    """Where the bytes of ``target`` arrive before they are verified: ``.<name>.part`` in the
    same folder. Manifest paths never have a hidden segment, so no entry can name it."""
    return target.with_name(f".{target.name}{PART_SUFFIX}")


#: (size, mtime_ns, inode) of a file when it was verified.
Identity = tuple[int, int, int]


def identity(path: Path) -> Identity:
    """The :data:`Identity` of ``path`` (not following a link)."""
    st = path.lstat()
    return (st.st_size, st.st_mtime_ns, st.st_ino)


def byte_bar(total: int, desc: str) -> Any:
    """A tqdm bar labelled ``desc`` that counts bytes and shows them in MiB, as the summary
    lines do; None when tqdm is not installed."""
    try:
        from tqdm.auto import tqdm  # tqdm is no dependency of schemas
    except ImportError:
        return None
    return tqdm(
        total=total,
        desc=desc,
        unit=" MiB",
        unit_scale=1 / 2**20,
        dynamic_ncols=True,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} MiB "
        "[{elapsed}<{remaining}, {rate_noinv_fmt}]",
    )
