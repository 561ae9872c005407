"""Download source for ``hf://datasets/ORG/NAME[@revision]``, read through ``huggingface_hub``.

The revision is resolved to a commit once (:meth:`HfApi.resolve_revision`), and the manifest and
every file are fetched at that commit, so a publish in between cannot mix two versions. The
token is ``huggingface_hub.get_token()``'s: ``HF_TOKEN`` when set, else the one saved by
``hf auth login``. Files go through the Hugging Face cache (``HF_HOME``, shared with
``datasets``) and are then hard-linked into the target folder (copied where the two are on
different file systems), after the same size and SHA-256 checks as any other source. With
``HF_HUB_OFFLINE=1`` nothing is asked of the Hub: the revision, the manifest and the files come
from the cache, or the download fails naming what is missing.

Before a byte moves, the repository's file list at the commit is read (online): a file whose
size there differs from the manifest's is refused without being fetched.

``huggingface_hub`` is imported only here, when an ``hf://`` source is opened.
"""

from __future__ import annotations

import errno
import functools
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from schemas.manifest import MANIFEST_NAME, FileEntry, ManifestError, sha256_file
from schemas.transfer.base import MAX_MANIFEST_BYTES, FileFetch, Identity, identity, part_path
from schemas.transfer.errors import TRANSIENT_STATUS, DownloadError, PermanentError, TransientError

_LINK_FALLBACK = frozenset({errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EACCES})
_LOGIN_HINT = "not logged in: run `hf auth login` or set HF_TOKEN"


def _import_hub() -> Any:
    try:
        import huggingface_hub  # huggingface_hub is the [hub] extra
    except ImportError:
        raise DownloadError(
            "hf:// sources need huggingface_hub: pip install 'warehouse-stl[hub]'"
        ) from None
    return huggingface_hub


def _one_line(exc: BaseException) -> str:
    return " ".join(line.strip() for line in str(exc).splitlines() if line.strip())[:300]


