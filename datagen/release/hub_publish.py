"""Publish a corpus as a Hugging Face dataset repository: files, card, figures, manifest, tag.

The repository's ``README.md`` is the dataset card made to describe this corpus
(:func:`datagen.release.card.card_for_corpus`: statistics, ``size_categories`` and the ``configs``
of its Parquet shards), and every local file the card links (figures, documents) goes up with it,
its link rewritten where its path would not resolve in the repository. The upload itself is
:func:`schemas.transfer.hub_publisher.publish_to_hub_repo`'s: files already on the Hub are
skipped, corpus files go up in commits of at most :data:`COMMIT_FILES` files, then the card and
its files, then ``manifest.json`` alone, and the release is tagged last.
"""

from __future__ import annotations

import hashlib
import os
import re
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

from datagen.release.card import card_for_corpus, hub_configs
from schemas.manifest import (
    MANIFEST_NAME,
    Manifest,
    ManifestError,
    resolve_inside,
    safe_relative_path,
    sha256_file,
)
from schemas.transfer import HubPublishError, parse_hf_url
from schemas.transfer.hub_publisher import (
    COMMIT_FILES,
    HubResult,
    HubUpload,
    git_blob_id,
    publish_to_hub_repo,
)

HF_CARD_NAME = "README.md"
#: Where the files a card links go when their own path cannot be kept.
FIGURES_FOLDER = "figures"
NO_PARQUET_NOTE = (
    "no Parquet export: the Hub viewer will not show rows; run `datagen export --format parquet`"
)
# Inline Markdown links and images: [text](target "title") and ![alt](<target>).
_LINK = re.compile(
    r"(?P<lead>!?\[[^\]\n]*\]\(\s*)(?P<target><[^>\n]+>|[^)\s]+)(?P<tail>(?:\s+\"[^\"\n]*\")?\s*\))"
)
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
_TEMPLATE = Path(__file__).resolve().parents[2] / "DATASET_CARD.md"


@dataclass
class HubCard:
    """The ``README.md`` of the repository and the local files it links."""

    source: Path  # the card it was made from
    text: str  # the README text, links rewritten to their repository paths
    files: dict[str, Path] = field(default_factory=dict)  # repository path -> local file


def parse_hf_target(target: str) -> tuple[str, str | None]:
    """``hf://datasets/ORG/NAME[@revision]`` -> (``ORG/NAME``, revision or None)."""
    return parse_hf_url(target, "target", HubPublishError)


def default_card() -> Path:
    """The dataset card template of the project (``DATASET_CARD.md`` of the source tree)."""
    if not _TEMPLATE.is_file():
        raise HubPublishError(
            "no dataset card template next to the datagen package (it ships with the source "
            "tree); pass --card PATH"
        )
    return _TEMPLATE


def hub_card(
    root: str | os.PathLike[str], manifest: Manifest, card: str | os.PathLike[str] | None = None
) -> HubCard:
    """The repository card for the corpus at ``root``, from ``card`` (default: the template).

    Relative links are resolved against the card's folder; each must name a file, which is
    uploaded under its path below that folder, or under ``figures/`` when that path leaves the
    folder or names a file of the corpus.

    Raises:
        HubPublishError: the card is missing, or links files that are not there.
    """
    source = Path(card).expanduser() if card is not None else default_card()
    if not source.is_file():
        raise HubPublishError(f"no dataset card at {source}")
    text = card_for_corpus(source.read_text(encoding="utf-8"), root)
    reserved = {e.path.casefold() for e in manifest.files}
    reserved |= {HF_CARD_NAME.casefold(), MANIFEST_NAME.casefold(), ".gitattributes"}
    base = source.resolve().parent
    files: dict[str, Path] = {}
    by_local: dict[Path, str] = {}
    missing: list[str] = []

    def relink(match: re.Match[str]) -> str:
        raw = match.group("target")
        target = raw[1:-1] if raw.startswith("<") else raw
        if _SCHEME.match(target) or target.startswith(("#", "/")):
            return match.group(0)
        path_part, sep, fragment = target.partition("#")
        path_part = path_part.split("?", 1)[0]
        local = (base / urllib.parse.unquote(path_part)).resolve()
        if not local.is_file():
            missing.append(f"{target} ({'not a file' if local.exists() else 'not found'}: {local})")
            return match.group(0)
        repo_path = by_local.get(local) or _repo_path(local, base, reserved, files)
        files[repo_path] = local
        by_local[local] = repo_path
        new = urllib.parse.quote(repo_path) + (sep + fragment if sep else "")
        return f"{match.group('lead')}{new}{match.group('tail')}"

    text = _LINK.sub(relink, text)
    if missing:
        raise HubPublishError(
            f"the card {source} links {len(missing)} missing file(s): {'; '.join(missing[:5])}"
        )
    return HubCard(source=source, text=text, files=files)


