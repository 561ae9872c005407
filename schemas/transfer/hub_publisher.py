"""Publish a corpus's files to a Hugging Face dataset repository ``hf://datasets/ORG/NAME[@rev]``.

Before anything is sent the repository's file list is read at the target revision: a file whose
remote SHA-256 (LFS) or git blob id (small files) equals ours is skipped, so the counts say what
was really sent. The corpus files go up in commits of at most :data:`COMMIT_FILES` files, then
the card and its files, then ``manifest.json`` alone: a revision that holds the manifest holds
the whole corpus, and an interrupted publish resumes from the last commit. Files the revision
holds that the publish does not list are deleted (unless kept), and the release is tagged last.

What the card says and which files it links is the caller's
(:mod:`datagen.release.hub_publish`); ``huggingface_hub`` is imported only when a publish starts.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from schemas.transfer.errors import HubPublishError
from schemas.transfer.publisher import PublishCounts
from schemas.transfer.sources import parse_hf_url

#: The Hub recommends commits of under 100 files.
COMMIT_FILES = 100
#: Files the Hub keeps in a dataset repository of its own accord: never deleted as stale.
HUB_OWN_FILES: tuple[str, ...] = (".gitattributes",)


@dataclass
class HubResult(PublishCounts):
    """What a Hub publish sent (``files`` counts everything that was compared)."""

    commits: int = 0
    commit: str = ""  # the revision's commit once the publish completed
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class HubUpload:
    """One file for the repository: its path there, its content (a local file or bytes), and
    the SHA-256 and size of that content."""

    path: str  # in the repository
    source: Path | bytes
    sha256: str
    size: int

    def read(self) -> bytes:
        """The content."""
        return self.source if isinstance(self.source, bytes) else self.source.read_bytes()

    def payload(self) -> bytes | str:
        """What the Hub client uploads: the bytes, or the path of the file."""
        return self.source if isinstance(self.source, bytes) else str(self.source)


def git_blob_id(data: bytes) -> str:
    """The git blob id (SHA-1 of ``blob <size>\\0`` and the content) the Hub lists for small
    files."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def _same_on_hub(remote: Any, item: HubUpload) -> bool:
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
        from huggingface_hub.errors import HfHubHTTPError  # the [publish] extra

        try:
            import httpx2 as httpx  # the client's HTTP library in huggingface_hub >= 2
        except ImportError:  # pragma: no cover - older clients
            import httpx  # type: ignore[no-redef]
        if isinstance(exc, HfHubHTTPError | httpx.HTTPError | ConnectionError | ValueError):
            raise HubPublishError(f"{what}: {_one_line(exc)}") from None
        raise


def publish_to_hub_repo(
    target: str,
    corpus: Sequence[HubUpload],
    card: Sequence[HubUpload],
    manifest: HubUpload,
    *,
    version: str,
    token: str | None = None,
    tag: str | None = None,
    progress: bool = True,
    keep_stale: bool = False,
) -> HubResult:
    """Publish a corpus's files to ``target`` (``hf://datasets/ORG/NAME[@rev]``).

    Args:
        target: The repository, and the branch to publish to (created when missing).
        corpus: The corpus files, sent first.
        card: The ``README.md`` and the files it links, sent next.
        manifest: ``manifest.json``, sent last in a commit of its own.
        version: The corpus's generator version, named in the commit messages.
        token: The Hugging Face token (default: the client's: ``HF_TOKEN``, else
            ``hf auth login``).
        tag: The release tag (default: ``v<version>``); an existing tag is never moved.
        progress: Show the Hub client's progress bars.
        keep_stale: Keep the files of the revision that neither the corpus, the card nor the
            Hub's own :data:`HUB_OWN_FILES` list (by default they are deleted, in commits of
            their own, once the manifest is there: the revision then holds exactly this corpus).

    Returns:
        What was sent, skipped and removed, the revision's commit and the tag's note.

    Raises:
        HubPublishError: a bad target, huggingface_hub not installed, or a Hub refusal.
    """
    repo_id, revision = parse_hf_url(target, "target", HubPublishError)
    try:  # huggingface_hub is the [hub]/[publish] extra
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
    result = HubResult(files=len(corpus) + len(card) + 1)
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

            def send(items: Sequence[HubUpload], message: str) -> None:
                _send(api, CommitOperationAdd, repo_id, revision, remote, items, message, result)

            send(corpus, f"Add WarehouseSTL corpus files (generator {version})")
            send(card, "Update the dataset card")
            send([manifest], "Add manifest.json")
            published = {i.path for i in (*corpus, *card, manifest)} | set(HUB_OWN_FILES)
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
    items: Sequence[HubUpload],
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
    "HUB_OWN_FILES",
    "HubResult",
    "HubUpload",
    "git_blob_id",
    "publish_to_hub_repo",
]
