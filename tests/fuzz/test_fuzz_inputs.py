"""Fuzzing the other untrusted inputs: manifests, download servers and STL formulas.

- hostile manifests (a real manifest's JSON mutated) are parsed, listed by ``EpisodeDataset``
  and downloaded from a folder source: a ``ManifestError`` before anything is written, a
  ``DownloadError``, or a download whose files are exactly the listed ones, verified;
- loopback HTTP servers that trickle, stall, reset, send a wrong length, redirect (in a loop,
  to ``file://``, to another server), corrupt, oversize or refuse ranges: a ``DownloadError``
  (no local manifest) or a complete verified download, each within seconds;
- formulas from a grammar-aware mutator: an ``StlSyntaxError`` or a formula that prints back
  to itself.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.helpers import fuzz_campaigns as fc


def _check(report: fc.Report) -> None:
    assert report.inputs > 0
    assert report.others == 0, "\n".join(report.problems())
    outcomes = {k for t in report.readers.values() for k in t.outcomes}
    assert any(k.startswith("error") for k in outcomes), outcomes
    assert "ok" in outcomes, outcomes


@pytest.mark.parametrize(
    ("n", "downloads"), [(200, 25), pytest.param(5000, 400, marks=pytest.mark.slow)]
)
def test_hostile_manifests(real_corpus: Path, tmp_path: Path, n: int, downloads: int) -> None:
    _check(fc.manifests(np.random.default_rng(30), real_corpus, tmp_path, n, downloads))


@pytest.mark.parametrize("n", [8, pytest.param(150, marks=pytest.mark.slow)])
def test_misbehaving_servers(real_corpus: Path, tmp_path: Path, n: int) -> None:
    _check(fc.servers(np.random.default_rng(31), real_corpus, tmp_path, n))


@pytest.mark.parametrize("n", [400, pytest.param(20_000, marks=pytest.mark.slow)])
def test_mutated_formulas(n: int) -> None:
    _check(fc.formulas(np.random.default_rng(32), n))
