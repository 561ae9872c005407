"""A small real corpus, built once per session with tiny rendering settings.

Every split holds six episodes (a layout of four and a layout of two), four views of 96×144,
one stream frame every 40 steps. Tests that change files work on ``corpus_copy``; the ``kit``
fixture carries the shared settings and small utilities of the corpus tests.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from datagen.build import TINY_CONTENT, BuildConfig, BuildReport, build, tiny_build_args
from schemas.manifest import FileEntry, load_manifest, save_manifest, sha256_file


class CorpusKit:
    """Settings and utilities shared by the corpus builder tests."""

    seed = 3  # build seed of the session corpus
    episodes = 6  # episodes per split of the session corpus
    tiny: dict[str, Any] = dict(TINY_CONTENT)  # the tiny content settings of every test build
    tiny_args: tuple[str, ...] = tuple(tiny_build_args())  # the same settings as CLI options

    def config(self, out: Path, **overrides: Any) -> BuildConfig:
        """A quiet build config with the tiny settings and the session seed."""
        fields: dict[str, Any] = {
            "out": out,
            "episodes": self.episodes,
            "seed": self.seed,
            "progress": False,
            **self.tiny,
        }
        fields.update(overrides)
        return BuildConfig(**fields)

    @staticmethod
    def hashes(root: Path, splits: tuple[str, ...] | None = None) -> dict[str, str]:
        """``path -> sha256`` of the manifest entries of ``splits`` (all when None)."""
        manifest = load_manifest(root)
        return {e.path: e.sha256 for e in manifest.files if splits is None or e.split in splits}

    @staticmethod
    def refresh_entry(root: Path, rel: str, subset: str | None = None) -> None:
        """Make the manifest entry of ``rel`` match the file on disk (adding it if needed)."""
        manifest = load_manifest(root)
        path = root / rel
        old = {e.path: e for e in manifest.files}
        if subset is None:
            subset = old[rel].subset if rel in old else ""
        entry = FileEntry(rel, path.stat().st_size, sha256_file(path), rel.split("/", 1)[0], subset)
        files = [e for e in manifest.files if e.path != rel] + [entry]
        save_manifest(root, replace(manifest, files=files))

    @staticmethod
    def drop_entry(root: Path, rel: str) -> None:
        """Remove ``rel`` from the manifest."""
        manifest = load_manifest(root)
        save_manifest(root, replace(manifest, files=[e for e in manifest.files if e.path != rel]))

    @staticmethod
    def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
        """Run ``datagen ARGS`` in a fresh interpreter, as a user would."""
        return subprocess.run(
            [sys.executable, "-m", "datagen.cli", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )

    @staticmethod
    def error_lines(text: str) -> list[str]:
        """The non-empty lines of ``text`` without pybullet's start-up banner."""
        return [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("pybullet ")]


@pytest.fixture(scope="session")
def kit() -> CorpusKit:
    """Shared settings and utilities of the corpus tests."""
    return CorpusKit()


@pytest.fixture(scope="session")
def built(kit: CorpusKit, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, BuildReport]:
    """The session corpus (all six splits, two local workers) and its build report."""
    root = tmp_path_factory.mktemp("corpus") / "corpus"
    report = build(kit.config(root, workers=2))
    return root, report


@pytest.fixture(scope="session")
def corpus(built: tuple[Path, BuildReport]) -> Path:
    """Root of the session corpus; read it, never change it (use ``corpus_copy``)."""
    return built[0]


@pytest.fixture
def corpus_copy(corpus: Path, tmp_path: Path) -> Path:
    """A private, writable copy of the session corpus."""
    root = tmp_path / "copy"
    shutil.copytree(corpus, root)
    return root
