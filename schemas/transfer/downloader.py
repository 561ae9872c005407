"""Download a published corpus: verified, resumable, parallel, and safe against its source.

A source is an HTTP(S) base URL (``<url>/manifest.json``, ``<url>/<path>``), a local folder
(or ``file://`` URL), an fsspec URL such as ``s3://bucket/prefix`` (fsspec and the protocol's
package, e.g. s3fs, installed; credentials and endpoint from the usual environment, e.g.
``AWS_ENDPOINT_URL``), or a Hugging Face dataset repo ``hf://datasets/ORG/NAME[@revision]``,
read through ``huggingface_hub`` at one resolved commit (:mod:`schemas.transfer.hub_source`).

Everything the source says is untrusted: the manifest is validated before any file moves,
every path must stay inside the target folder (no links, no ``..``, no absolute paths), no
file may grow past the size the manifest gives it, and every file is checked against its
SHA-256 before it takes its final name. Files arrive as ``<folder>/.<name>.part`` (a hidden
name no manifest entry can have, see :func:`part_path`) and an interrupted download resumes
from there with an HTTP ``Range`` request. A transfer that stalls (no byte for
``stall_timeout_s``) or trickles (less than ``min_rate`` bytes/s over ``rate_window_s``) ends
with a clear error, its bytes kept for the next try. The local ``manifest.json`` is written
last, once every file is verified and still in place, so a folder holding a manifest holds a
complete, verified download.

HTTP(S) and folder sources use only the standard library and :mod:`schemas.manifest` (tqdm for
a progress bar when it is installed); ``hf://`` needs ``huggingface_hub`` and other URLs
``fsspec``, imported only when such a source is opened.
"""

from __future__ import annotations

import argparse
import hashlib
import http.client
import os
import re
import shutil
import stat
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Protocol

from schemas.cli import ALL_SPLITS, ArgumentParser, add_quiet_argument, add_split_argument
from schemas.errors import ConfigError, WarehouseSTLError
from schemas.locks import folder_lock
from schemas.manifest import (
    MANIFEST_NAME,
    FileEntry,
    Manifest,
    ManifestError,
    load_manifest,
    loads_manifest,
    resolve_inside,
    safe_relative_path,
    save_manifest,
    sha256_file,
)
from schemas.splits import SPLIT_NAMES

