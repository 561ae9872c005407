"""Publish a list of files to a folder, a ``file://`` URL or an fsspec URL (``s3://``, …).

Files go up one by one under a temporary name and take their final name only when complete
(object stores make a put visible only once complete: there files go straight to their name);
files already at the target with the same content are skipped, so sending the same list again
finishes an interrupted publish. On S3 each object carries its SHA-256 as
``x-amz-meta-sha256``, so a rerun compares content, not only sizes. The files go in the order
given: the caller puts ``manifest.json`` last, so that a target that holds a manifest holds
the whole corpus. A folder that holds an earlier publish ends up holding exactly the files of
the list; the temporary files of an interrupted publish always go.

Hugging Face dataset repositories (``hf://``) go through :mod:`schemas.transfer.hub_publisher`.
"""

from __future__ import annotations

import base64
import hashlib
import os
import re
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from schemas.locks import LOCK_NAMES, folder_lock
from schemas.manifest import MANIFEST_NAME, resolve_inside, sha256_file
from schemas.transfer.base import CHUNK, byte_bar
from schemas.transfer.errors import PublishError
from schemas.transfer.sources import parse_hf_url

#: One file to publish: (path at the target, relative POSIX; local file; expected SHA-256 or
#: None to hash it).
PublishItem = tuple[str, Path, str | None]
# Object stores make a put visible only once complete, and "rename" there is a full copy.
_ATOMIC_PUT_PROTOCOLS = frozenset({"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "oci"})
_S3_PROTOCOLS = frozenset({"s3", "s3a"})
_SHA256_METADATA = "sha256"  # S3 user metadata key (x-amz-meta-sha256)
_TEMP_NAME = re.compile(
    r"^\..+\.[A-Za-z0-9_]+\.tmp$"
)  # tempfile.mkstemp(prefix=".NAME.", suffix=".tmp")


@dataclass
class PublishCounts:
    """What one publish sent (``files`` counts everything that was compared)."""

    files: int = 0  # files in the list
    uploaded: int = 0  # files sent in this run
    skipped: int = 0  # files already at the target with the same content
    bytes_uploaded: int = 0  # bytes sent in this run
    removed: list[str] = field(default_factory=list)  # stale files deleted at the target


def is_folder_target(to: str) -> bool:
    """Whether ``to`` names a local folder (a path or a ``file://`` URL)."""
    return to.startswith("file://") or "://" not in to


def check_target(corpus_root: str | os.PathLike[str], to: str) -> None:
    """Refuse a target that cannot take the corpus at ``corpus_root``, before anything is read.

    Args:
        corpus_root: The corpus folder to publish.
        to: The target: a folder, ``file://``, an fsspec URL or ``hf://datasets/ORG/NAME``.

    Raises:
        PublishError: an empty target, a malformed ``hf://`` target, or a target folder that is
            the corpus or lies inside it (its files would become files of the corpus).
    """
    if not isinstance(to, str) or not to.strip():
        raise PublishError(f"publish target must be a non-empty string, got {to!r}")
    if to.startswith("hf://"):
        parse_hf_url(to, "target", PublishError)
    elif is_folder_target(to):
        _check_folder_target(Path(corpus_root), _folder_of(to))


def publish_files(
    items: Sequence[PublishItem],
    to: str,
    *,
    corpus_root: str | os.PathLike[str],
    progress: bool = True,
    keep_stale: bool = False,
) -> PublishCounts:
    """Publish ``items`` in their order to a folder, ``file://`` or an fsspec URL.

    Args:
        items: (path at the target, local file, expected SHA-256 or None) per file; a file
            whose content does not hash to the expected SHA-256 while it is copied is refused.
        to: The target folder or URL (not ``hf://``: see :mod:`schemas.transfer.hub_publisher`).
        corpus_root: The folder the files come from; a target folder inside it is refused.
        progress: Show a byte progress bar (when tqdm is installed).
        keep_stale: Keep the files of an earlier publish into the folder that ``items`` no
            longer lists (by default they are deleted).

    Returns:
        The counts of the run; ``removed`` only ever lists files of a folder target.

    Raises:
        PublishError: a refused target, a file that changed while it was sent, a store that
            cannot be reached or refuses a file (rerun to finish).
    """
    if to.startswith("hf://"):
        raise PublishError(f"{to}: hf:// targets are published by schemas.transfer.hub_publisher")
    counts = PublishCounts(files=len(items))
    if is_folder_target(to):
        root = Path(corpus_root)
        _publish_to_folder(root, list(items), _folder_of(to), progress, keep_stale, counts)
    else:
        _publish_to_fsspec(list(items), to, progress, counts)
    return counts


def _folder_of(to: str) -> Path:
    return Path(to.removeprefix("file://")).expanduser()


def _copy_hashing(src: Path, write: Callable[[bytes], Any]) -> tuple[str, int]:
    digest = hashlib.sha256()
    size = 0
    with open(src, "rb") as fh:
        while block := fh.read(CHUNK):
            write(block)
            digest.update(block)
            size += len(block)
    return digest.hexdigest(), size


def _check_folder_target(root: Path, target: Path) -> None:
    """Refuse a target folder that is the corpus or lies inside it: its files would become
    files of the corpus (``publish c --to c/ood2`` wrote ``c/ood2/manifest.json``)."""
    base, dest = root.resolve(), target.resolve()
    if dest == base:
        raise PublishError(f"target {target} is the corpus folder itself")
    if base in dest.parents:
        raise PublishError(f"target {target} lies inside the corpus folder {root}")


def _remove_unlisted(target: Path, listed: set[str], *, temp_only: bool) -> list[str]:
    """Delete the files under ``target`` that ``listed`` does not name (relative POSIX
    paths), links as links, and the folders they leave empty; the folder's lock stays. With
    ``temp_only``, only the temporary files an interrupted publish left go."""
    removed: list[str] = []
    for dirpath, dirnames, filenames in os.walk(target, topdown=False):
        folder = Path(dirpath)
        links = [d for d in dirnames if (folder / d).is_symlink()]
        for name in sorted([*filenames, *links]):
            rel = (folder / name).relative_to(target).as_posix()
            if rel in listed or rel in LOCK_NAMES:
                continue
            if temp_only and not _TEMP_NAME.match(name):
                continue
            (folder / name).unlink()
            removed.append(rel)
        if folder != target and not temp_only and not any(folder.iterdir()):
            folder.rmdir()
    return sorted(removed)


def _publish_to_folder(
    root: Path,
    items: list[PublishItem],
    target: Path,
    progress: bool,
    keep_stale: bool,
    counts: PublishCounts,
) -> None:
    _check_folder_target(root, target)
    with folder_lock(target, "datagen publish"):
        # Files the new manifest no longer lists go only from a folder that holds a published
        # corpus: a first publish into a folder of other files leaves them (the temporary
        # files of an interrupted publish aside).
        republish = (target / MANIFEST_NAME).is_file()
        _copy_to_folder(items, target, progress, counts)
        listed = {rel for rel, _, _ in items}
        counts.removed = _remove_unlisted(target, listed, temp_only=keep_stale or not republish)


def _copy_to_folder(
    items: list[PublishItem], target: Path, progress: bool, counts: PublishCounts
) -> None:
    with _ProgressBar(sum(p.stat().st_size for _, p, _ in items), progress) as advance:
        for rel, src, expected in items:
            dest = resolve_inside(target, rel)
            want = expected or sha256_file(src)
            same_size = dest.is_file() and dest.stat().st_size == src.stat().st_size
            if same_size and sha256_file(dest) == want:
                counts.skipped += 1
                advance(src.stat().st_size)
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
            try:
                with os.fdopen(fd, "wb") as out:
                    digest, size = _copy_hashing(src, out.write)
                    out.flush()
                    os.fsync(out.fileno())
                if digest != want:
                    raise PublishError(f"{rel} changed while it was being published")
                os.replace(tmp, dest)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            counts.uploaded += 1
            counts.bytes_uploaded += size
            advance(size)


def _remote_sha256(fs: Any, path: str, info: dict[str, Any]) -> str | None:
    """The SHA-256 of a remote file when the filesystem gives it cheaply, else None."""
    for key in ("sha256", "ChecksumSHA256", "checksum_sha256"):
        value = info.get(key)
        if isinstance(value, str) and value:
            if re.fullmatch(r"[0-9a-f]{64}", value):
                return value
            try:
                return base64.b64decode(value, validate=True).hex()
            except ValueError:
                return None
    protocols = fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,)
    if _S3_PROTOCOLS & set(protocols):
        value = (fs.metadata(path) or {}).get(_SHA256_METADATA)
        return value if isinstance(value, str) and re.fullmatch(r"[0-9a-f]{64}", value) else None
    if {"memory", "file", "local"} & set(protocols):
        digest = hashlib.sha256()
        with fs.open(path, "rb") as fh:
            while block := fh.read(CHUNK):
                digest.update(block)
        return digest.hexdigest()
    return None


def _publish_to_fsspec(
    items: list[PublishItem], url: str, progress: bool, counts: PublishCounts
) -> None:
    try:
        import fsspec  # fsspec is the [publish] extra
    except ImportError:
        raise PublishError(
            "publishing to a URL needs fsspec: pip install 'warehouse-stl[publish]'"
        ) from None
    try:
        fs, base = fsspec.core.url_to_fs(url)
    except (ValueError, ImportError) as exc:
        raise PublishError(f"cannot open {url}: {exc}") from None
    base = base.rstrip("/")
    protocols = fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,)
    direct = bool(_ATOMIC_PUT_PROTOCOLS & set(protocols))
    s3 = bool(_S3_PROTOCOLS & set(protocols))
    with _ProgressBar(sum(p.stat().st_size for _, p, _ in items), progress) as advance:
        for rel, src, expected in items:
            size = src.stat().st_size
            try:
                put = _put_unless_there(fs, f"{base}/{rel}", src, expected, direct=direct, s3=s3)
            except Exception as exc:  # the store client's errors are not all OSErrors
                reason = " ".join(str(exc).split())[:300]
                raise PublishError(
                    f"{rel}: cannot upload to {url} ({type(exc).__name__}: {reason}); "
                    f"{counts.uploaded} file(s) sent in this run: run the same command again "
                    "to finish"
                ) from None
            if put:
                counts.uploaded += 1
                counts.bytes_uploaded += size
            else:
                counts.skipped += 1
            advance(size)


