"""Publish a built corpus to a folder, an fsspec URL (``s3://``, ``gs://``, …) or a Hugging
Face dataset repo (:mod:`datagen.release.hub_publish`).

Publishing starts by checking the corpus against its manifest and refuses a corpus with
problems. Files go up one by one under a temporary name and take their final name only when
complete (object stores make a put visible only once complete: there files go straight to
their name); files already at the target with the same content are skipped, so running the
same command again finishes an interrupted publish. On S3 each object carries its SHA-256 as
``x-amz-meta-sha256``, so a rerun compares content, not only sizes. ``manifest.json`` goes
last: a target that holds a manifest holds the whole corpus.

Also home of the ``datagen publish`` and ``datagen download`` verbs (:func:`add_publish_parser`,
:func:`add_download_parser`).
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import os
import re
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datagen.extras import VERIFY_MODULES, require_extra
from datagen.release.hub_publish import (
    HF_CARD_NAME,
    HubPublishError,
    parse_hf_target,
    publish_to_hub,
)
from datagen.release.verify import verify_corpus
from schemas.cli import add_corpus_argument, add_quiet_argument
from schemas.errors import WarehouseSTLError
from schemas.locks import LOCK_NAMES, folder_lock
from schemas.manifest import (
    MANIFEST_NAME,
    Manifest,
    ManifestError,
    entry_problem,
    load_manifest,
    resolve_inside,
    sha256_file,
)
from schemas.transfer import add_download_arguments, byte_bar, run_download

CARD_NAME = "DATASET_CARD.md"
_CHUNK = 1 << 20
# Object stores make a put visible only once complete, and "rename" there is a full copy.
_ATOMIC_PUT_PROTOCOLS = frozenset({"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "oci"})
_S3_PROTOCOLS = frozenset({"s3", "s3a"})
_SHA256_METADATA = "sha256"  # S3 user metadata key (x-amz-meta-sha256)
_MAX_PROBLEMS_SHOWN = 5


class PublishError(WarehouseSTLError, RuntimeError):
    """The corpus cannot be published as asked; ``problems`` lists what is wrong."""

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        super().__init__(message)
        self.problems = list(problems or [])


@dataclass
class PublishReport:
    """What one :func:`publish` call did."""

    target: str  # where the corpus went, as given
    files: int  # files published: manifest entries, plus the card and the manifest itself
    uploaded: int  # files sent in this run
    skipped: int  # files already at the target with the same content
    bytes_uploaded: int  # bytes sent in this run
    seconds: float  # wall time of the call
    notes: list[str] = field(default_factory=list)  # what else a person should know
    removed: list[str] = field(default_factory=list)  # stale files deleted at the target

    def summary(self) -> str:
        """One line for people (the notes follow, one per line, in :meth:`lines`)."""
        mib = self.bytes_uploaded / (1 << 20)
        return (
            f"published {self.files} files to {self.target}: {self.uploaded} sent "
            f"({mib:.1f} MiB), {self.skipped} already there, "
            + (f"{len(self.removed)} no longer listed removed, " if self.removed else "")
            + f"in {self.seconds:.1f} s"
        )

    def lines(self) -> list[str]:
        """The summary, then each note."""
        return [self.summary(), *(f"note: {note}" for note in self.notes)]


# --------------------------------------------------------------------------- verification


def check_corpus_files(root: str | os.PathLike[str], *, hashes: bool = True) -> list[str]:
    """Problems of the corpus at ``root`` against its manifest (empty when it is intact).

    Every listed file must exist as a regular file inside ``root`` with the listed size and,
    when ``hashes`` is true, the listed SHA-256.
    """
    try:
        manifest = load_manifest(root)
    except (ManifestError, OSError) as exc:
        return [f"manifest: {exc}"]
    problems: list[str] = []
    for entry in manifest.files:
        path, problem = entry_problem(root, entry)
        if problem:
            problems.append(problem)
        elif hashes and sha256_file(path) != entry.sha256:
            problems.append(f"{entry.path}: sha256 differs from the manifest")
    return problems


def _checked_manifest(root: Path, verify: bool, deep: bool) -> Manifest:
    if verify and deep:
        load_manifest(root)  # a missing or unsafe manifest is reported as such
        require_extra(
            "gen",
            VERIFY_MODULES,
            "checking the episodes before publishing",
            "check the files only: --files-only",
        )
        problems = verify_corpus(root, workers=os.cpu_count() or 1).problems
    else:
        problems = check_corpus_files(root, hashes=verify)
    if problems:
        shown = "; ".join(problems[:_MAX_PROBLEMS_SHOWN])
        more = len(problems) - _MAX_PROBLEMS_SHOWN
        tail = f" (and {more} more)" if more > 0 else ""
        raise PublishError(
            f"refusing to publish {root}: {len(problems)} problem(s): {shown}{tail}", problems
        )
    return load_manifest(root)


def _published_files(root: Path, manifest: Manifest) -> list[tuple[str, Path, str | None]]:
    """(relative path, local path, expected sha256 or None) in upload order, manifest last."""
    items: list[tuple[str, Path, str | None]] = [
        (e.path, resolve_inside(root, e.path), e.sha256) for e in manifest.files
    ]
    card = root / CARD_NAME
    if (
        card.is_file()
        and not card.is_symlink()
        and CARD_NAME not in {e.path for e in manifest.files}
    ):
        items.append((CARD_NAME, card, None))
    items.append((MANIFEST_NAME, root / MANIFEST_NAME, None))
    return items


# --------------------------------------------------------------------------- targets


def _copy_hashing(src: Path, write: Callable[[bytes], Any]) -> tuple[str, int]:
    digest = hashlib.sha256()
    size = 0
    with open(src, "rb") as fh:
        while block := fh.read(_CHUNK):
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


_TEMP_NAME = re.compile(
    r"^\..+\.[A-Za-z0-9_]+\.tmp$"
)  # tempfile.mkstemp(prefix=".NAME.", suffix=".tmp")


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
    items: list[tuple[str, Path, str | None]],
    target: Path,
    progress: bool,
    keep_stale: bool = False,
) -> tuple[int, int, int, list[str]]:
    _check_folder_target(root, target)
    with folder_lock(target, "datagen publish"):
        # Files the new manifest no longer lists go only from a folder that holds a published
        # corpus: a first publish into a folder of other files leaves them (the temporary
        # files of an interrupted publish aside).
        republish = (target / MANIFEST_NAME).is_file()
        counts = _copy_to_folder(items, target, progress)
        listed = {rel for rel, _, _ in items}
        removed = _remove_unlisted(target, listed, temp_only=keep_stale or not republish)
    return (*counts, removed)


def _copy_to_folder(
    items: list[tuple[str, Path, str | None]], target: Path, progress: bool
) -> tuple[int, int, int]:
    uploaded = skipped = sent = 0
    with _ProgressBar(sum(p.stat().st_size for _, p, _ in items), progress) as advance:
        for rel, src, expected in items:
            dest = resolve_inside(target, rel)
            want = expected or sha256_file(src)
            same_size = dest.is_file() and dest.stat().st_size == src.stat().st_size
            if same_size and sha256_file(dest) == want:
                skipped += 1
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
            uploaded += 1
            sent += size
            advance(size)
    return uploaded, skipped, sent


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
            while block := fh.read(_CHUNK):
                digest.update(block)
        return digest.hexdigest()
    return None


def _publish_to_fsspec(
    items: list[tuple[str, Path, str | None]], url: str, progress: bool
) -> tuple[int, int, int]:
    try:
        import fsspec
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
    uploaded = skipped = sent = 0
    with _ProgressBar(sum(p.stat().st_size for _, p, _ in items), progress) as advance:
        for rel, src, expected in items:
            size = src.stat().st_size
            try:
                put = _put_unless_there(fs, f"{base}/{rel}", src, expected, direct=direct, s3=s3)
            except Exception as exc:  # the store client's errors are not all OSErrors
                reason = " ".join(str(exc).split())[:300]
                raise PublishError(
                    f"{rel}: cannot upload to {url} ({type(exc).__name__}: {reason}); "
                    f"{uploaded} file(s) sent in this run: run the same command again to finish"
                ) from None
            if put:
                uploaded += 1
                sent += size
            else:
                skipped += 1
            advance(size)
    return uploaded, skipped, sent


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


def publish(
    root: str | os.PathLike[str],
    to: str,
    *,
    verify: bool = True,
    deep: bool = True,
    token: str | None = None,
    progress: bool = True,
    card: str | os.PathLike[str] | None = None,
    tag: str | None = None,
    keep_stale: bool = False,
) -> PublishReport:
    """Publish the corpus at ``root`` to a folder, ``file://``, an fsspec URL or ``hf://``.

    ``verify`` checks every file's SHA-256 first (sizes are always checked); with ``deep`` it
    runs the whole of ``datagen verify`` (episodes decoded, certificates and splits re-checked)
    — use ``deep=False`` for a folder of files that are not episodes. For ``hf://`` targets
    (see :mod:`datagen.release.hub_publish`): ``token`` is the Hugging Face token (default:
    ``HF_TOKEN``, else the one of ``hf auth login``), ``card`` the dataset card that becomes
    ``README.md`` (default: the project's ``DATASET_CARD.md``), ``tag`` the release tag
    (default: ``v<generator_version>``). Re-running finishes an interrupted publish.

    A folder or Hub revision that holds an earlier publish ends up holding exactly the new
    manifest's files (and the card): what it no longer lists is deleted, unless
    ``keep_stale``; the temporary files of an interrupted publish always go. The target
    folder is locked for the run, and the corpus is read under a reader's lock (no build or
    export may change it meanwhile).
    """
    started = time.monotonic()
    base = Path(root).expanduser()
    if not isinstance(to, str) or not to.strip():
        raise PublishError(f"publish target must be a non-empty string, got {to!r}")
    hub_target = to.startswith("hf://")
    folder_target = to.startswith("file://") or "://" not in to
    try:  # before the corpus is verified: that takes long
        if hub_target:
            parse_hf_target(to)
        elif folder_target:
            _check_folder_target(base, Path(to.removeprefix("file://")).expanduser())
    except HubPublishError as exc:
        raise PublishError(str(exc)) from None
    with folder_lock(base, "datagen publish", shared=True):
        return _publish_locked(
            base, to, verify, deep, token, progress, card, tag, keep_stale, started
        )


def _publish_locked(
    base: Path,
    to: str,
    verify: bool,
    deep: bool,
    token: str | None,
    progress: bool,
    card: str | os.PathLike[str] | None,
    tag: str | None,
    keep_stale: bool,
    started: float,
) -> PublishReport:
    hub_target = to.startswith("hf://")
    folder_target = to.startswith("file://") or "://" not in to
    manifest = _checked_manifest(base, verify, deep)
    notes: list[str] = []
    removed: list[str] = []
    if hub_target:
        try:
            hub = publish_to_hub(
                base,
                manifest,
                to,
                token=token,
                card=card,
                tag=tag,
                progress=progress,
                keep_stale=keep_stale,
            )
        except HubPublishError as exc:
            raise PublishError(str(exc)) from None
        files, uploaded, skipped, sent = hub.files, hub.uploaded, hub.skipped, hub.bytes_uploaded
        notes, removed = hub.notes, hub.removed
    else:
        items = _published_files(base, manifest)
        files = len(items)
        if folder_target:
            folder = Path(to.removeprefix("file://")).expanduser()
            uploaded, skipped, sent, removed = _publish_to_folder(
                base, items, folder, progress, keep_stale
            )
        else:
            uploaded, skipped, sent = _publish_to_fsspec(items, to, progress)
    return PublishReport(
        target=to,
        files=files,
        uploaded=uploaded,
        skipped=skipped,
        bytes_uploaded=sent,
        seconds=time.monotonic() - started,
        notes=notes,
        removed=removed,
    )


# --------------------------------------------------------------------------- CLI

__all__ = [
    "CARD_NAME",
    "HF_CARD_NAME",
    "PublishError",
    "PublishReport",
    "add_download_parser",
    "add_publish_parser",
    "check_corpus_files",
    "parse_hf_target",
    "publish",
    "run_download",
    "run_publish",
]


def run_publish(args: argparse.Namespace) -> int:
    """Publish a corpus and print what was sent."""
    report = publish(
        args.dir,
        args.to,
        verify=not args.no_verify,
        deep=not args.files_only,
        progress=not args.quiet,
        card=args.card,
        tag=args.tag,
        keep_stale=args.keep_stale,
    )
    print("\n".join(report.lines()))
    return 0


def add_publish_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``datagen publish``."""
    pub = subparsers.add_parser(
        "publish", help="publish a corpus to a folder, an fsspec URL or hf://datasets/ORG/NAME"
    )
    add_corpus_argument(pub, dest="dir", type=Path)
    pub.add_argument("--to", required=True, help="target folder, URL or hf://datasets/ORG/NAME")
    pub.add_argument("--no-verify", action="store_true", help="check sizes only, not SHA-256")
    pub.add_argument(
        "--files-only",
        action="store_true",
        help="check files against the manifest only, not episodes, certificates and splits",
    )
    pub.add_argument(
        "--card",
        type=Path,
        default=None,
        help="hf:// only: the dataset card to publish as README.md, filled from this corpus "
        "(default: the project's DATASET_CARD.md)",
    )
    pub.add_argument(
        "--tag", default=None, help="hf:// only: release tag (default: v<generator version>)"
    )
    pub.add_argument(
        "--keep-stale",
        action="store_true",
        help="folder and hf:// targets: keep the files of an earlier publish that the new "
        "manifest no longer lists (default: delete them, so the target holds exactly this "
        "corpus)",
    )
    add_quiet_argument(pub)
    pub.set_defaults(run=run_publish)
    return pub


def add_download_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``datagen download``."""
    dl = subparsers.add_parser("download", help="download (or complete) a published corpus")
    add_download_arguments(dl)
    dl.set_defaults(run=run_download)
    return dl