class HubSource:
    """A Hugging Face dataset repository pinned at one commit (a :mod:`schemas.transfer`
    source)."""

    def __init__(self, repo_id: str, revision: str | None, source: str) -> None:
        hub = _import_hub()
        from huggingface_hub import constants  # the [hub] extra, as in _import_hub
        from huggingface_hub.errors import (
            HfHubHTTPError,
            RepositoryNotFoundError,
            RevisionNotFoundError,
            RevisionResolutionError,
        )

        self.repo_id = repo_id
        self.offline = bool(constants.is_offline_mode())
        self.token: str | None = hub.get_token()
        self._hub = hub
        api = hub.HfApi(token=self.token)
        wanted = revision or "main"
        try:
            resolved = api.resolve_revision(repo_id, repo_type="dataset", revision=revision)
        except RevisionResolutionError:
            why = "HF_HUB_OFFLINE is set" if self.offline else "the Hub cannot be reached"
            raise DownloadError(
                f"cannot resolve {source}: {why} and revision {wanted!r} of {repo_id} is not in "
                f"the Hugging Face cache ({constants.HF_HUB_CACHE})"
            ) from None
        except RevisionNotFoundError:
            raise DownloadError(f"{source}: no revision {wanted!r} in {repo_id}") from None
        except RepositoryNotFoundError:
            hint = f" ({_LOGIN_HINT})" if not self.token else ""
            raise DownloadError(
                f"{source}: dataset repository {repo_id} not found or not readable{hint}"
            ) from None
        except HfHubHTTPError as exc:
            raise DownloadError(f"{source}: {_one_line(exc)}") from None
        self.commit: str = resolved.resolved
        self.description = f"{source} at {self.commit[:12]}"
        self._sizes: dict[str, int] | None = None
        if not self.offline:
            from huggingface_hub.hf_api import RepoFile  # the [hub] extra

            try:
                tree = api.list_repo_tree(
                    repo_id, repo_type="dataset", revision=self.commit, recursive=True
                )
                self._sizes = {f.path: f.size for f in tree if isinstance(f, RepoFile)}
            except (HfHubHTTPError, OSError) as exc:
                raise DownloadError(f"cannot list {self.description}: {_one_line(exc)}") from None

    # ----------------------------------------------------------------- fetching

    def _check_size(self, path: str, expected: int | None) -> None:
        if self._sizes is None:
            return
        size = self._sizes.get(path)
        if size is None:
            raise PermanentError(f"{path} is not in {self.description}")
        if expected is None and size > MAX_MANIFEST_BYTES:
            raise ManifestError(f"remote manifest is larger than {MAX_MANIFEST_BYTES} bytes")
        if expected is not None and size != expected:
            raise PermanentError(
                f"{path}: {size} bytes in {self.description}, the manifest says {expected}"
            )

    def _cached(self, path: str) -> tuple[Path, bool]:
        """The file at the pinned commit in the Hugging Face cache (fetched when missing), and
        whether it was there already."""
        from huggingface_hub import try_to_load_from_cache  # the [hub] extra
        from huggingface_hub.errors import (
            EntryNotFoundError,
            HfHubHTTPError,
            LocalEntryNotFoundError,
            RepositoryNotFoundError,
        )

        hit = try_to_load_from_cache(self.repo_id, path, revision=self.commit, repo_type="dataset")
        try:
            local = self._hub.hf_hub_download(
                self.repo_id,
                path,
                repo_type="dataset",
                revision=self.commit,
                token=self.token,
                tqdm_class=_silent_tqdm(),
            )
        except LocalEntryNotFoundError:
            why = "HF_HUB_OFFLINE is set" if self.offline else "the Hub cannot be reached"
            raise (PermanentError if self.offline else TransientError)(
                f"{path}: {why} and it is not in the Hugging Face cache"
            ) from None
        except RepositoryNotFoundError:
            hint = f" ({_LOGIN_HINT})" if not self.token else ""
            raise PermanentError(f"{path}: repository not readable{hint}") from None
        except EntryNotFoundError:
            raise PermanentError(f"{path} is not in {self.description}") from None
        except HfHubHTTPError as exc:
            status = exc.response.status_code if exc.response is not None else 0
            kind = TransientError if status in TRANSIENT_STATUS else PermanentError
            raise kind(f"{path}: {_one_line(exc)}") from None
        except OSError as exc:
            raise TransientError(f"{path}: {_one_line(exc)}") from None
        except Exception as exc:  # the client's transport errors (httpx) are not OSErrors
            if type(exc).__module__.split(".")[0] in ("httpx", "httpx2", "httpcore"):
                raise TransientError(f"{path}: {_one_line(exc)}") from None
            raise
        return Path(os.path.realpath(local)), isinstance(hit, str)

    def read_manifest(self) -> bytes:
        """The manifest at the pinned commit (refused unread when it is too large)."""
        self._check_size(MANIFEST_NAME, None)
        local, _ = self._cached(MANIFEST_NAME)
        if local.stat().st_size > MAX_MANIFEST_BYTES:
            raise ManifestError(f"remote manifest is larger than {MAX_MANIFEST_BYTES} bytes")
        return local.read_bytes()

    def place(self, entry: FileEntry, target: Path) -> tuple[Identity, int] | None:
        """Put the verified file of ``entry`` at ``target`` as a hard link to the cache:
        (identity of the file, bytes fetched from the Hub), or None where no link can be made
        (the caller then copies through :meth:`open`)."""
        self._check_size(entry.path, entry.bytes)
        local, was_cached = self._cached(entry.path)
        tmp = part_path(target)
        if tmp.is_symlink():
            raise PermanentError(f"refusing to write through a link: {tmp}")
        tmp.unlink(missing_ok=True)
        try:
            os.link(local, tmp)
        except OSError as exc:
            if exc.errno in _LINK_FALLBACK:
                return None
            raise
        # Checked through the link: what is checked is what stays.
        if tmp.stat().st_size != entry.bytes or sha256_file(tmp) != entry.sha256:
            tmp.unlink(missing_ok=True)
            raise PermanentError(
                f"{entry.path}: the file of {self.description} (in the Hugging Face cache at "
                f"{local}) does not match the manifest's size and SHA-256"
            )
        ident = identity(tmp)
        os.replace(tmp, target)
        return ident, 0 if was_cached else entry.bytes

    @contextmanager
    def open(self, path: str, offset: int) -> Iterator[FileFetch]:
        """The cached file at the pinned commit, from ``offset`` on."""
        local, _ = self._cached(path)
        with open(local, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            start = min(offset, size)
            fh.seek(start)
            yield FileFetch(fh, start, size)


@functools.cache
def _silent_tqdm() -> Any:
    """A tqdm class that draws nothing: the download shows one bar for all files."""
    from tqdm.auto import tqdm  # tqdm is no dependency of schemas (huggingface_hub's is)

    class _Silent(tqdm):  # type: ignore[misc, valid-type]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            kwargs["disable"] = True
            super().__init__(*args, **kwargs)

    return _Silent
