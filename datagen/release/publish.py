"""Publish a built corpus to a folder, an fsspec URL (``s3://``, ``gs://``, …) or a Hugging
Face dataset repo (:mod:`datagen.release.hub_publish`).

Publishing starts by checking the corpus against its manifest and refuses a corpus with
problems; the files then go through :mod:`schemas.transfer.publisher` (folders and fsspec
URLs: temporary names, files of the same content skipped, ``x-amz-meta-sha256`` on S3) or
:mod:`schemas.transfer.hub_publisher`, so running the same command again finishes an
interrupted publish. ``manifest.json`` goes last: a target that holds a manifest holds the
whole corpus.

Also home of the ``datagen publish`` and ``datagen download`` verbs (:func:`add_publish_parser`,
:func:`add_download_parser`).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datagen.extras import VERIFY_MODULES, require_extra
from datagen.release.hub_publish import HF_CARD_NAME, parse_hf_target, publish_to_hub
from datagen.release.verify import verify_corpus
from schemas.cli import add_corpus_argument, add_quiet_argument
from schemas.locks import folder_lock
from schemas.manifest import (
    MANIFEST_NAME,
    Manifest,
    ManifestError,
    entry_problem,
    load_manifest,
    resolve_inside,
    sha256_file,
)
from schemas.transfer import (
    PublishCounts,
    PublishError,
    PublishItem,
    add_download_arguments,
    check_target,
    publish_files,
    run_download,
)

CARD_NAME = "DATASET_CARD.md"
_MAX_PROBLEMS_SHOWN = 5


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


def _published_files(root: Path, manifest: Manifest) -> list[PublishItem]:
    """(relative path, local path, expected sha256 or None) in upload order, manifest last."""
    items: list[PublishItem] = [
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
    check_target(base, to)  # before the corpus is verified: that takes long
    with folder_lock(base, "datagen publish", shared=True):
        manifest = _checked_manifest(base, verify, deep)
        counts: PublishCounts
        notes: list[str] = []
        if to.startswith("hf://"):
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
            counts, notes = hub, hub.notes
        else:
            items = _published_files(base, manifest)
            counts = publish_files(
                items, to, corpus_root=base, progress=progress, keep_stale=keep_stale
            )
    return PublishReport(
        target=to,
        files=counts.files,
        uploaded=counts.uploaded,
        skipped=counts.skipped,
        bytes_uploaded=counts.bytes_uploaded,
        seconds=time.monotonic() - started,
        notes=notes,
        removed=counts.removed,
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
