"""Download source for an fsspec URL such as ``s3://bucket/prefix``: fsspec and the protocol's
package (e.g. s3fs) are imported when such a source is opened; credentials and endpoint come
from the usual environment (e.g. ``AWS_ENDPOINT_URL``)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from schemas.manifest import MANIFEST_NAME, ManifestError, safe_relative_path
from schemas.transfer.base import CHUNK, MAX_MANIFEST_BYTES, Fetch
from schemas.transfer.errors import DownloadError, PermanentError, TransientError


@dataclass
class FsspecFetch:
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


class FsspecSource:
    """A corpus under an fsspec URL (``s3://bucket/prefix``, ``gs://…``, ``memory://…``)."""

    def __init__(self, url: str, description: str) -> None:
        try:
            import fsspec  # fsspec is the [s3] and [publish] extras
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
            raise PermanentError(str(exc)) from None
        return f"{self.base}/{path}"

    def _info(self, path: str) -> dict[str, Any]:
        try:
            info = self.fs.info(path)
        except FileNotFoundError:
            raise PermanentError(f"{path} is missing from {self.description}") from None
        except PermissionError as exc:
            raise PermanentError(f"{path}: access denied by {self.description} ({exc})") from None
        except Exception as exc:  # OSError or a store client's own errors
            raise TransientError(f"cannot reach {self.description}: {exc}") from None
        if info.get("type") != "file":
            raise PermanentError(f"{path} is not a file in {self.description}")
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
            raise TransientError(f"{MANIFEST_NAME}: transfer interrupted ({exc})") from None
        if len(data) > MAX_MANIFEST_BYTES:
            raise ManifestError(f"remote manifest is larger than {MAX_MANIFEST_BYTES} bytes")
        return bytes(data)

    @contextmanager
    def open(self, path: str, offset: int) -> Iterator[Fetch]:
        remote = self._remote(path)
        size = self._info(remote).get("size")
        length = size if isinstance(size, int) else None
        try:
            fh = self.fs.open(remote, "rb", block_size=CHUNK)
        except FileNotFoundError:
            raise PermanentError(f"{path} is missing from {self.description}") from None
        except Exception as exc:  # OSError or a store client's own errors
            raise TransientError(f"cannot open {path} on {self.description}: {exc}") from None
        with fh:
            start = min(offset, length) if length is not None else offset
            fh.seek(start)
            yield FsspecFetch(fh, start, length)
