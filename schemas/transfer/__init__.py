"""Download a published corpus: verified, resumable, parallel, and safe against its source.

The public API of :mod:`schemas.transfer.downloader`, re-exported.
"""

from schemas.transfer.downloader import *  # noqa: F403
from schemas.transfer.downloader import __all__  # noqa: F401
from schemas.transfer.downloader import match_hf_url  # noqa: F401
