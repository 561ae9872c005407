"""Download source for an HTTP(S) base URL: ``<url>/manifest.json`` and ``<url>/<path>``,
resumed with ``Range`` requests, redirects followed to HTTP(S) URLs only (standard library
only)."""

from __future__ import annotations

import http.client
import re
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from schemas.manifest import MANIFEST_NAME, ManifestError
from schemas.transfer.base import CHUNK, MAX_MANIFEST_BYTES, Fetch, Pace, RateCheck
from schemas.transfer.errors import (
    TRANSIENT_STATUS,
    PermanentError,
    RangeNotSatisfiable,
    TransientError,
)

_USER_AGENT = "warehouse-stl-download/1"


@dataclass
class HttpFetch:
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


class HttpRedirect(urllib.request.HTTPRedirectHandler):
    """Follows redirects to HTTP(S) URLs only."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):  # type: ignore[override]
        scheme = urllib.parse.urlsplit(urllib.parse.urljoin(req.full_url, newurl)).scheme
        if scheme not in ("http", "https"):
            raise PermanentError(f"refusing a redirect to {scheme or 'no'} scheme: {newurl!r}")
        return super().redirect_request(req, fp, code, msg, headers, newurl)


class HttpSource:
    def __init__(self, base: str, description: str, pace: Pace | None = None) -> None:
        self.base = base.rstrip("/")
        self.description = description
        self.pace = pace or Pace()
        self._opener = urllib.request.build_opener(HttpRedirect)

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
                raise RangeNotSatisfiable() from None
            kind = TransientError if exc.code in TRANSIENT_STATUS else PermanentError
            raise kind(f"HTTP {exc.code} {exc.reason} for {url}") from None
        except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
            reason = getattr(exc, "reason", exc)
            raise TransientError(f"cannot reach {url}: {reason}") from None

    def read_manifest(self) -> bytes:
        with self._request(MANIFEST_NAME) as resp:
            check = RateCheck(self.pace, MANIFEST_NAME)
            data = bytearray()
            try:
                while len(data) <= MAX_MANIFEST_BYTES:
                    block = resp.read1(min(CHUNK, MAX_MANIFEST_BYTES + 1 - len(data)))
                    if not block:
                        break
                    data += block
                    check.add(len(block), 0)
            except (OSError, http.client.HTTPException) as exc:
                raise TransientError(f"{MANIFEST_NAME}: transfer interrupted ({exc})") from None
            if getattr(resp, "length", None):  # bytes the server announced and never sent
                raise TransientError(f"{MANIFEST_NAME}: connection ended {resp.length} bytes early")
        if len(data) > MAX_MANIFEST_BYTES:
            raise ManifestError(f"remote manifest is larger than {MAX_MANIFEST_BYTES} bytes")
        return bytes(data)

    @contextmanager
    def open(self, path: str, offset: int) -> Iterator[Fetch]:
        resp = self._request(path, offset)
        try:
            start = 0
            if resp.status == 206:
                start = _content_range_start(resp.headers.get("Content-Range"))
            elif resp.status != 200:
                raise TransientError(f"unexpected HTTP {resp.status} for {path}")
            length = resp.headers.get("Content-Length")
            total = start + int(length) if length and length.isdigit() else None
            yield HttpFetch(resp, start, total)
        finally:
            resp.close()


def _content_range_start(value: str | None) -> int:
    match = re.match(r"^bytes (\d+)-\d+/(?:\d+|\*)$", value or "")
    if not match:
        raise TransientError(f"partial response without a valid Content-Range ({value!r})")
    return int(match.group(1))