#: Where the v1 corpus is to be published on the Hugging Face Hub; nothing is there yet.
DEFAULT_SOURCE = "hf://datasets/warehouse-stl/warehouse-stl-v1"
#: Said when the default source cannot be read: what it is, and how to name another.
DEFAULT_SOURCE_HINT = (
    f"the corpus is not published at the default source {DEFAULT_SOURCE} yet: name a source, "
    "e.g. datagen download FOLDER (a published folder, an http(s):// or s3:// URL, or "
    "hf://datasets/ORG/NAME)"
)
HF_DEFAULT_ENDPOINT = "https://huggingface.co"
PART_SUFFIX = ".part"
MAX_MANIFEST_BYTES = 64 << 20  # a manifest larger than this is refused unread
#: Seconds without a byte after which a transfer is given up (and resumed by the next try).
STALL_TIMEOUT_S = 60.0
#: Slowest transfer kept going, in bytes/s averaged over :data:`RATE_WINDOW_S` seconds.
MIN_RATE = 1024.0
RATE_WINDOW_S = 30.0
#: Seconds a whole download goes on while file after file is too slow or stalls (no file
#: completing meanwhile) before it gives up, every partial file kept for a resume.
STALL_BUDGET_S = 300.0
_CHUNK = 1 << 20
_HF_SOURCE = re.compile(
    r"^hf://datasets/(?P<repo>[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*)"
    r"(?:@(?P<revision>[^\s@]+))?/?$"
)
# HTTP statuses worth another try; any other 4xx is final for that file.
_TRANSIENT_STATUS = frozenset({408, 425, 429, 500, 502, 503, 504})
_USER_AGENT = "warehouse-stl-download/1"
# Protocols fsspec knows that make no sense as a corpus source.
_REFUSED_PROTOCOLS = frozenset({"ftp", "sftp", "ssh", "git", "github", "zip", "tar", "data"})
_FSSPEC_HINT_PROTOCOLS = frozenset({"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "memory"})


class DownloadError(WarehouseSTLError, OSError):
    """A download could not complete; ``failures`` maps each failed path to its reason."""

    def __init__(
        self,
        message: str,
        failures: dict[str, str] | None = None,
        report: DownloadReport | None = None,
    ) -> None:
        super().__init__(message)
        self.failures = dict(failures or {})
        self.report = report

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class DownloadReport:
    """What one :func:`download` call did."""

    source: str  # the source as given
    target: Path  # the local corpus folder
    files: int = 0  # files in the selection (requested splits plus corpus-level files)
    downloaded: int = 0  # files transferred and verified in this run
    skipped: int = 0  # files already present with the right size and SHA-256
    resumed: int = 0  # files continued from an earlier ``.part``
    bytes_total: int = 0  # size of the selection according to the manifest
    bytes_transferred: int = 0  # bytes received from the source in this run
    failed: dict[str, str] = field(default_factory=dict)  # path -> reason, for failed files
    manifest_written: bool = False  # the local manifest.json was written (download complete)
    seconds: float = 0.0  # wall time of the call

    def summary(self) -> str:
        """One line for people."""
        mib = self.bytes_transferred / (1 << 20)
        line = (
            f"{self.files} files in {self.target}: {self.downloaded} downloaded "
            f"({mib:.1f} MiB), {self.skipped} already present, {len(self.failed)} failed "
            f"in {self.seconds:.1f} s"
        )
        return line if not self.resumed else f"{line}, {self.resumed} resumed"


class _Fetch(Protocol):
    """An open response: the body from ``start`` on, and the full length when it is known."""

    start: int
    length: int | None

    def read(self, n: int) -> bytes: ...


class _Source(Protocol):
    description: str

    def read_manifest(self) -> bytes: ...

    def open(self, path: str, offset: int) -> AbstractContextManager[_Fetch]: ...


class _SlowWatch:
    """How long a download has gone without a file completing while tries end too slow.

    Shared by the workers of one download: a stalled or trickling try starts the clock (from
    the start of that try), a completed file stops it; once it has run ``budget_s`` the
    download gives up on every file not yet complete.
    """

    def __init__(self, budget_s: float) -> None:
        self.budget_s = budget_s
        self._since: float | None = None
        self._lock = threading.Lock()

    def slow(self, try_started: float) -> None:
        with self._lock:
            if self._since is None:
                self._since = try_started

    def completed(self) -> None:
        with self._lock:
            self._since = None

    def exhausted(self) -> bool:
        with self._lock:
            return self._since is not None and time.monotonic() - self._since >= self.budget_s


class _PermanentError(Exception):
    """A failure another try cannot fix (404, oversize, refused path)."""


class _TransientError(Exception):
    """A failure worth another try (cut connection, 5xx, checksum mismatch)."""


class _SlowTransfer(_TransientError):
    """A try that stalled or trickled: the source too slow (counted by :class:`_SlowWatch`)."""


# --------------------------------------------------------------------------- sources


@dataclass
class _HttpFetch:
    response: http.client.HTTPResponse
    start: int
    length: int | None

    def read(self, n: int) -> bytes:
        # At most one receive: what arrived before a stall or a reset is never lost in a
        # half-filled buffer.
        try:
            return self.response.read1(n)
        except http.client.IncompleteRead as exc:
            # Keep what did arrive; the short length is noticed by the caller.
            return bytes(exc.partial)


class _HttpRedirect(urllib.request.HTTPRedirectHandler):
    """Follows redirects to HTTP(S) URLs only."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):  # type: ignore[override]
        scheme = urllib.parse.urlsplit(urllib.parse.urljoin(req.full_url, newurl)).scheme
        if scheme not in ("http", "https"):
            raise _PermanentError(f"refusing a redirect to {scheme or 'no'} scheme: {newurl!r}")
        return super().redirect_request(req, fp, code, msg, headers, newurl)


@dataclass(frozen=True)
class _Pace:
    """How slow a transfer may be before it is given up."""

    stall_timeout_s: float = STALL_TIMEOUT_S  # longest wait for any byte
    min_rate: float = MIN_RATE  # bytes/s, averaged over rate_window_s
    rate_window_s: float = RATE_WINDOW_S


class _RateCheck:
    """Raises ``_TransientError`` once a transfer has averaged less than the pace's minimum
    rate over a whole window."""

    def __init__(self, pace: _Pace, what: str) -> None:
        self.pace = pace
        self.what = what
        self.start = time.monotonic()
        self.bytes = 0

    def add(self, n: int, kept: int) -> None:
        self.bytes += n
        now = time.monotonic()
        elapsed = now - self.start
        if elapsed < self.pace.rate_window_s:
            return
        if self.bytes < self.pace.min_rate * elapsed:
            raise _SlowTransfer(
                f"{self.what}: too slow ({self.bytes} bytes in {elapsed:.1f} s, the minimum is "
                f"{self.pace.min_rate:g} bytes/s); {kept} bytes kept to resume from"
            )
        self.start, self.bytes = now, 0


class _HttpSource:
    def __init__(self, base: str, description: str, pace: _Pace | None = None) -> None:
        self.base = base.rstrip("/")
        self.description = description
        self.pace = pace or _Pace()
        self._opener = urllib.request.build_opener(_HttpRedirect)

    def _request(self, path: str, offset: int = 0) -> http.client.HTTPResponse:
        url = f"{self.base}/{urllib.parse.quote(path)}"
        req = urllib.request.Request(url, headers={"User-Agent": _USER_AGENT})
        if offset:
            req.add_header("Range", f"bytes={offset}-")
        try:
            return self._opener.open(req, timeout=self.pace.stall_timeout_s)
        except urllib.error.HTTPError as exc:
            exc.close()
            if exc.code == 416:
                raise _RangeNotSatisfiable() from None
            kind = _TransientError if exc.code in _TRANSIENT_STATUS else _PermanentError
            raise kind(f"HTTP {exc.code} {exc.reason} for {url}") from None
        except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
            reason = getattr(exc, "reason", exc)
            raise _TransientError(f"cannot reach {url}: {reason}") from None

    def read_manifest(self) -> bytes:
        with self._request(MANIFEST_NAME) as resp:
            check = _RateCheck(self.pace, MANIFEST_NAME)
            data = bytearray()
            try:
                while len(data) <= MAX_MANIFEST_BYTES:
                    block = resp.read1(min(_CHUNK, MAX_MANIFEST_BYTES + 1 - len(data)))
                    if not block:
                        break
                    data += block
                    check.add(len(block), 0)
            except (OSError, http.client.HTTPException) as exc:
                raise _TransientError(f"{MANIFEST_NAME}: transfer interrupted ({exc})") from None
            if getattr(resp, "length", None):  # bytes the server announced and never sent
                raise _TransientError(
                    f"{MANIFEST_NAME}: connection ended {resp.length} bytes early"
                )
        if len(data) > MAX_MANIFEST_BYTES:
            raise ManifestError(f"remote manifest is larger than {MAX_MANIFEST_BYTES} bytes")
        return bytes(data)

    @contextmanager
    def open(self, path: str, offset: int) -> Iterator[_Fetch]:
        resp = self._request(path, offset)
        try:
            start = 0
            if resp.status == 206:
                start = _content_range_start(resp.headers.get("Content-Range"))
            elif resp.status != 200:
                raise _TransientError(f"unexpected HTTP {resp.status} for {path}")
            length = resp.headers.get("Content-Length")
            total = start + int(length) if length and length.isdigit() else None
            yield _HttpFetch(resp, start, total)
        finally:
            resp.close()


class _RangeNotSatisfiable(Exception):
    """The server refused the resume offset (HTTP 416): start the file again."""


def _content_range_start(value: str | None) -> int:
    match = re.match(r"^bytes (\d+)-\d+/(?:\d+|\*)$", value or "")
    if not match:
        raise _TransientError(f"partial response without a valid Content-Range ({value!r})")
    return int(match.group(1))


@dataclass
class _FileFetch:
    fh: BinaryIO
    start: int
    length: int | None

    def read(self, n: int) -> bytes:
        return self.fh.read(n)


class _LocalSource:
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
    def open(self, path: str, offset: int) -> Iterator[_Fetch]:
        try:
            local = resolve_inside(self.root, path)
        except ManifestError as exc:
            raise _PermanentError(str(exc)) from None
        try:
            fh = open(local, "rb")  # noqa: SIM115 - closed below, after the caller's reads
        except FileNotFoundError:
            raise _PermanentError(f"{path} is missing from {self.root}") from None
        with fh:
            size = os.fstat(fh.fileno()).st_size
            start = min(offset, size)
            fh.seek(start)
            yield _FileFetch(fh, start, size)


@dataclass
class _FsspecFetch:
    fh: Any
    start: int
    length: int | None

    def read(self, n: int) -> bytes:
        try:
            return self.fh.read(n)
        except OSError:
            raise
        except Exception as exc:  # a store client's own errors (botocore, aiohttp, …)
            raise ConnectionError(f"{type(exc).__name__}: {exc}") from None


class _FsspecSource:
    """A corpus under an fsspec URL (``s3://bucket/prefix``, ``gs://…``, ``memory://…``)."""

    def __init__(self, url: str, description: str) -> None:
        try:
            import fsspec
        except ImportError:
            raise DownloadError(
                f"{url}: fsspec URLs need fsspec (and the protocol's package, e.g. s3fs): "
                "pip install 'warehouse-stl[publish]'"
            ) from None
        try:
            self.fs, base = fsspec.core.url_to_fs(url)
        except (ValueError, ImportError) as exc:
            raise DownloadError(f"cannot open {url}: {exc}") from None
        self.base = base.rstrip("/")
        self.description = description

    def _remote(self, path: str) -> str:
        try:
            safe_relative_path(path)
        except ManifestError as exc:
            raise _PermanentError(str(exc)) from None
        return f"{self.base}/{path}"

    def _info(self, path: str) -> dict[str, Any]:
        try:
            info = self.fs.info(path)
        except FileNotFoundError:
            raise _PermanentError(f"{path} is missing from {self.description}") from None
        except PermissionError as exc:
            raise _PermanentError(f"{path}: access denied by {self.description} ({exc})") from None
        except Exception as exc:  # OSError or a store client's own errors
            raise _TransientError(f"cannot reach {self.description}: {exc}") from None
        if info.get("type") != "file":
            raise _PermanentError(f"{path} is not a file in {self.description}")
        return info

    def read_manifest(self) -> bytes:
        remote = self._remote(MANIFEST_NAME)
        size = self._info(remote).get("size")
        if isinstance(size, int) and size > MAX_MANIFEST_BYTES:
            raise ManifestError(f"remote manifest is larger than {MAX_MANIFEST_BYTES} bytes")
        try:
            with self.fs.open(remote, "rb") as fh:
                data = fh.read(MAX_MANIFEST_BYTES + 1)
        except Exception as exc:  # OSError or a store client's own errors
            raise _TransientError(f"{MANIFEST_NAME}: transfer interrupted ({exc})") from None
        if len(data) > MAX_MANIFEST_BYTES:
            raise ManifestError(f"remote manifest is larger than {MAX_MANIFEST_BYTES} bytes")
        return bytes(data)

    @contextmanager
    def open(self, path: str, offset: int) -> Iterator[_Fetch]:
        remote = self._remote(path)
        size = self._info(remote).get("size")
        length = size if isinstance(size, int) else None
        try:
            fh = self.fs.open(remote, "rb", block_size=_CHUNK)
        except FileNotFoundError:
            raise _PermanentError(f"{path} is missing from {self.description}") from None
        except Exception as exc:  # OSError or a store client's own errors
            raise _TransientError(f"cannot open {path} on {self.description}: {exc}") from None
        with fh:
            start = min(offset, length) if length is not None else offset
            fh.seek(start)
            yield _FsspecFetch(fh, start, length)


def resolve_source(source: str) -> tuple[str, dict[str, str]]:
    """The HTTP base URL, local folder or fsspec URL a source names, and the headers to send.

    ``hf://datasets/ORG/NAME[@revision]`` maps to
    ``{HF_ENDPOINT}/datasets/ORG/NAME/resolve/{revision}`` for display only: such sources are
    read through ``huggingface_hub``, which sends the token itself.
    """
    if source.startswith("hf://"):
        repo, revision = _parse_hf_source(source)
        endpoint = os.environ.get("HF_ENDPOINT", "").strip() or HF_DEFAULT_ENDPOINT
        quoted = urllib.parse.quote(revision or "main", safe="")
        return f"{endpoint.rstrip('/')}/datasets/{repo}/resolve/{quoted}", {}
    if source.startswith(("http://", "https://")):
        return source.rstrip("/"), {}
    if source.startswith("file://"):
        parsed = urllib.parse.urlsplit(source)
        if parsed.netloc not in ("", "localhost"):
            raise DownloadError(f"file:// source must name a local path: {source!r}")
        return urllib.parse.unquote(parsed.path), {}
    if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", source):
        protocol = source.split("://", 1)[0]
        if not _known_fsspec_protocol(protocol):
            raise DownloadError(
                f"unsupported source {source!r} (use an http(s):// URL, a folder, file://, "
                "hf://datasets/ORG/NAME or an fsspec URL such as s3://bucket/prefix)"
            )
        return source.rstrip("/"), {}
    return source, {}


def match_hf_url(url: str) -> tuple[str, str | None] | None:
    """``hf://datasets/ORG/NAME[@revision]`` -> (``ORG/NAME``, revision or None); None for
    any other text."""
    match = _HF_SOURCE.match(url)
    return None if match is None else (match.group("repo"), match.group("revision"))


def _parse_hf_source(source: str) -> tuple[str, str | None]:
    parsed = match_hf_url(source)
    if parsed is None:
        raise DownloadError(
            f"bad Hugging Face source {source!r} (expected hf://datasets/ORG/NAME[@revision])"
        )
    return parsed


def _known_fsspec_protocol(protocol: str) -> bool:
    """Whether fsspec (when installed) knows ``protocol``; ``ftp`` and the like are refused."""
    if protocol in _REFUSED_PROTOCOLS:
        return False
    try:
        from fsspec.registry import known_implementations, registry
    except ImportError:
        return protocol in _FSSPEC_HINT_PROTOCOLS  # opened later, with the install hint
    return protocol in known_implementations or protocol in registry


def _open_source(source: str, pace: _Pace | None = None) -> _Source:
    base, _ = resolve_source(source)
    if source.startswith("hf://"):
        from schemas.transfer.hub_source import HubSource

        return HubSource(*_parse_hf_source(source), source)
    if base.startswith(("http://", "https://")):
        return _HttpSource(base, source, pace)
    if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", base):
        return _FsspecSource(base, source)
    root = Path(base).expanduser()
    if not root.is_dir():
        raise DownloadError(f"source folder {root} does not exist")
    return _LocalSource(root.resolve(), source)


# --------------------------------------------------------------------------- download


def byte_bar(total: int, desc: str) -> Any:
    """A tqdm bar labelled ``desc`` that counts bytes and shows them in MiB, as the summary
    lines do; None when tqdm is not installed."""
    try:
        from tqdm.auto import tqdm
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


class _Progress:
    """A thread-safe byte counter with an optional tqdm bar."""

    def __init__(self, total: int, enabled: bool) -> None:
        self._lock = threading.Lock()
        self.transferred = 0
        self._bar: Any = None
        if enabled:
            self._bar = byte_bar(total, "download")

    def advance(self, n: int, *, transferred: bool) -> None:
        with self._lock:
            if transferred:
                self.transferred += n
            if self._bar is not None:
                self._bar.update(n)

    def add_transferred(self, n: int) -> None:
        """Count ``n`` bytes received elsewhere (the bar already moved for them)."""
        with self._lock:
            self.transferred += n

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def part_path(target: Path) -> Path:
    """Where the bytes of ``target`` arrive before they are verified: ``.<name>.part`` in the
    same folder. Manifest paths never have a hidden segment, so no entry can name it."""
    return target.with_name(f".{target.name}{PART_SUFFIX}")


# (size, mtime_ns, inode) of a file when it was verified
_Identity = tuple[int, int, int]


def _identity(path: Path) -> _Identity:
    st = path.lstat()
    return (st.st_size, st.st_mtime_ns, st.st_ino)


def _verified(path: Path, entry: FileEntry) -> _Identity | None:
    """The identity of ``path`` when it is a regular file with the entry's size and SHA-256."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return None
    if not stat.S_ISREG(st.st_mode) or st.st_size != entry.bytes:
        return None
    if sha256_file(path) != entry.sha256:
        return None
    ident = _identity(path)
    return ident if ident == (st.st_size, st.st_mtime_ns, st.st_ino) else None


def _open_part(part: Path, *, append: bool) -> BinaryIO:
    """Open a ``.part`` file without following a link planted at its name."""
    if part.is_symlink():
        raise _PermanentError(f"refusing to write through a link: {part}")
    flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
    flags |= os.O_APPEND if append else os.O_TRUNC
    return os.fdopen(os.open(part, flags, 0o644), "ab" if append else "wb")


def _hash_prefix(part: Path) -> tuple[Any, int]:
    """A running SHA-256 over an existing part, and its size."""
    digest = hashlib.sha256()
    size = 0
    with open(part, "rb") as fh:
        while block := fh.read(_CHUNK):
            digest.update(block)
            size += len(block)
    return digest, size


def _transfer_once(
    src: _Source, entry: FileEntry, target: Path, progress: _Progress, pace: _Pace
) -> tuple[bool, int, _Identity]:
    """One try at fetching ``entry`` into ``target``: (resumed, bytes received, identity of
    the verified file).

    Raises ``_TransientError`` when another try may succeed, ``_PermanentError`` otherwise.
    """
    part = part_path(target)
    if part.is_symlink():
        raise _PermanentError(f"refusing to write through a link: {part}")
    offset = part.stat().st_size if part.exists() else 0
    if offset >= entry.bytes and offset:
        # A complete part from an earlier run (stopped before its rename): check it here.
        if offset == entry.bytes and sha256_file(part) == entry.sha256:
            ident = _identity(part)
            os.replace(part, target)
            return True, 0, ident
        part.unlink()
        offset = 0
    received = 0
    size = offset
    try:
        with src.open(entry.path, offset) as fetch:
            if fetch.start != offset:
                # The source ignored or changed the range: start the file over.
                offset = 0
                if fetch.start != 0:
                    raise _TransientError(f"{entry.path}: source resumed at the wrong offset")
            if fetch.length is not None and fetch.length > entry.bytes:
                raise _PermanentError(
                    f"{entry.path}: larger than manifest ({fetch.length} > {entry.bytes} bytes)"
                )
            if offset:
                digest, offset = _hash_prefix(part)
            else:
                digest = hashlib.sha256()
            size = offset
            check = _RateCheck(pace, entry.path)
            with _open_part(part, append=bool(offset)) as out:
                try:
                    while True:
                        # Ask for one byte past the manifest size to notice an oversize body.
                        block = fetch.read(min(_CHUNK, entry.bytes - size + 1))
                        if not block:
                            break
                        if size + len(block) > entry.bytes:
                            raise _PermanentError(
                                f"{entry.path}: larger than manifest (more than {entry.bytes} "
                                "bytes)"
                            )
                        out.write(block)
                        digest.update(block)
                        size += len(block)
                        received += len(block)
                        progress.advance(len(block), transferred=True)
                        check.add(len(block), size)
                finally:
                    # What arrived stays for the next try, even when this one stalled.
                    out.flush()
                    os.fsync(out.fileno())
    except _RangeNotSatisfiable:
        part.unlink(missing_ok=True)
        raise _TransientError(f"{entry.path}: server refused to resume; starting over") from None
    except _PermanentError:
        part.unlink(missing_ok=True)
        raise
    except TimeoutError:
        raise _SlowTransfer(
            f"{entry.path}: stalled (no data for {pace.stall_timeout_s:g} s); {size} bytes kept "
            "to resume from"
        ) from None
    except (OSError, http.client.HTTPException) as exc:
        raise _TransientError(
            f"{entry.path}: transfer interrupted ({exc}); {size} bytes kept to resume from"
        ) from None
    if size < entry.bytes:
        raise _TransientError(f"{entry.path}: connection ended at {size} of {entry.bytes} bytes")
    if digest.hexdigest() != entry.sha256:
        part.unlink(missing_ok=True)
        raise _TransientError(f"{entry.path}: sha256 mismatch (corrupted on the source?)")
    ident = _identity(part)
    os.replace(part, target)
    return offset > 0, received, ident


def _fetch_file(
    src: _Source,
    entry: FileEntry,
    target: Path,
    retries: int,
    backoff_s: float,
    progress: _Progress,
    pace: _Pace,
    watch: _SlowWatch,
) -> tuple[str, bool, int, _Identity]:
    """Fetch one file with retries: ("skipped" | "downloaded", resumed, bytes received,
    identity of the verified file). No try starts once ``watch`` says the source has been
    too slow for the whole download's budget."""
    ident = _verified(target, entry)
    if ident is not None:
        progress.advance(entry.bytes, transferred=False)
        return "skipped", False, 0, ident
    target.parent.mkdir(parents=True, exist_ok=True)
    place = getattr(src, "place", None)  # sources with a local copy of the file (the Hub's cache)
    last = ""
    for attempt in range(retries + 1):
        if watch.exhausted():
            kept = part_path(target)
            size = kept.stat().st_size if kept.is_file() else 0
            raise DownloadError(
                (last or f"{entry.path}: not tried") + f" (given up: the source stayed too slow; "
                f"{size} bytes kept)"
            )
        if attempt:
            time.sleep(backoff_s * 2 ** (attempt - 1))
        started = time.monotonic()
        try:
            placed = place(entry, target) if place is not None else None
            if placed is not None:
                ident, received = placed
                progress.advance(entry.bytes, transferred=False)
                progress.add_transferred(received)
                watch.completed()
                return "downloaded", False, received, ident
            resumed, received, ident = _transfer_once(src, entry, target, progress, pace)
        except _SlowTransfer as exc:
            watch.slow(started)
            last = str(exc)
            continue
        except _TransientError as exc:
            last = str(exc)
            continue
        except _PermanentError as exc:
            raise DownloadError(str(exc)) from None
        watch.completed()
        return "downloaded", resumed, received, ident
    raise DownloadError(f"{last} (after {retries + 1} tries)")


def _selection(manifest: Manifest, splits: Sequence[str], models: bool) -> list[FileEntry]:
    """Entries of ``splits`` plus the corpus-level files (those without a split), the
    reference models' checkpoints only when ``models``."""
    wanted = set(splits)
    checkpoints = manifest.model_paths
    return [
        e
        for e in manifest.files
        if e.split in wanted or (not e.split and (models or e.path not in checkpoints))
    ]


def _local_selection(to: Path) -> tuple[set[str], bool]:
    """Splits a previous complete download into ``to`` holds, and whether it holds models
    (nothing when there is none)."""
    try:
        local = load_manifest(to)
    except (ManifestError, OSError):
        return set(), False
    return set(local.splits), bool(local.models)


def download(
    source: str = DEFAULT_SOURCE,
    to: str | os.PathLike[str] = "warehouse-stl-v1",
    splits: Sequence[str] | None = None,
    workers: int = 4,
    retries: int = 3,
    progress: bool = True,
    *,
    models: bool = False,
    backoff_s: float = 0.5,
    stall_timeout_s: float = STALL_TIMEOUT_S,
    min_rate: float = MIN_RATE,
    rate_window_s: float = RATE_WINDOW_S,
    stall_budget_s: float = STALL_BUDGET_S,
) -> DownloadReport:
    """Download (or complete, or check) a corpus from ``source`` into the folder ``to``.

    ``splits`` picks splits (all when None); corpus-level files always come along, and
    splits an earlier download put in ``to`` are kept listed and checked. The reference
    models' checkpoints (``models/<name>/best.pt``, files of no split) come with a download
    of everything, and with a download of some splits only when ``models`` is true (or an
    earlier download put them in ``to``): ``splits=[], models=True`` fetches the models
    alone. Files already present and intact are skipped. A transfer that waits
    ``stall_timeout_s`` for a byte, or averages less than ``min_rate`` bytes/s over
    ``rate_window_s``, is ended and tried again from where it stopped (``retries`` times).
    When file after file is that slow, the whole download gives up after ``stall_budget_s``
    seconds without a file completing, every partial file kept for the next run to resume.
    The local manifest is written only once every file is verified and still the file that
    was verified. The folder ``to`` is locked for the run
    (:func:`schemas.locks.folder_lock`): a second download into it is refused.

    Raises:
        ManifestError: an unsafe manifest or an unknown split (before anything is written).
        DownloadError: ``models`` asked of a source that ships none (before anything is
            written), or naming every file that could not be fetched, after all others
            completed (no local manifest is written then).
    """
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if retries < 0:
        raise ConfigError(f"retries must be >= 0, got {retries}")
    if not (stall_timeout_s > 0 and min_rate >= 0 and rate_window_s > 0 and stall_budget_s > 0):
        raise ConfigError(
            "stall_timeout_s, rate_window_s and stall_budget_s must be > 0 and min_rate >= 0"
        )
    pace = _Pace(float(stall_timeout_s), float(min_rate), float(rate_window_s))
    started = time.monotonic()
    target = Path(to).expanduser()
    try:
        src = _open_source(source, pace)
        manifest = _read_remote_manifest(src, retries, backoff_s)
    except DownloadError as exc:
        if source != DEFAULT_SOURCE:
            raise
        raise DownloadError(f"{exc}; {DEFAULT_SOURCE_HINT}", exc.failures, exc.report) from None
    if splits is not None:  # the unknown splits a user asked for, before anything is made
        manifest.select([splits] if isinstance(splits, str) else list(splits))
        if models and not manifest.models:
            raise DownloadError(f"{src.description} ships no reference models (--models)")
    with folder_lock(target, "datagen download"):
        return _download_locked(
            source,
            src,
            manifest,
            target,
            splits,
            models,
            workers,
            retries,
            progress,
            backoff_s,
            pace,
            _SlowWatch(float(stall_budget_s)),
            started,
        )


def _download_locked(
    source: str,
    src: _Source,
    manifest: Manifest,
    target: Path,
    splits: Sequence[str] | None,
    models: bool,
    workers: int,
    retries: int,
    progress: bool,
    backoff_s: float,
    pace: _Pace,
    watch: _SlowWatch,
    started: float,
) -> DownloadReport:
    if splits is None:
        entries = list(manifest.files)
    else:
        requested = [splits] if isinstance(splits, str) else list(splits)
        manifest.select(requested)  # names the unknown splits the user asked for
        kept, had_models = _local_selection(target)
        kept &= set(manifest.splits)
        entries = _selection(manifest, sorted(set(requested) | kept), models or had_models)

    target.mkdir(parents=True, exist_ok=True)
    # Every destination is checked before the first byte moves.
    destinations = {e.path: resolve_inside(target, e.path) for e in entries}
    report = DownloadReport(
        source=source,
        target=target,
        files=len(entries),
        bytes_total=sum(e.bytes for e in entries),
    )
    _check_free_space(target, entries, destinations)
    if progress:
        print(_size_line(src.description, target, entries, destinations), file=sys.stderr)

    bar = _Progress(report.bytes_total, progress)
    verified: dict[str, tuple[_Identity, str]] = {}
    try:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            futures = {
                pool.submit(
                    _fetch_file,
                    src,
                    e,
                    destinations[e.path],
                    retries,
                    backoff_s,
                    bar,
                    pace,
                    watch,
                ): e
                for e in entries
            }
            for future in as_completed(futures):
                entry = futures[future]
                try:
                    outcome, resumed, _, ident = future.result()
                except (DownloadError, OSError) as exc:
                    report.failed[entry.path] = str(exc)
                    continue
                verified[entry.path] = (ident, outcome)
                if outcome == "skipped":
                    report.skipped += 1
                else:
                    report.downloaded += 1
                    report.resumed += int(resumed)
    finally:
        bar.close()
    # Nothing may have replaced a verified file since (another entry, another process).
    for path, (ident, outcome) in verified.items():
        try:
            now: _Identity | None = _identity(destinations[path])
        except OSError:
            now = None
        if now != ident:
            report.failed[path] = f"{path}: changed after it was verified"
            if outcome == "skipped":
                report.skipped -= 1
            else:
                report.downloaded -= 1
    report.bytes_transferred = bar.transferred
    report.seconds = time.monotonic() - started
    if report.failed:
        names = sorted(report.failed)
        shown = "; ".join(_named(p, report.failed[p]) for p in names[:5])
        more = f" (and {len(names) - 5} more)" if len(names) > 5 else ""
        slow = (
            f"{src.description} stayed too slow for {watch.budget_s:g} s, so the download "
            "gave up; the partial files are kept: run the same command again to resume. "
            if watch.exhausted()
            else ""
        )
        raise DownloadError(
            f"{slow}{len(names)} of {len(entries)} file(s) failed from {src.description}: "
            f"{shown}{more}",
            report.failed,
            report,
        )
    save_manifest(target, manifest.with_files(entries))
    report.manifest_written = True
    report.seconds = time.monotonic() - started
    return report


def _named(path: str, reason: str) -> str:
    """``path: reason``, naming the file once when the reason starts with its name."""
    return reason if reason.startswith(f"{path}:") else f"{path}: {reason}"


def _read_remote_manifest(src: _Source, retries: int, backoff_s: float) -> Manifest:
    last = ""
    for attempt in range(retries + 1):
        if attempt:
            time.sleep(backoff_s * 2 ** (attempt - 1))
        try:
            return loads_manifest(src.read_manifest())
        except _TransientError as exc:
            last = str(exc)
        except (_PermanentError, _RangeNotSatisfiable) as exc:
            raise DownloadError(f"cannot read the manifest of {src.description}: {exc}") from None
    raise DownloadError(f"cannot read the manifest of {src.description}: {last}")


def _size_line(
    description: str, target: Path, entries: list[FileEntry], dest: dict[str, Path]
) -> str:
    """One line before a download starts: files, bytes, and what is already there (a file
    of the listed size, checked before it is kept)."""
    present = [
        e
        for e in entries
        if dest[e.path].is_file()
        and not dest[e.path].is_symlink()
        and dest[e.path].stat().st_size == e.bytes
    ]
    total = sum(e.bytes for e in entries)
    have = sum(e.bytes for e in present)
    return (
        f"{len(entries)} files ({_size(total)}) from {description} into {target}: "
        f"{len(present)} already present ({_size(have)}, checked before they are kept), "
        f"{_size(total - have)} to fetch"
    )


def _size(n: int) -> str:
    """``16.4 GiB``, ``310.2 MiB``: bytes in the unit of the summaries."""
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def _check_free_space(target: Path, entries: list[FileEntry], dest: dict[str, Path]) -> None:
    """Refuse to start when the bytes still to come do not fit: a file present with its size
    needs nothing more, a ``.part`` being resumed only what it lacks."""
    needed = 0
    for e in entries:
        path = dest[e.path]
        if path.is_file() and not path.is_symlink() and path.stat().st_size == e.bytes:
            continue
        part = part_path(path)
        have = part.stat().st_size if part.is_file() and not part.is_symlink() else 0
        needed += e.bytes - have if have <= e.bytes else e.bytes
    free = shutil.disk_usage(target).free
    if needed > free:
        raise DownloadError(
            f"not enough free space in {target}: need {needed / 2**30:.2f} GiB, "
            f"have {free / 2**30:.2f} GiB"
        )


def default_target(source: str) -> str:
    """The folder name a download of ``source`` goes to by default: the last segment of its
    path (the repository of ``hf://``), never a URL's host and port (a URL without a path
    gives ``warehouse-stl``)."""
    base = source.split("@", 1)[0] if source.startswith("hf://") else source
    parsed = urllib.parse.urlsplit(base)
    if parsed.scheme in ("http", "https"):
        base = urllib.parse.unquote(parsed.path)
    name = base.rstrip("/").rsplit("/", 1)[-1]
    return name if name and name not in (".", "..") else "warehouse-stl"


def add_download_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of a download command line: ``[SOURCE] --split --models --to --workers
    --retries --quiet`` (``datagen download`` and ``python -m loaders.download``); ``parser``
    is a :class:`schemas.cli.ArgumentParser`."""
    parser.add_argument(
        "source",
        nargs="?",
        default=DEFAULT_SOURCE,
        metavar="SOURCE",
        help="folder, http(s):// or s3:// URL, or hf://",
    )
    add_split_argument(
        parser,
        default=None,
        expand_all=False,
        help="splits to fetch: a comma list, repeatable, or all (default: all, and the "
        "reference models)",
    )
    parser.add_argument(
        "--models",
        action="store_true",
        help="also fetch the reference models' checkpoints (models/NAME/best.pt); alone, "
        "without --split: only them",
    )
    parser.add_argument(
        "--to",
        default=None,
        metavar="CORPUS",
        help="corpus folder to download into (default: the source's name)",
    )
    parser.add_argument("--workers", type=int, default=4, help="parallel transfers")
    parser.add_argument("--retries", type=int, default=3, help="tries per file after the first")
    add_quiet_argument(parser)
    if isinstance(parser, ArgumentParser):
        parser.add_check(_source_is_not_a_split)


def _source_is_not_a_split(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse ``--split a b``: the second name would be read as the source."""
    if args.source in (*SPLIT_NAMES, ALL_SPLITS) and not Path(args.source).exists():
        parser.error(
            f"SOURCE {args.source!r} is a split name, not a folder or URL; name several "
            "splits as --split a,b or --split a --split b"
        )


def run_download(args: argparse.Namespace) -> int:
    """Download (or complete) a published corpus from parsed :func:`add_download_arguments`
    and print a summary line; the exit status."""
    splits = args.splits if args.splits is not None or not args.models else []
    if splits is not None and ALL_SPLITS in splits:
        splits = None
    report = download(
        args.source,
        args.to or default_target(args.source),
        splits=splits,
        workers=args.workers,
        retries=args.retries,
        progress=not args.quiet,
        models=args.models,
    )
    print(report.summary())
    return 0


__all__ = [
    "DEFAULT_SOURCE",
    "DEFAULT_SOURCE_HINT",
    "HF_DEFAULT_ENDPOINT",
    "MIN_RATE",
    "PART_SUFFIX",
    "RATE_WINDOW_S",
    "STALL_BUDGET_S",
    "STALL_TIMEOUT_S",
    "DownloadError",
    "DownloadReport",
    "add_download_arguments",
    "byte_bar",
    "default_target",
    "download",
    "part_path",
    "resolve_source",
    "run_download",
]
