"""Transfers of a corpus in both directions: download a published corpus (verified, resumable,
parallel, and safe against its source) and publish one to a folder, an fsspec URL or the Hub.

A source is an HTTP(S) base URL (``<url>/manifest.json``, ``<url>/<path>``), a local folder
(or ``file://`` URL), an fsspec URL such as ``s3://bucket/prefix`` (fsspec and the protocol's
package, e.g. s3fs, installed; credentials and endpoint from the usual environment, e.g.
``AWS_ENDPOINT_URL``), or a Hugging Face dataset repo ``hf://datasets/ORG/NAME[@revision]``,
read through ``huggingface_hub`` at one resolved commit.

Everything the source says is untrusted: the manifest is validated before any file moves,
every path stays inside the target folder, no file may grow past the size the manifest gives
it, and every file is checked against its SHA-256 before it takes its final name; an
interrupted download resumes from its ``.part`` files, and the local ``manifest.json`` is
written last (:mod:`schemas.transfer.downloader`).

The modules build on one another in one direction: :mod:`~schemas.transfer.errors` (what
another try may fix, what it cannot) <- :mod:`~schemas.transfer.base` (what every source
shares) <- one module per source kind (:mod:`~schemas.transfer.folder_source`,
:mod:`~schemas.transfer.http_source`, :mod:`~schemas.transfer.fsspec_source`,
:mod:`~schemas.transfer.hub_source`) <- :mod:`~schemas.transfer.sources` (what a source string
names, the ``hf://`` form included) <- :mod:`~schemas.transfer.downloader` (the download and
its command line) <- :mod:`~schemas.transfer.publisher` (a publish to a folder, ``file://`` or
an fsspec URL: temporary names, files of the same content skipped, stale files removed) <-
:mod:`~schemas.transfer.hub_publisher` (a publish to ``hf://datasets/ORG/NAME[@revision]``: the
Hub's commits and the release tag).

HTTP(S) and folder sources use only the standard library and :mod:`schemas.manifest` (tqdm for
a progress bar when it is installed); ``hf://`` needs ``huggingface_hub`` and other URLs
``fsspec``, imported only when such a source or target is opened.
"""

from schemas.transfer.base import (
    MAX_MANIFEST_BYTES,
    MIN_RATE,
    PART_SUFFIX,
    RATE_WINDOW_S,
    STALL_TIMEOUT_S,
    byte_bar,
    part_path,
)
from schemas.transfer.downloader import (
    DEFAULT_SOURCE,
    DEFAULT_SOURCE_HINT,
    STALL_BUDGET_S,
    add_download_arguments,
    default_target,
    download,
    run_download,
)
from schemas.transfer.errors import (
    TRANSIENT_STATUS,
    DownloadError,
    DownloadReport,
    HubPublishError,
    PermanentError,
    PublishError,
    TransientError,
)
from schemas.transfer.hub_publisher import HubResult, HubUpload, publish_to_hub_repo
from schemas.transfer.publisher import PublishCounts, PublishItem, check_target, publish_files
from schemas.transfer.sources import (
    HF_DEFAULT_ENDPOINT,
    HF_URL_FORM,
    match_hf_url,
    open_source,
    parse_hf_url,
    resolve_source,
)

__all__ = [
    "DEFAULT_SOURCE",
    "DEFAULT_SOURCE_HINT",
    "HF_DEFAULT_ENDPOINT",
    "HF_URL_FORM",
    "MAX_MANIFEST_BYTES",
    "MIN_RATE",
    "PART_SUFFIX",
    "RATE_WINDOW_S",
    "STALL_BUDGET_S",
    "STALL_TIMEOUT_S",
    "TRANSIENT_STATUS",
    "DownloadError",
    "DownloadReport",
    "HubPublishError",
    "HubResult",
    "HubUpload",
    "PermanentError",
    "PublishCounts",
    "PublishError",
    "PublishItem",
    "TransientError",
    "add_download_arguments",
    "byte_bar",
    "check_target",
    "default_target",
    "download",
    "match_hf_url",
    "open_source",
    "parse_hf_url",
    "part_path",
    "publish_files",
    "publish_to_hub_repo",
    "resolve_source",
    "run_download",
]
