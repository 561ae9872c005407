"""``scripts/setup.sh --dry-run``: which torch the set-up installs, from where, in each case."""

from __future__ import annotations

import functools
import http.server
import os
import socket
import subprocess
import sys
import threading
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SETUP = ROOT / "scripts" / "setup.sh"


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wheel(folder: Path, version: str) -> Path:
    """A minimal wheel of ``torch`` at ``version``: enough metadata for pip to resolve it."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"torch-{version}-py3-none-any.whl"
    info = f"torch-{version}.dist-info"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(f"{info}/METADATA", f"Metadata-Version: 2.1\nName: torch\nVersion: {version}\n")
        zf.writestr(
            f"{info}/WHEEL", "Wheel-Version: 1.0\nRoot-Is-Purelib: true\nTag: py3-none-any\n"
        )
        zf.writestr(f"{info}/RECORD", "")
    return path


def _setup(tmp_path: Path, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """The script in dry-run mode, pip confined to ``env``'s sources (no index by default)."""
    base = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "WSTL_"))}
    base.update(
        PYTHON=sys.executable,
        PIP_NO_INDEX="1",
        PIP_FIND_LINKS=str(tmp_path / "no-wheels"),
        PIP_CONFIG_FILE=os.devnull,
        WSTL_TORCH_CPU_INDEX=f"http://127.0.0.1:{_closed_port()}/whl/cpu",
    )
    base.update(env)
    return subprocess.run(
        ["bash", str(SETUP), "--dry-run", *args], capture_output=True, text=True, env=base
    )


@pytest.fixture
def cpu_index(tmp_path: Path) -> Iterator[str]:
    """A reachable package index with a ``torch/`` page, served on loopback."""
    root = tmp_path / "index"
    (root / "whl" / "cpu" / "torch").mkdir(parents=True)
    (root / "whl" / "cpu" / "torch" / "index.html").write_text("<html></html>")
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(root))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/whl/cpu"
    finally:
        server.shutdown()
        server.server_close()


def test_a_reachable_cpu_index_is_used(tmp_path: Path, cpu_index: str) -> None:
    _wheel(tmp_path / "wheels", "2.13.0+cpu")  # the index wins over a local wheel
    done = _setup(tmp_path, WSTL_TORCH_CPU_INDEX=cpu_index, PIP_FIND_LINKS=str(tmp_path / "wheels"))
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == [
        f"torch: the CPU build from PyTorch's CPU index {cpu_index}",
        f"pip install torch==2.13.0 --index-url {cpu_index}",
    ]


def test_without_the_index_a_local_cpu_wheel_is_used(tmp_path: Path) -> None:
    wheel = _wheel(tmp_path / "wheels", "2.13.0+cpu")
    done = _setup(tmp_path, PIP_FIND_LINKS=str(tmp_path / "wheels"))
    assert done.returncode == 0, done.stderr
    first, second = done.stdout.splitlines()
    assert (
        first.startswith("torch: the CPU wheel file://") and wheel.name.replace("+", "%2B") in first
    )
    assert "cannot be reached" in first
    assert second == "pip install torch==2.13.0+cpu"


@pytest.mark.parametrize("wheels", [[], ["2.13.0"]], ids=["no-wheel", "cuda-wheel-only"])
def test_without_the_index_or_a_local_cpu_wheel_it_stops(tmp_path: Path, wheels: list[str]) -> None:
    for version in wheels:
        _wheel(tmp_path / "wheels", version)
    done = _setup(tmp_path, PIP_FIND_LINKS=str(tmp_path / "wheels"))
    assert done.returncode == 1 and done.stdout == ""
    assert len(done.stderr.splitlines()) == 1
    assert "cannot be reached" in done.stderr and "--cuda" in done.stderr


@pytest.mark.parametrize("how", [("--cuda",), ()], ids=["flag", "env"])
def test_the_cuda_build_only_when_asked(tmp_path: Path, cpu_index: str, how: tuple[str]) -> None:
    env = {"WSTL_TORCH_CPU_INDEX": cpu_index} | ({} if how else {"WSTL_TORCH": "cuda"})
    done = _setup(tmp_path, *how, **env)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == [
        "torch: the CUDA build from PyPI (with its CUDA packages)",
        "pip install torch==2.13.0",
    ]


def test_bad_choices_are_one_line_errors(tmp_path: Path) -> None:
    for args, env in [(("--gpu",), {}), ((), {"WSTL_TORCH": "rocm"})]:
        done = _setup(tmp_path, *args, **env)
        assert done.returncode == 2 and len(done.stderr.splitlines()) == 1, done.stderr
