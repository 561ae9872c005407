"""Publish a corpus as a Hugging Face dataset repository: files, card, figures, manifest, tag.

The repository's ``README.md`` is the dataset card made to describe this corpus
(:func:`datagen.release.card.card_for_corpus`: statistics, ``size_categories`` and the ``configs``
of its Parquet shards), and every local file the card links (figures, documents) goes up with it,
its link rewritten where its path would not resolve in the repository. Before anything is sent the
repository's file list is read at the target revision: a file whose remote SHA-256 (LFS) or git blob
id (small files) equals ours is skipped, so the report says what was really sent. Corpus files go up
in commits of at most :data:`COMMIT_FILES` files, then the card and its files, then
``manifest.json`` alone: a revision that holds the manifest holds the whole corpus, and an
interrupted publish resumes from the last commit. The release is tagged last.
"""

from __future__ import annotations

import hashlib
import os
import re
import urllib.parse
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datagen.release.card import card_for_corpus, hub_configs
from schemas.errors import WarehouseSTLError
from schemas.manifest import (
    MANIFEST_NAME,
    Manifest,
    ManifestError,
    resolve_inside,
    safe_relative_path,
    sha256_file,
)
from schemas.transfer import parse_hf_url

HF_CARD_NAME = "README.md"
#: The Hub recommends commits of under 100 files.
COMMIT_FILES = 100
#: Files the Hub keeps in a dataset repository of its own accord: never deleted as stale.
HUB_OWN_FILES: tuple[str, ...] = (".gitattributes",)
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


class HubPublishError(WarehouseSTLError, RuntimeError):
    """The corpus cannot go to the Hub as asked (bad target, card, or a Hub refusal)."""


@dataclass
class HubCard:
    """The ``README.md`` of the repository and the local files it links."""

    source: Path  # the card it was made from
    text: str  # the README text, links rewritten to their repository paths
    files: dict[str, Path] = field(default_factory=dict)  # repository path -> local file


@dataclass
class HubResult:
    """What a Hub publish sent (``files`` counts everything that was compared)."""

    files: int = 0
    uploaded: int = 0
    skipped: int = 0
    bytes_uploaded: int = 0
    commits: int = 0
    commit: str = ""  # the revision's commit once the publish completed
    notes: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)  # files the new manifest no longer lists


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


def git_blob_id(data: bytes) -> str:
    """The git blob id (SHA-1 of ``blob <size>\\0`` and the content) the Hub lists for small
    files."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


@dataclass(frozen=True)
class _Upload:
    path: str  # in the repository
    source: Path | bytes
    sha256: str
    size: int

    def read(self) -> bytes:
        return self.source if isinstance(self.source, bytes) else self.source.read_bytes()

    def payload(self) -> bytes | str:
        """What the Hub client uploads: the bytes, or the path of the file."""
        return self.source if isinstance(self.source, bytes) else str(self.source)


def _same_on_hub(remote: Any, item: _Upload) -> bool:
    """Whether the Hub's file ``remote`` (a ``RepoFile`` or None) has the content of ``item``."""
    if remote is None or remote.size != item.size:
        return False
    if remote.lfs is not None:
        return remote.lfs.sha256 == item.sha256
    return remote.blob_id == git_blob_id(item.read())


def _one_line(exc: BaseException) -> str:
    return " ".join(line.strip() for line in str(exc).splitlines() if line.strip())[:400]


