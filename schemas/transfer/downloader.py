"""The download of a corpus from any source: verified, resumable, parallel, and its command line.

Everything the source says is untrusted: the manifest is validated before any file moves,
every path must stay inside the target folder (no links, no ``..``, no absolute paths), no
file may grow past the size the manifest gives it, and every file is checked against its
SHA-256 before it takes its final name. Files arrive as ``<folder>/.<name>.part`` (a hidden
name no manifest entry can have, see :func:`~schemas.transfer.base.part_path`) and an
interrupted download resumes from there with an HTTP ``Range`` request. A transfer that stalls
(no byte for ``stall_timeout_s``) or trickles (less than ``min_rate`` bytes/s over
``rate_window_s``) ends with a clear error, its bytes kept for the next try. The local
``manifest.json`` is written last, once every file is verified and still in place, so a folder
holding a manifest holds a complete, verified download.
"""

from __future__ import annotations

import argparse
import hashlib
import http.client
import os
import shutil
import stat
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any, BinaryIO

from schemas.cli import ALL_SPLITS, ArgumentParser, add_quiet_argument, add_split_argument
from schemas.errors import ConfigError
from schemas.locks import folder_lock
from schemas.manifest import (
    FileEntry,
    Manifest,
    ManifestError,
    load_manifest,
    loads_manifest,
    resolve_inside,
    save_manifest,
    sha256_file,
)
from schemas.splits import SPLIT_NAMES
from schemas.transfer.base import (
    CHUNK,
    MIN_RATE,
    RATE_WINDOW_S,
    STALL_TIMEOUT_S,
    Identity,
    Pace,
    RateCheck,
    Source,
    byte_bar,
    identity,
    part_path,
)
from schemas.transfer.errors import (
    DownloadError,
    DownloadReport,
    PermanentError,
    RangeNotSatisfiable,
    SlowTransfer,
    TransientError,
)
from schemas.transfer.sources import open_source

#: Where the v1 corpus is to be published on the Hugging Face Hub; nothing is there yet.
DEFAULT_SOURCE = "hf://datasets/warehouse-stl/warehouse-stl-v1"
#: Said when the default source cannot be read: what it is, and how to name another.
DEFAULT_SOURCE_HINT = (
    f"the corpus is not published at the default source {DEFAULT_SOURCE} yet: name a source, "
    "e.g. datagen download FOLDER (a published folder, an http(s):// or s3:// URL, or "
    "hf://datasets/ORG/NAME)"
)
#: Seconds a whole download goes on while file after file is too slow or stalls (no file
#: completing meanwhile) before it gives up, every partial file kept for a resume.
STALL_BUDGET_S = 300.0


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


# --------------------------------------------------------------------------- download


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


