"""Parquet export cost: CPU and wall time per episode, bytes per row against the MCAP files.

Run: ``python benchmarks/bench_export.py --corpus CORPUS [--rounds 3]``, or without
``--corpus`` to build 8 ``test`` episodes with the default settings (4 views of 480×720, one
layout) in a temporary folder first. Exports every split of the corpus ``--rounds`` times into
a temporary folder outside it (the corpus is not changed), checks that every round wrote the
same bytes, and prints a markdown table; the first round also pays for importing pyarrow.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from figures_file import FiguresFile, settings_of

from datagen.build import BuildConfig, build
from datagen.release.export import export_parquet
from schemas.cli import HelpFormatter
from schemas.manifest import load_manifest


def main() -> None:
    record = FiguresFile("bench_export")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--corpus", type=Path, default=None, help="corpus to export (default: build)")
    ap.add_argument("--rounds", type=int, default=3, help="exports to time")
    record.add_argument(ap)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.corpus
        if root is None:
            root = Path(tmp) / "corpus"
            build(BuildConfig(out=root, splits=("test",), episodes=8, workers=1, progress=False))
        episodes = [e for e in load_manifest(root).files if e.path.endswith(".mcap")]
        cpu, wall, digests = [], [], set()
        for i in range(args.rounds):
            c, w = time.process_time(), time.perf_counter()
            report = export_parquet(root, Path(tmp) / f"out{i}", croissant=False)
            cpu.append(time.process_time() - c)
            wall.append(time.perf_counter() - w)
            digests.add(tuple(s.sha256 for s in report.shards))
        rows = report.rows
        later = slice(1, None) if args.rounds > 1 else slice(None)
        print(
            f"{rows} episodes, {len(report.shards)} shard(s), load average {os.getloadavg()[0]:.1f}"
        )
        print(
            "| per episode | CPU ms (later rounds) | wall ms (later rounds) | first round CPU ms |"
        )
        print("| --- | ---: | ---: | ---: |")
        print(
            f"| export | {1e3 * statistics.median(cpu[later]) / rows:.1f} | "
            f"{1e3 * statistics.median(wall[later]) / rows:.1f} | {1e3 * cpu[0] / rows:.1f} |"
        )
        row_bytes = sum(s.bytes for s in report.shards) / rows
        mcap_bytes = sum(e.bytes for e in episodes) / len(episodes)
        print(
            f"\nParquet {row_bytes / 1024:.1f} KiB per row, MCAP {mcap_bytes / 1024:.1f} KiB per "
            f"episode file; identical bytes in every round: {len(digests) == 1}"
        )
    figures = {
        "episodes": rows,
        "shards": len(report.shards),
        "cpu_ms_per_episode_later_rounds": 1e3 * statistics.median(cpu[later]) / rows,
        "wall_ms_per_episode_later_rounds": 1e3 * statistics.median(wall[later]) / rows,
        "cpu_ms_per_episode_first_round": 1e3 * cpu[0] / rows,
        "parquet_kib_per_row": row_bytes / 1024,
        "mcap_kib_per_episode": mcap_bytes / 1024,
        "identical_bytes": len(digests) == 1,
    }
    record.write(args.json, figures, settings_of(args))


if __name__ == "__main__":
    main()
