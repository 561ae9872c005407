"""Repair rate and speed of TSP on perturbed expert trajectories.

The cases are the hand-made warehouses of ``tests/models/test_tsp.py`` (rack rows, an expert
through the cross aisle, one segment perturbed into the racks, with heading spikes or with
position noise). Several tree sizes ``M`` run side by side on the same cases; the table shows
the share of cases that end certified, the ms per episode and the time relative to the
default configuration. Run: ``python benchmarks/bench_tsp.py [--cases 60]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import time
from pathlib import Path

import numpy as np
from figures_file import FiguresFile, settings_of

from models.tsp import TspConfig, repair
from schemas.cli import HelpFormatter


def _load_cases_module():
    path = Path(__file__).resolve().parents[1] / "tests" / "models" / "test_tsp.py"
    spec = importlib.util.spec_from_file_location("tsp_cases", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    record = FiguresFile("bench_tsp")
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=HelpFormatter
    )
    parser.add_argument("--cases", type=int, default=60, help="perturbed experts to repair")
    parser.add_argument("--seed", type=int, default=0, help="seed of the cases")
    record.add_argument(parser)
    args = parser.parse_args()
    cases_mod = _load_cases_module()
    cases = cases_mod.perturbed_cases(args.seed, args.cases)
    default = TspConfig()
    configs = [("default", default)] + [
        (f"M={m}", dataclasses.replace(default, M=m)) for m in (16, 32, 128) if m != default.M
    ] + [("no smoothing", dataclasses.replace(default, smoothing=0.0))]  # fmt: skip
    rows, cpu_ms = [], {}
    for label, cfg in configs:
        ok, triggered, t0, c0 = 0, 0, time.perf_counter(), time.process_time()
        for i, (case, bad) in enumerate(cases):
            result = repair(bad, case["task"], np.random.default_rng(i), cfg)
            ok += cases_mod.cert(result.trajectory, case["task"]).success
            triggered += result.triggered
        ms = 1000.0 * (time.perf_counter() - t0) / len(cases)
        cpu_ms[label] = 1000.0 * (time.process_time() - c0) / len(cases)
        rows.append((label, cfg.M, ok / len(cases), triggered / len(cases), ms))
    base_ms = rows[0][4]
    print(f"TSP on {len(cases)} perturbed experts (T = 80, H = {default.H})\n")
    print("| config | M | repaired | trees / episode | ms / episode | time vs default |")
    print("|---|---:|---:|---:|---:|---:|")
    for label, m, rate, trees, ms in rows:
        print(
            f"| {label} | {m} | {100 * rate:.1f}% | {trees:.2f} | {ms:.1f} | {ms / base_ms:.2f}x |"
        )
    figures = {
        "cases": len(cases),
        "H": default.H,
        "configs": [
            {
                "config": label,
                "M": m,
                "repaired_share": rate,
                "trees_per_episode": trees,
                "ms_per_episode": ms,
                "cpu_ms_per_episode": cpu_ms[label],
                "time_vs_default": ms / base_ms,
            }
            for label, m, rate, trees, ms in rows
        ],
    }
    record.write(args.json, figures, settings_of(args))


if __name__ == "__main__":
    main()
