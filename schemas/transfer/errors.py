"""The errors of a transfer: what another try may fix, what it cannot, and what a caller sees.

:class:`TransientError` and :class:`PermanentError` are how a source tells the download whether
to try a file again (:data:`TRANSIENT_STATUS` names the HTTP statuses worth another try); the
download turns what is left of them into one :class:`DownloadError`, which carries the
:class:`DownloadReport` of the run. A publish that cannot go as asked raises
:class:`PublishError` (:class:`HubPublishError` for a Hugging Face repository).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from schemas.errors import WarehouseSTLError

#: HTTP statuses worth another try; any other 4xx is final for that file.
TRANSIENT_STATUS = frozenset({408, 425, 429, 500, 502, 503, 504})


class PermanentError(WarehouseSTLError):
    """A failure another try cannot fix (404, oversize, refused path)."""


class TransientError(WarehouseSTLError):
    """A failure worth another try (cut connection, 5xx, checksum mismatch)."""


class SlowTransfer(TransientError):
    """A try that stalled or trickled: the source too slow (counted against the download's
    stall budget)."""


class RangeNotSatisfiable(WarehouseSTLError):
    """The server refused the resume offset (HTTP 416): start the file again."""


class PublishError(WarehouseSTLError, RuntimeError):
    """The corpus cannot be published as asked; ``problems`` lists what is wrong."""

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        super().__init__(message)
        self.problems = list(problems or [])


class HubPublishError(PublishError):
    """The corpus cannot go to the Hub as asked (bad target, card, or a Hub refusal)."""


class DownloadError(WarehouseSTLError, OSError):
    """A download could not complete; ``failures`` maps each failed path to its reason."""

    def __init__(
        self,
        message: str,
        failures: dict[str, str] | None = None,
        report: DownloadReport | None = None,
    ) -> None:
        super().__init__(message)
        self.failures = dict(failures or {})
        self.report = report

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class DownloadReport:
    """What one :func:`download` call did."""

    source: str  # the source as given
    target: Path  # the local corpus folder
    files: int = 0  # files in the selection (requested splits plus corpus-level files)
    downloaded: int = 0  # files transferred and verified in this run
    skipped: int = 0  # files already present with the right size and SHA-256
    resumed: int = 0  # files continued from an earlier ``.part``
    bytes_total: int = 0  # size of the selection according to the manifest
    bytes_transferred: int = 0  # bytes received from the source in this run
    failed: dict[str, str] = field(default_factory=dict)  # path -> reason, for failed files
    manifest_written: bool = False  # the local manifest.json was written (download complete)
    seconds: float = 0.0  # wall time of the call

    def summary(self) -> str:
        """One line for people."""
        mib = self.bytes_transferred / (1 << 20)
        line = (
            f"{self.files} files in {self.target}: {self.downloaded} downloaded "
            f"({mib:.1f} MiB), {self.skipped} already present, {len(self.failed)} failed "
            f"in {self.seconds:.1f} s"
        )
        return line if not self.resumed else f"{line}, {self.resumed} resumed"
