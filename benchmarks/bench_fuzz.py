"""Robustness against hostile inputs: how many were tried, and how each ended.

Runs the fuzz campaigns of the test suite (``tests/helpers/fuzz_campaigns.py``) at a larger scale:

- byte mutations of real episodes (flips, truncations, zeroed runs, splices, insertions,
  deletions) and integer fields of the summary and record headers forged to hostile values,
  chunk contents and metadata values forged, each with every CRC recomputed; read by
  ``read_episode`` (with and without the stream), ``read_metadata``, ``check_index`` and
  ``EpisodeDataset`` (static and stream frames);
- hostile manifests (parsed, listed by ``EpisodeDataset``, downloaded from a folder source);
- downloads from loopback HTTP servers that trickle, stall, reset, send a wrong length,
  redirect, corrupt, oversize or refuse ranges (stall and rate limits of a fraction of a
  second);
- formulas from a grammar-aware mutator, parsed with and without the region list.

Each input ends, for each reader, in one of the project's own errors (``CorruptEpisodeError``,
``ManifestError``, ``DownloadError``, ``StlSyntaxError``), in a correct result (that of the
intact input; for an input forged into another valid file, a result), or in anything else,
which is a bug. ``read_metadata`` returning a changed record is counted apart: the metadata
record has no CRC of its own, and ``read_episode`` and ``EpisodeDataset`` check its values.

Episodes come from ``--corpus`` (the first ``--episodes`` of ``--split``; e.g. a ``datagen
build --preset cpu`` corpus) or from a tiny corpus built here. Every random choice comes from
``numpy.random.default_rng(--seed)``.

    python benchmarks/bench_fuzz.py [--corpus ROOT --split train --episodes 8] [--scale 1.0]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import _repo  # noqa: F401  (the repository root on sys.path, for tests.helpers)
import numpy as np
from figures_file import FiguresFile, settings_of

from schemas.cli import HelpFormatter
from tests.helpers import fuzz_campaigns as fc

# Inputs per campaign at --scale 1.
SIZES = {
    "bytes": 2000,
    "fields": 4000,
    "chunks": 600,
    "metadata": 600,
    "manifests": 10_000,
    "downloads": 600,
    "servers": 300,
    "formulas": 20_000,
}


def tiny_corpus(out: Path) -> Path:
    """A corpus of 8 real train episodes at 96x144, built with the project's builder."""
    from datagen.build import TINY_CONTENT, BuildConfig, build

    build(
        BuildConfig(out=out, splits=("train",), episodes=8, seed=5, progress=False, **TINY_CONTENT)
    )
    return out


def _cells(tally: fc.fk.Tally) -> tuple[int, int, int, int]:
    """(project error, correct, unchecked metadata, anything else) counts."""
    errors = sum(n for k, n in tally.outcomes.items() if k.startswith("error"))
    ok = tally.outcomes.get("ok", 0)
    unchecked = tally.outcomes.get("ok: unchecked", 0)
    return errors, ok, unchecked, tally.others


def table(reports: list[fc.Report], seconds: dict[str, float]) -> str:
    lines = [
        "| campaign | reader | reads | project error | correct result | anything else |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    totals = [0, 0, 0, 0, 0]
    for report in reports:
        for reader, tally in report.readers.items():
            errors, ok, unchecked, others = _cells(tally)
            correct = f"{ok}" + (f" (+{unchecked} unchecked record)" if unchecked else "")
            lines.append(
                f"| {report.name} | {reader} | {tally.tried} | {errors} | {correct} | {others} |"
            )
            for i, v in enumerate((tally.tried, errors, ok, unchecked, others)):
                totals[i] += v
    inputs = sum(r.inputs for r in reports)
    lines.append(
        f"| **all**: {inputs} inputs | {sum(seconds.values()):.0f} s | **{totals[0]}** | "
        f"**{totals[1]}** | **{totals[2]}**"
        + (f" (+{totals[3]} unchecked)" if totals[3] else "")
        + f" | **{totals[4]}** |"
    )
    return "\n".join(lines)


def main() -> int:
    record = FiguresFile("bench_fuzz")
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=HelpFormatter
    )
    parser.add_argument("--corpus", type=Path, default=None, help="a real corpus (default: built)")
    parser.add_argument("--split", default="train")
    parser.add_argument("--episodes", type=int, default=8, help="episodes of --split to damage")
    parser.add_argument("--scale", type=float, default=1.0, help="inputs per campaign, times")
    parser.add_argument("--seed", type=int, default=2024)
    record.add_argument(parser)
    args = parser.parse_args()

    n = {k: max(1, round(v * args.scale)) for k, v in SIZES.items()}
    with tempfile.TemporaryDirectory(prefix="bench_fuzz_") as tmp:
        scratch = Path(tmp)
        corpus = args.corpus or tiny_corpus(scratch / "built")
        bench = fc.EpisodeBench(corpus, scratch / "episodes", args.split, args.episodes)
        small = bench.root  # the episodes copied: source of the manifest and server campaigns
        rng = np.random.default_rng(args.seed)
        runs = [
            ("bytes", lambda: fc.byte_mutations(bench, rng, n["bytes"])),
            ("fields", lambda: fc.forged_fields(bench, rng, n["fields"])),
            ("chunks", lambda: fc.forged_chunks(bench, rng, n["chunks"])),
            ("metadata", lambda: fc.forged_metadata(bench, rng, n["metadata"])),
            (
                "manifests",
                lambda: fc.manifests(
                    rng, small, scratch / "manifests", n["manifests"], n["downloads"]
                ),
            ),
            ("servers", lambda: fc.servers(rng, small, scratch / "servers", n["servers"])),
            ("formulas", lambda: fc.formulas(rng, n["formulas"])),
        ]
        reports, seconds = [], {}
        for name, run in runs:
            (scratch / "manifests").mkdir(exist_ok=True)
            (scratch / "servers").mkdir(exist_ok=True)
            tic = time.perf_counter()
            reports.append(run())
            seconds[name] = time.perf_counter() - tic
            print(f"{name}: {reports[-1].inputs} inputs in {seconds[name]:.1f} s", file=sys.stderr)
        source = f"{corpus} ({args.split}, {len(bench.paths)} episodes)"
    print(f"Fuzz campaigns on {source}, seed {args.seed}, scale {args.scale}\n")
    print(table(reports, seconds))
    problems = [p for r in reports for p in r.problems()]
    for line in problems:
        print(f"- {line}")
    figures = {
        "source": source,
        "campaigns": [fc.dump(r) for r in reports],
        "seconds": seconds,
        "problems": len(problems),
    }
    record.write(args.json, figures, settings_of(args))
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
