"""What a source string names, and the source that reads it.

A source is an HTTP(S) base URL (:mod:`~schemas.transfer.http_source`), a local folder or
``file://`` URL (:mod:`~schemas.transfer.folder_source`), an fsspec URL such as
``s3://bucket/prefix`` (:mod:`~schemas.transfer.fsspec_source`), or a Hugging Face dataset
repo ``hf://datasets/ORG/NAME[@revision]`` (:mod:`~schemas.transfer.hub_source`), whose form
:func:`parse_hf_url` checks for downloads and publishes alike.
"""

from __future__ import annotations

import os
import re
import urllib.parse
from pathlib import Path

from schemas.errors import WarehouseSTLError
from schemas.transfer.base import Pace, Source
from schemas.transfer.errors import DownloadError
from schemas.transfer.folder_source import FolderSource
from schemas.transfer.fsspec_source import FsspecSource
from schemas.transfer.http_source import HttpSource
from schemas.transfer.hub_source import HubSource

HF_DEFAULT_ENDPOINT = "https://huggingface.co"
#: The form of a Hugging Face dataset source or target.
HF_URL_FORM = "hf://datasets/ORG/NAME[@revision]"
_HF_SOURCE = re.compile(
    r"^hf://datasets/(?P<repo>[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*)"
    r"(?:@(?P<revision>[^\s@]+))?/?$"
)
# Protocols fsspec knows that make no sense as a corpus source.
_REFUSED_PROTOCOLS = frozenset({"ftp", "sftp", "ssh", "git", "github", "zip", "tar", "data"})
_FSSPEC_HINT_PROTOCOLS = frozenset({"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "memory"})


def resolve_source(source: str) -> tuple[str, dict[str, str]]:
    """The HTTP base URL, local folder or fsspec URL a source names, and the headers to send.

    ``hf://datasets/ORG/NAME[@revision]`` maps to
    ``{HF_ENDPOINT}/datasets/ORG/NAME/resolve/{revision}`` for display only: such sources are
    read through ``huggingface_hub``, which sends the token itself.
    """
    if source.startswith("hf://"):
        repo, revision = parse_hf_url(source)
        endpoint = os.environ.get("HF_ENDPOINT", "").strip() or HF_DEFAULT_ENDPOINT
        quoted = urllib.parse.quote(revision or "main", safe="")
        return f"{endpoint.rstrip('/')}/datasets/{repo}/resolve/{quoted}", {}
    if source.startswith(("http://", "https://")):
        return source.rstrip("/"), {}
    if source.startswith("file://"):
        parsed = urllib.parse.urlsplit(source)
        if parsed.netloc not in ("", "localhost"):
            raise DownloadError(f"file:// source must name a local path: {source!r}")
        return urllib.parse.unquote(parsed.path), {}
    if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", source):
        protocol = source.split("://", 1)[0]
        if not _known_fsspec_protocol(protocol):
            raise DownloadError(
                f"unsupported source {source!r} (use an http(s):// URL, a folder, file://, "
                "hf://datasets/ORG/NAME or an fsspec URL such as s3://bucket/prefix)"
            )
        return source.rstrip("/"), {}
    return source, {}


def match_hf_url(url: str) -> tuple[str, str | None] | None:
    """``hf://datasets/ORG/NAME[@revision]`` -> (``ORG/NAME``, revision or None); None for
    any other text."""
    match = _HF_SOURCE.match(url)
    return None if match is None else (match.group("repo"), match.group("revision"))


def parse_hf_url(
    url: str, what: str = "source", error: type[WarehouseSTLError] = DownloadError
) -> tuple[str, str | None]:
    """``hf://datasets/ORG/NAME[@revision]`` -> (``ORG/NAME``, revision or None).

    Args:
        url: The text to parse.
        what: What the URL is to the caller (``source``, ``target``), named in the error.
        error: The error raised for any other text (a :class:`DownloadError` by default).

    Raises:
        WarehouseSTLError: ``error``, naming ``url`` and the expected form.
    """
    parsed = match_hf_url(url)
    if parsed is None:
        raise error(f"bad Hugging Face {what} {url!r} (expected {HF_URL_FORM})")
    return parsed


def _known_fsspec_protocol(protocol: str) -> bool:
    """Whether fsspec (when installed) knows ``protocol``; ``ftp`` and the like are refused."""
    if protocol in _REFUSED_PROTOCOLS:
        return False
    try:
        from fsspec.registry import known_implementations, registry  # the [s3] extra
    except ImportError:
        return protocol in _FSSPEC_HINT_PROTOCOLS  # opened later, with the install hint
    return protocol in known_implementations or protocol in registry


def open_source(source: str, pace: Pace | None = None) -> Source:
    """The source that reads ``source`` (nothing is fetched yet but what naming it needs:
    an ``hf://`` source resolves its revision and lists its files).

    Raises:
        DownloadError: a source that cannot be opened (unknown scheme, missing folder, an
            optional package not installed, a repository not found).
    """
    base, _ = resolve_source(source)
    if source.startswith("hf://"):
        return HubSource(*parse_hf_url(source), source)
    if base.startswith(("http://", "https://")):
        return HttpSource(base, source, pace)
    if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", base):
        return FsspecSource(base, source)
    root = Path(base).expanduser()
    if not root.is_dir():
        raise DownloadError(f"source folder {root} does not exist")
    return FolderSource(root.resolve(), source)