def _put_unless_there(
    fs: Any, remote: str, src: Path, expected: str | None, *, direct: bool, s3: bool
) -> bool:
    """Upload ``src`` to ``remote`` unless a file of the same content is there: whether it
    was sent."""
    size = src.stat().st_size
    try:
        info = fs.info(remote)
    except FileNotFoundError:
        info = None
    if info is not None and info.get("type") == "file" and info.get("size") == size:
        have = _remote_sha256(fs, remote, info)
        if have is None or have == (expected or sha256_file(src)):
            return False
    parent = remote.rsplit("/", 1)[0]
    if not direct:  # object stores have no folders (and makedirs would create a bucket)
        fs.makedirs(parent, exist_ok=True)
    if s3:
        fs.put_file(str(src), remote, Metadata={_SHA256_METADATA: expected or sha256_file(src)})
    elif direct:
        fs.put_file(str(src), remote)
    else:
        tmp = f"{parent}/.{remote.rsplit('/', 1)[-1]}.uploading"
        fs.put_file(str(src), tmp)
        try:
            fs.mv(tmp, remote)
        except NotImplementedError:
            fs.put_file(str(src), remote)
            fs.rm(tmp)
    return True


class _ProgressBar:
    """A byte progress bar in MiB (tqdm when installed and wanted), as a context manager."""

    def __init__(self, total: int, enabled: bool) -> None:
        self._tqdm: Any = byte_bar(total, "publish") if enabled else None

    def __enter__(self) -> Callable[[int], None]:
        return self._tqdm.update if self._tqdm is not None else (lambda n: None)

    def __exit__(self, *exc: object) -> None:
        if self._tqdm is not None:
            self._tqdm.close()


__all__ = ["PublishCounts", "PublishItem", "check_target", "is_folder_target", "publish_files"]
