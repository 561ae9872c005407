"""Fuzzing the episode readers with damaged and forged copies of real episodes.

Every input must end in a :class:`schemas.episode.CorruptEpisodeError` naming the file or in
the intact file's result (for inputs forged into another valid file: in a result), for every
reader: ``read_episode`` (with and without the stream), ``read_metadata``, ``check_index`` and
``EpisodeDataset`` items (static and stream frames). The default suite tries a few dozen
inputs per campaign; ``-m slow`` tries thousands, every forgeable field of an episode included.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.helpers import fuzz_campaigns as fc
from tests.helpers import fuzz_kit as fk


def _check(report: fc.Report, *, expect_ok: bool = True) -> None:
    assert report.inputs > 0
    assert report.others == 0, "\n".join(report.problems())
    errors = sum(n for t in report.readers.values() for k, n in t.outcomes.items() if "error" in k)
    oks = sum(n for t in report.readers.values() for k, n in t.outcomes.items() if k == "ok")
    assert errors > 0, "the campaign never damaged anything"
    assert oks > 0 or not expect_ok


@pytest.fixture
def bench(real_corpus: Path, tmp_path: Path) -> fc.EpisodeBench:
    return fc.EpisodeBench(real_corpus, tmp_path)


@pytest.mark.parametrize("n", [24, pytest.param(600, marks=pytest.mark.slow)])
def test_byte_mutations(bench: fc.EpisodeBench, n: int) -> None:
    _check(fc.byte_mutations(bench, np.random.default_rng(20), n))


@pytest.mark.parametrize("n", [40, pytest.param(1500, marks=pytest.mark.slow)])
def test_forged_index_fields(bench: fc.EpisodeBench, n: int) -> None:
    _check(fc.forged_fields(bench, np.random.default_rng(21), n))


@pytest.mark.parametrize("n", [8, pytest.param(300, marks=pytest.mark.slow)])
def test_forged_chunk_contents(bench: fc.EpisodeBench, n: int) -> None:
    _check(fc.forged_chunks(bench, np.random.default_rng(22), n))


@pytest.mark.parametrize("n", [8, pytest.param(300, marks=pytest.mark.slow)])
def test_forged_metadata_values(bench: fc.EpisodeBench, n: int) -> None:
    _check(fc.forged_metadata(bench, np.random.default_rng(23), n))


@pytest.mark.slow
def test_every_field_of_an_episode_forged_to_every_hostile_value(bench: fc.EpisodeBench) -> None:
    """Not sampled: each integer field of one episode's summary and record headers, set to
    each hostile value of its width, every CRC recomputed."""
    report = fc.Report("every forged field")
    path, data = bench.paths[1], bench.originals[bench.paths[1]]
    for f in fk.int_fields(data):
        for value in fk.hostile_values(f, len(data)):
            if value != f.get(data):
                forged = fk.forge(data, f, value)
                bench.run(report, path, forged, f"{f.name} = {value}", valid=False)
    assert report.inputs > 3000
    _check(report)