def _verified(path: Path, entry: FileEntry) -> Identity | None:
    """The identity of ``path`` when it is a regular file with the entry's size and SHA-256."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return None
    if not stat.S_ISREG(st.st_mode) or st.st_size != entry.bytes:
        return None
    if sha256_file(path) != entry.sha256:
        return None
    ident = identity(path)
    return ident if ident == (st.st_size, st.st_mtime_ns, st.st_ino) else None


def _open_part(part: Path, *, append: bool) -> BinaryIO:
    """Open a ``.part`` file without following a link planted at its name."""
    if part.is_symlink():
        raise PermanentError(f"refusing to write through a link: {part}")
    flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
    flags |= os.O_APPEND if append else os.O_TRUNC
    return os.fdopen(os.open(part, flags, 0o644), "ab" if append else "wb")


def _hash_prefix(part: Path) -> tuple[Any, int]:
    """A running SHA-256 over an existing part, and its size."""
    digest = hashlib.sha256()
    size = 0
    with open(part, "rb") as fh:
        while block := fh.read(CHUNK):
            digest.update(block)
            size += len(block)
    return digest, size


def _transfer_once(
    src: Source, entry: FileEntry, target: Path, progress: _Progress, pace: Pace
) -> tuple[bool, int, Identity]:
    """One try at fetching ``entry`` into ``target``: (resumed, bytes received, identity of
    the verified file).

    Raises ``TransientError`` when another try may succeed, ``PermanentError`` otherwise.
    """
    part = part_path(target)
    if part.is_symlink():
        raise PermanentError(f"refusing to write through a link: {part}")
    offset = part.stat().st_size if part.exists() else 0
    if offset >= entry.bytes and offset:
        # A complete part from an earlier run (stopped before its rename): check it here.
        if offset == entry.bytes and sha256_file(part) == entry.sha256:
            ident = identity(part)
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
                    raise TransientError(f"{entry.path}: source resumed at the wrong offset")
            if fetch.length is not None and fetch.length > entry.bytes:
                raise PermanentError(
                    f"{entry.path}: larger than manifest ({fetch.length} > {entry.bytes} bytes)"
                )
            if offset:
                digest, offset = _hash_prefix(part)
            else:
                digest = hashlib.sha256()
            size = offset
            check = RateCheck(pace, entry.path)
            with _open_part(part, append=bool(offset)) as out:
                try:
                    while True:
                        # Ask for one byte past the manifest size to notice an oversize body.
                        block = fetch.read(min(CHUNK, entry.bytes - size + 1))
                        if not block:
                            break
                        if size + len(block) > entry.bytes:
                            raise PermanentError(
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
    except RangeNotSatisfiable:
        part.unlink(missing_ok=True)
        raise TransientError(f"{entry.path}: server refused to resume; starting over") from None
    except PermanentError:
        part.unlink(missing_ok=True)
        raise
    except TimeoutError:
        raise SlowTransfer(
            f"{entry.path}: stalled (no data for {pace.stall_timeout_s:g} s); {size} bytes kept "
            "to resume from"
        ) from None
    except (OSError, http.client.HTTPException) as exc:
        raise TransientError(
            f"{entry.path}: transfer interrupted ({exc}); {size} bytes kept to resume from"
        ) from None
    if size < entry.bytes:
        raise TransientError(f"{entry.path}: connection ended at {size} of {entry.bytes} bytes")
    if digest.hexdigest() != entry.sha256:
        part.unlink(missing_ok=True)
        raise TransientError(f"{entry.path}: sha256 mismatch (corrupted on the source?)")
    ident = identity(part)
    os.replace(part, target)
    return offset > 0, received, ident


def _fetch_file(
    src: Source,
    entry: FileEntry,
    target: Path,
    retries: int,
    backoff_s: float,
    progress: _Progress,
    pace: Pace,
    watch: _SlowWatch,
) -> tuple[str, bool, int, Identity]:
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
        except SlowTransfer as exc:
            watch.slow(started)
            last = str(exc)
            continue
        except TransientError as exc:
            last = str(exc)
            continue
        except PermanentError as exc:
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
    pace = Pace(float(stall_timeout_s), float(min_rate), float(rate_window_s))
    started = time.monotonic()
    target = Path(to).expanduser()
    try:
        src = open_source(source, pace)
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
    src: Source,
    manifest: Manifest,
    target: Path,
    splits: Sequence[str] | None,
    models: bool,
    workers: int,
    retries: int,
    progress: bool,
    backoff_s: float,
    pace: Pace,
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
    verified: dict[str, tuple[Identity, str]] = {}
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
            now: Identity | None = identity(destinations[path])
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


def _read_remote_manifest(src: Source, retries: int, backoff_s: float) -> Manifest:
    last = ""
    for attempt in range(retries + 1):
        if attempt:
            time.sleep(backoff_s * 2 ** (attempt - 1))
        try:
            return loads_manifest(src.read_manifest())
        except TransientError as exc:
            last = str(exc)
        except (PermanentError, RangeNotSatisfiable) as exc:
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
    "STALL_BUDGET_S",
    "add_download_arguments",
    "default_target",
    "download",
    "run_download",
]
