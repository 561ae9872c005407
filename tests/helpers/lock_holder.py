"""Another process that holds a folder's lock, as a second command running beside a test's."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

_HOLD = textwrap.dedent(
    """
    import sys
    from schemas.locks import folder_lock
    with folder_lock(sys.argv[1], sys.argv[2], shared=sys.argv[3] == "shared"):
        print("held", flush=True)
        sys.stdin.read()
    """
)


@contextlib.contextmanager
def held(
    root: str | os.PathLike[str], what: str = "datagen export", *, shared: bool = False
) -> Iterator[int]:
    """Hold the lock of ``root`` in a child process for the ``with`` block; yields its PID."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    mode = "shared" if shared else "exclusive"
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(root), what, mode],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        yield proc.pid
    finally:
        proc.communicate("", timeout=30)
