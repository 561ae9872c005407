"""The machine-readable figures file every benchmark writes next to what it prints.

Each benchmark takes ``--json PATH`` (default ``results/benchmarks/<name>.json`` in the
repository; ``--json -`` writes none) and writes one JSON object::

    {"benchmark": "bench_stl", "figures": {...}, "run": {...}}

``figures`` holds the measured values, unrounded, under the names the printed tables use;
``run`` says what was measured and where: the command line, the package and generator version,
the git commit at the start (and whether the measured code, tracked files of the packages and
``benchmarks/``, differed from it), the date (UTC), the machine (CPU
cores, platform, Python, torch where loaded), the load average (1, 5, 15 min) at the start and
at the end, whether the machine was under load at the start (1-minute load average at least
half the cores: another process held a core), the wall time and the CPU time of the process.
``tests/test_figures.py`` checks the figures quoted in the README, the dataset card and
``docs/`` against these files.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
#: The folders whose code a benchmark measures: ``commit_dirty`` says whether they differed.
CODE = ("benchmarks", "schemas", "datagen", "loaders", "models", "pyproject.toml")
#: Where the benchmarks' figures files live, one per benchmark.
RESULTS = REPO / "results" / "benchmarks"


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def under_load(load: list[float] | None, cores: int | None) -> bool | None:
    """Whether another process held a core: the 1-minute load average at least half the cores.

    Args:
        load: the load average (1, 5, 15 min), or None where the system has none.
        cores: the number of CPU cores.

    Returns:
        True or False, or None where either is unknown.
    """
    if load is None or not cores:
        return None
    return load[0] >= 0.5 * cores


def _git(*args: str) -> str | None:
    try:
        proc = subprocess.run(
            ["git", "-C", str(REPO), *args], capture_output=True, text=True, timeout=30
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


class FiguresFile:
    """Collects a benchmark's run facts from its start and writes its figures file.

    Args:
        name: the benchmark's name (``bench_stl``), also the default file's stem.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self.started = time.perf_counter()
        self.cpu_started = time.process_time()
        self.date = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
        self.load_start = _loadavg()
        # The code measured is the code at the start: a commit made while a long run goes on
        # is not that run's.
        self.commit = _git("rev-parse", "HEAD")
        self.dirty = _git("status", "--porcelain", "--untracked-files=no", "--", *CODE)

    def add_argument(self, parser: argparse.ArgumentParser) -> None:
        """Add ``--json PATH`` to ``parser``."""
        parser.add_argument(
            "--json",
            default=self.default_json(),
            metavar="PATH",
            help="write the figures here as JSON (default: under results/benchmarks/ in the "
            "repository; '-' for none)",
        )

    def default_json(self, stem: str | None = None) -> str:
        """The default ``--json`` value: ``results/benchmarks/<stem or name>.json``, a path
        relative to the repository root (any other relative path is the working folder's)."""
        return str((RESULTS / f"{stem or self.name}.json").relative_to(REPO))

    def variant(self, path: str, stem: str) -> str:
        """``path``, or where it is the default, the default of a variant (another mode)."""
        return self.default_json(stem) if path == self.default_json() else path

    def run_facts(self, settings: dict[str, Any] | None = None) -> dict[str, Any]:
        """The ``run`` block: command, versions, commit, date, machine, load and wall time."""
        from schemas import __version__

        cores = os.cpu_count()
        machine: dict[str, Any] = {
            "cpu_count": cores,
            "platform": platform.platform(),
            "python": platform.python_version(),
        }
        if "torch" in sys.modules:
            machine["torch"] = sys.modules["torch"].__version__
            machine["torch_threads"] = sys.modules["torch"].get_num_threads()
        return {
            "command": " ".join(["python", f"benchmarks/{self.name}.py", *sys.argv[1:]]),
            "package_version": __version__,
            "generator_version": __version__,
            "commit": self.commit,
            "commit_dirty": None if self.dirty is None else bool(self.dirty),
            "date": self.date,
            "machine": machine,
            "load_average": {"start": self.load_start, "end": _loadavg()},
            "under_load": under_load(self.load_start, cores),
            "nice": os.nice(0) if hasattr(os, "nice") else None,
            "wall_s": round(time.perf_counter() - self.started, 3),
            # CPU seconds of this process (not of its children): against wall_s, the share
            # of a core the benchmark got.
            "cpu_s": round(time.process_time() - self.cpu_started, 3),
            "settings": settings or {},
        }

    def write(
        self, path: str | None, figures: dict[str, Any], settings: dict[str, Any] | None = None
    ) -> Path | None:
        """Write ``{"benchmark", "figures", "run"}`` to ``path`` (temp file, then rename).

        Args:
            path: the ``--json`` value, or ``-`` for none; a path in ``results/benchmarks/``
                is the repository's, any other relative path the working folder's.
            figures: the measured values.
            settings: the benchmark's options (its parsed arguments).

        Returns:
            The file written, or None for ``-``.
        """
        if path in (None, "", "-"):
            return None
        out = Path(path)
        if not out.is_absolute() and out.parent == RESULTS.relative_to(REPO):
            out = REPO / out
        out.parent.mkdir(parents=True, exist_ok=True)
        doc = {"benchmark": self.name, "figures": figures, "run": self.run_facts(settings)}
        text = json.dumps(doc, indent=2, ensure_ascii=False, default=_plain) + "\n"
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
            os.replace(tmp, out)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        print(f"\nfigures written to {out}", file=sys.stderr)
        return out


def _plain(value: Any) -> Any:
    """JSON for numpy scalars and arrays, paths and other odd values."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return str(value)


def settings_of(args: argparse.Namespace) -> dict[str, Any]:
    """The parsed options, less ``--json`` itself."""
    return {k: v for k, v in vars(args).items() if k != "json"}
