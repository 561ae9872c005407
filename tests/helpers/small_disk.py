"""Commands run on a small disk: a tmpfs mounted in a private mount namespace (``unshare``),
so that a test meets ``ENOSPC`` as a user on a full disk would, without root."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest


@cache
def available() -> bool:
    """Whether this machine lets an unprivileged process mount a tmpfs of its own."""
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt 2>/dev/null"],
        capture_output=True,
        check=False,
    )
    return probe.returncode == 0


def require() -> None:
    """Skip the calling test where no small disk can be mounted."""
    if not available():
        pytest.skip("cannot mount a tmpfs in a user namespace here")


def run(mount: Path, size: str, script: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the Python ``script`` with a fresh tmpfs of ``size`` (``20m``) mounted on the
    folder ``mount`` (made if missing); what the script leaves there is gone afterwards, so
    it checks the results itself (and prints them)."""
    mount.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    shell = f'mount -t tmpfs -o size={size} tmpfs "$1" && exec "$2" -c "$3"'
    return subprocess.run(
        ["unshare", "-rm", "sh", "-c", shell, "sh", str(mount), sys.executable, script],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        check=False,
    )