@contextmanager
def _hub_errors(what: str) -> Iterator[None]:
    """Turn the Hub client's multi-line errors into one-line :class:`HubPublishError`s."""
    try:
        yield
    except HubPublishError:
        raise
    except Exception as exc:
        from huggingface_hub.errors import HfHubHTTPError

        try:
            import httpx2 as httpx  # the client's HTTP library in huggingface_hub >= 2
        except ImportError:  # pragma: no cover - older clients
            import httpx  # type: ignore[no-redef]
        if isinstance(exc, HfHubHTTPError | httpx.HTTPError | ConnectionError | ValueError):
            raise HubPublishError(f"{what}: {_one_line(exc)}") from None
        raise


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
    lists, other than the Hub's own :data:`HUB_OWN_FILES`, is deleted (in commits of their
    own) unless ``keep_stale``: the revision then holds exactly this corpus.
    """
    repo_id, revision = parse_hf_target(target)
    base = Path(root)
    hub = hub_card(base, manifest, card)  # before any network: a bad card costs nothing
    try:
        from huggingface_hub import CommitOperationAdd, CommitOperationDelete, HfApi
        from huggingface_hub.hf_api import RepoFile
        from huggingface_hub.utils import (
            are_progress_bars_disabled,
            disable_progress_bars,
            enable_progress_bars,
        )
    except ImportError:
        raise HubPublishError(
            "publishing to the Hub needs huggingface_hub: pip install 'warehouse-stl[publish]'"
        ) from None
    result = HubResult()
    if not hub_configs(manifest):
        result.notes.append(NO_PARQUET_NOTE)
    readme = hub.text.encode("utf-8")
    corpus = [
        _Upload(e.path, resolve_inside(base, e.path), e.sha256, e.bytes) for e in manifest.files
    ]
    card_files = [_Upload(HF_CARD_NAME, readme, hashlib.sha256(readme).hexdigest(), len(readme))]
    card_files += [
        _Upload(rel, path, sha256_file(path), path.stat().st_size)
        for rel, path in sorted(hub.files.items())
    ]
    manifest_path = base / MANIFEST_NAME
    last = _Upload(
        MANIFEST_NAME, manifest_path, sha256_file(manifest_path), manifest_path.stat().st_size
    )
    result.files = len(corpus) + len(card_files) + 1

    api = HfApi(token=token)
    quiet = not progress and not are_progress_bars_disabled()
    if quiet:
        disable_progress_bars()
    try:
        with _hub_errors(f"cannot publish to {target}"):
            api.create_repo(repo_id, repo_type="dataset", exist_ok=True)
            if revision:
                api.create_branch(repo_id, branch=revision, repo_type="dataset", exist_ok=True)
            remote = {
                f.path: f
                for f in api.list_repo_tree(
                    repo_id, repo_type="dataset", revision=revision, recursive=True
                )
                if isinstance(f, RepoFile)
            }

            def send(items: list[_Upload], message: str) -> None:
                _send(api, CommitOperationAdd, repo_id, revision, remote, items, message, result)

            version = manifest.generator_version or "unknown"
            send(corpus, f"Add WarehouseSTL corpus files (generator {version})")
            send(card_files, "Update the dataset card")
            send([last], "Add manifest.json")
            published = {i.path for i in (*corpus, *card_files, last)} | set(HUB_OWN_FILES)
            stale = sorted(set(remote) - published)
            if stale and not keep_stale:
                _delete(api, CommitOperationDelete, repo_id, revision, stale, version)
                result.removed = stale
                result.commits += -(-len(stale) // COMMIT_FILES)
            info = api.repo_info(repo_id, repo_type="dataset", revision=revision)
            result.commit = str(info.sha or "")
            result.notes += _tag_release(api, repo_id, tag or f"v{version}", result.commit)
    finally:
        if quiet:
            enable_progress_bars()
    return result


def _send(
    api: Any,
    add: Any,
    repo_id: str,
    revision: str | None,
    remote: dict[str, Any],
    items: list[_Upload],
    message: str,
    result: HubResult,
) -> None:
    """Commit the ``items`` the Hub does not hold yet, :data:`COMMIT_FILES` per commit."""
    todo = [i for i in items if not _same_on_hub(remote.get(i.path), i)]
    result.skipped += len(items) - len(todo)
    for start in range(0, len(todo), COMMIT_FILES):
        batch = todo[start : start + COMMIT_FILES]
        ops = [add(path_in_repo=i.path, path_or_fileobj=i.payload()) for i in batch]
        span = f" ({start + 1}-{start + len(batch)} of {len(todo)})" if len(todo) > 1 else ""
        api.create_commit(
            repo_id,
            ops,
            commit_message=f"{message}{span}",
            repo_type="dataset",
            revision=revision,
        )
        result.commits += 1
        result.uploaded += len(batch)
        result.bytes_uploaded += sum(i.size for i in batch)


def _delete(
    api: Any, delete: Any, repo_id: str, revision: str | None, paths: list[str], version: str
) -> None:
    """Delete ``paths`` from the revision, :data:`COMMIT_FILES` per commit."""
    for start in range(0, len(paths), COMMIT_FILES):
        batch = paths[start : start + COMMIT_FILES]
        api.create_commit(
            repo_id,
            [delete(path_in_repo=p) for p in batch],
            commit_message=f"Remove {len(batch)} file(s) the manifest of generator {version} "
            "no longer lists",
            repo_type="dataset",
            revision=revision,
        )


def _tag_release(api: Any, repo_id: str, tag: str, commit: str) -> list[str]:
    """Tag ``commit`` as ``tag`` unless the tag exists; the notes say what happened."""
    refs = api.list_repo_refs(repo_id, repo_type="dataset")
    existing = {t.name: t.target_commit for t in refs.tags}
    if tag not in existing:
        api.create_tag(
            repo_id,
            tag=tag,
            revision=commit,
            repo_type="dataset",
            tag_message=f"WarehouseSTL corpus {tag}",
        )
        return [f"tagged {commit[:12]} as {tag}"]
    if existing[tag] == commit:
        return [f"tag {tag} already names {commit[:12]}"]
    return [
        f"tag {tag} already names another commit ({existing[tag][:12]}) and was not moved; "
        f"pass --tag NAME to tag {commit[:12]}"
    ]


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