def _repo_path(local: Path, base: Path, reserved: set[str], taken: dict[str, Path]) -> str:
    """Where a linked file goes in the repository: its path below the card's folder when that
    is a safe, free path, else ``figures/<name>`` (numbered when the name is taken)."""
    try:
        rel = local.relative_to(base).as_posix()
        safe_relative_path(rel)
    except (ValueError, ManifestError):
        rel = ""
    if rel and rel.casefold() not in reserved and rel not in taken:
        return rel
    stem = re.sub(r"[^A-Za-z0-9._-]+", "-", local.name).lstrip(".-") or "file"
    name, n = stem, 1
    while f"{FIGURES_FOLDER}/{name}".casefold() in reserved or f"{FIGURES_FOLDER}/{name}" in taken:
        n += 1
        head, dot, ext = stem.rpartition(".")
        name = f"{head}-{n}.{ext}" if dot and head else f"{stem}-{n}"
    return f"{FIGURES_FOLDER}/{name}"


def publish_to_hub(
    root: str | os.PathLike[str],
    manifest: Manifest,
    target: str,
    *,
    token: str | None = None,
    card: str | os.PathLike[str] | None = None,
    tag: str | None = None,
    progress: bool = True,
    keep_stale: bool = False,
) -> HubResult:
    """Publish the (already verified) corpus at ``root`` to ``hf://datasets/ORG/NAME[@rev]``.

    ``token`` defaults to the Hub client's (``HF_TOKEN``, else ``hf auth login``); ``card`` to
    :func:`default_card`; ``tag`` to ``v<generator_version>``. An existing tag is never moved.
    Once the new manifest is there, every file of the revision that neither it nor the card
    lists, other than the Hub's own files (``.gitattributes``), is deleted (in commits of their
    own) unless ``keep_stale``: the revision then holds exactly this corpus.
    """
    parse_hf_target(target)
    base = Path(root)
    hub = hub_card(base, manifest, card)  # before any network: a bad card costs nothing
    readme = hub.text.encode("utf-8")
    corpus = [
        HubUpload(e.path, resolve_inside(base, e.path), e.sha256, e.bytes) for e in manifest.files
    ]
    card_files = [HubUpload(HF_CARD_NAME, readme, hashlib.sha256(readme).hexdigest(), len(readme))]
    card_files += [
        HubUpload(rel, path, sha256_file(path), path.stat().st_size)
        for rel, path in sorted(hub.files.items())
    ]
    manifest_path = base / MANIFEST_NAME
    last = HubUpload(
        MANIFEST_NAME, manifest_path, sha256_file(manifest_path), manifest_path.stat().st_size
    )
    result = publish_to_hub_repo(
        target,
        corpus,
        card_files,
        last,
        version=manifest.generator_version or "unknown",
        token=token,
        tag=tag,
        progress=progress,
        keep_stale=keep_stale,
    )
    if not hub_configs(manifest):
        result.notes.insert(0, NO_PARQUET_NOTE)
    return result


__all__ = [
    "COMMIT_FILES",
    "HF_CARD_NAME",
    "NO_PARQUET_NOTE",
    "HubCard",
    "HubPublishError",
    "HubResult",
    "default_card",
    "git_blob_id",
    "hub_card",
    "parse_hf_target",
    "publish_to_hub",
]
