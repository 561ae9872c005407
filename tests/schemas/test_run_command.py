"""``run_command``: a closed output pipe ends a verb quietly; Ctrl-C prints its message."""

from __future__ import annotations

import subprocess
import sys

from schemas.cli import EXIT_BROKEN_PIPE, EXIT_INTERRUPTED, run_command

_LOUD = """
import sys
from schemas.cli import run_command

def loud(_args):
    for _ in range(20000):
        print("a line of output for a reader that has gone")
    return 0

sys.exit(run_command("datagen info", loud, None))
"""


def test_output_into_a_closed_pipe_exits_quietly() -> None:
    """``datagen info --json | head -1``: the reader goes, the command ends without a word."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _LOUD], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.readline()
    proc.stdout.close()  # as head does after its line
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == EXIT_BROKEN_PIPE
    assert err == ""


def test_ctrl_c_prints_the_interrupts_message(capsys) -> None:
    def stopped(_args: object) -> int:
        raise KeyboardInterrupt("interrupted: 3 of 9 episode(s) are on disk")

    def plain(_args: object) -> int:
        raise KeyboardInterrupt

    assert run_command("datagen build", stopped, None) == EXIT_INTERRUPTED  # type: ignore[arg-type]
    assert capsys.readouterr().err == "datagen build: interrupted: 3 of 9 episode(s) are on disk\n"
    assert run_command("smsp train", plain, None) == EXIT_INTERRUPTED  # type: ignore[arg-type]
    assert capsys.readouterr().err == "smsp train: interrupted\n"
