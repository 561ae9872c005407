"""``datagen view`` where no viewer can open: one line and a non-zero exit, ``--save`` works."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from schemas.rerun_logging import (
    ViewerUnavailableError,
    display_problem,
    relay_url,
    spawn_viewer,
)

pytest.importorskip("rerun")

_DISPLAY_VARIABLES = ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")
linux_only = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="the display check is made on Linux"
)


def _headless_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in _DISPLAY_VARIABLES}
    env["RERUN_ANALYTICS"] = "0"
    return env


def _datagen(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "datagen.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_display_problem_reads_the_display_variables() -> None:
    assert display_problem({}, "linux") is not None
    assert display_problem({"DISPLAY": ""}, "linux") is not None
    assert display_problem({"DISPLAY": ":0"}, "linux") is None
    assert display_problem({"WAYLAND_DISPLAY": "wayland-0"}, "linux") is None
    assert display_problem({}, "darwin") is None


def test_relay_url_takes_a_port_or_a_relay_url() -> None:
    assert relay_url("9877") == ("rerun+http://127.0.0.1:9877/relay", "127.0.0.1", 9877)
    assert relay_url("rerun+http://10.0.0.2:9000/relay")[1:] == ("10.0.0.2", 9000)
    with pytest.raises(ViewerUnavailableError, match="--connect wants"):
        relay_url("http://10.0.0.2:9000")


@linux_only
def test_view_without_a_display_fails_in_one_line(corpus: Path) -> None:
    episode = corpus / "train/train_000000.mcap"
    result = _datagen("view", str(episode), env=_headless_env())
    assert result.returncode == 2
    assert result.stdout == ""
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("datagen view: error: cannot open the Rerun viewer: ")
    assert "--save FILE.rrd" in lines[0] and "datagen render" in lines[0]


def test_view_connect_to_nothing_fails_in_one_line(corpus: Path) -> None:
    port = _free_port()
    episode = corpus / "train/train_000000.mcap"
    result = _datagen("view", str(episode), "--connect", str(port), env=_headless_env())
    assert result.returncode == 2
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert lines == [
        f"datagen view: error: no Rerun viewer or relay listens at "
        f"rerun+http://127.0.0.1:{port}/relay" + lines[0].split("/relay", 1)[1]
    ]
    assert "--save FILE.rrd" in lines[0]


def test_view_save_writes_a_recording_without_a_display(corpus: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep.rrd"
    result = _datagen(
        "view", str(corpus / "train/train_000000.mcap"), "--save", str(out), env=_headless_env()
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"saved {out}"
    assert out.stat().st_size > 10_000
    assert out.read_bytes()[:4] == b"RRF2"  # a Rerun recording


@linux_only
def test_a_viewer_that_cannot_open_its_window_is_an_error(monkeypatch, tmp_path: Path) -> None:
    # An X display nobody serves: the viewer starts, fails to open its window and exits.
    monkeypatch.setenv("DISPLAY", ":4242")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("XAUTHORITY", str(tmp_path / "none"))
    with pytest.raises(ViewerUnavailableError, match="the Rerun viewer did not start: it "):
        spawn_viewer(port=_free_port(), hint="; HINT")
