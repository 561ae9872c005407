"""Throughput of STL robustness on the paper's four formulas.

Measured side by side in one run on the same random traces (T = 80):

- exact robustness (``schemas.stl.robustness``, numpy, batched over all traces);
- a pure-Python reference monitor looping over time steps, on a subset of traces;
- smooth robustness forward + backward (``models.stl_torch.robustness``, k = 300) in batches.

Prints a markdown table of µs per trace. Run: ``python benchmarks/bench_stl.py``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch
from figures_file import FiguresFile, settings_of

from models.stl_torch import predicate_signals_torch
from models.stl_torch import robustness as smooth_robustness
from schemas.cli import HelpFormatter
from schemas.geometry import Region
from schemas.stl import (
    PAPER_EXAMPLES,
    Always,
    And,
    Atom,
    Eventually,
    Formula,
    Or,
    predicate_signals,
    robustness,
)

REGIONS = (
    Region.circle("A", (-6.0, 5.0), 1.2),
    Region.rect("B", (5.0, 5.0), (2.0, 2.0)),
    Region.circle("C", (-5.0, -6.0), 1.2),
    Region.rect("D", (6.0, -5.0), (3.0, 1.5)),
)
EXACT_TARGET_US = 20.0
SMOOTH_TARGET_US = 80.0


def random_traces(rng: np.random.Generator, n: int, horizon: int) -> np.ndarray:
    """Random walks ``[n, T+1, 2]`` with steps of at most 1.5 m, clipped to the 20 m arena."""
    start = rng.uniform(-9.0, 9.0, size=(n, 1, 2))
    heading = np.cumsum(rng.normal(0.0, 0.5, size=(n, horizon)), axis=1)
    step = rng.uniform(0.0, 1.5, size=(n, horizon))
    moves = np.stack([step * np.cos(heading), step * np.sin(heading)], axis=-1)
    return np.clip(np.concatenate([start, start + np.cumsum(moves, axis=1)], axis=1), -9.7, 9.7)


def reference_monitor(f: Formula, signals: dict[str, list[float]], t: int) -> float:
    """Robustness straight from the semantics, one time step at a time, in pure Python."""
    if isinstance(f, Atom):
        return signals[f.region][t]
    if isinstance(f, And):
        return min(reference_monitor(c, signals, t) for c in f.children)
    if isinstance(f, Or):
        return max(reference_monitor(c, signals, t) for c in f.children)
    assert isinstance(f, (Eventually, Always))
    best = None
    for u in range(t + f.a, t + f.b + 1):
        v = reference_monitor(f.child, signals, u)
        if best is None or (v > best if isinstance(f, Eventually) else v < best):
            best = v
    assert best is not None
    return best


def best_time(fn: Callable[[], object], repeats: int) -> float:
    """Best wall time of ``repeats`` calls, seconds."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    record = FiguresFile("bench_stl")
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=HelpFormatter
    )
    parser.add_argument("--traces", type=int, default=10_000, help="number of random traces")
    parser.add_argument("--horizon", type=int, default=80, help="T (traces have T+1 steps)")
    parser.add_argument("--batch", type=int, default=4096, help="smooth robustness batch size")
    parser.add_argument("--ref-traces", type=int, default=300, help="traces for the reference")
    parser.add_argument("--k", type=float, default=300.0, help="smooth temperature")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random traces")
    record.add_argument(parser)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)

    traces = random_traces(rng, args.traces, args.horizon)
    t_sig = best_time(lambda: predicate_signals(traces, REGIONS), 3)
    signals = predicate_signals(traces, REGIONS)
    ref_signals = [
        {name: s[i].tolist() for name, s in signals.items()} for i in range(args.ref_traces)
    ]
    xy = torch.tensor(traces, dtype=torch.float32)
    t_sig_torch = best_time(lambda: predicate_signals_torch(xy, REGIONS), 3)
    smooth_signals = {name: torch.tensor(s, dtype=torch.float32) for name, s in signals.items()}

    def smooth_pass(f: Formula) -> None:
        for lo in range(0, args.traces, args.batch):
            batch = {
                n: s[lo : lo + args.batch].detach().requires_grad_(True)
                for n, s in smooth_signals.items()
                if n in f.regions
            }
            smooth_robustness(f, batch, k=args.k).sum().backward()

    print(
        f"STL robustness, {args.traces} random traces, T={args.horizon}, "
        f"smooth k={args.k:g} float32 batch {args.batch}, torch threads {args.threads}\n"
    )
    print(
        "| formula | exact µs/trace | reference µs/trace | reference / exact "
        "| smooth fwd+bwd µs/trace | satisfied |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    worst_exact = worst_smooth = 0.0
    formulas = []
    for f in PAPER_EXAMPLES:
        rho = robustness(f, signals)
        ref = [reference_monitor(f, s, 0) for s in ref_signals]
        if not np.array_equal(np.asarray(ref), rho[: args.ref_traces]):
            raise SystemExit(f"exact and reference robustness disagree on {f}")
        t_exact = best_time(lambda f=f: robustness(f, signals), 5) / args.traces
        t_ref = (
            best_time(lambda f=f: [reference_monitor(f, s, 0) for s in ref_signals], 2)
            / args.ref_traces
        )
        t_smooth = best_time(lambda f=f: smooth_pass(f), 3) / args.traces
        worst_exact, worst_smooth = max(worst_exact, t_exact), max(worst_smooth, t_smooth)
        formulas.append(
            {
                "formula": str(f),
                "exact_us_per_trace": t_exact * 1e6,
                "reference_us_per_trace": t_ref * 1e6,
                "smooth_fwd_bwd_us_per_trace": t_smooth * 1e6,
                "satisfied_share": float(np.mean(rho > 0)),
            }
        )
        print(
            f"| `{f}` | {t_exact * 1e6:.3f} | {t_ref * 1e6:.1f} | {t_ref / t_exact:,.0f}× "
            f"| {t_smooth * 1e6:.2f} | {np.mean(rho > 0):.1%} |"
        )
    print(
        f"\npredicate signals (4 regions): numpy {t_sig / args.traces * 1e6:.2f} µs/trace, "
        f"torch {t_sig_torch / args.traces * 1e6:.2f} µs/trace"
    )
    print(
        f"targets: exact ≤ {EXACT_TARGET_US:g} µs/trace (worst {worst_exact * 1e6:.3f}: "
        f"{'met' if worst_exact * 1e6 <= EXACT_TARGET_US else 'MISSED'}), "
        f"smooth fwd+bwd ≤ {SMOOTH_TARGET_US:g} µs/trace (worst {worst_smooth * 1e6:.2f}: "
        f"{'met' if worst_smooth * 1e6 <= SMOOTH_TARGET_US else 'MISSED'})"
    )
    figures = {
        "formulas": formulas,
        "exact_us_per_trace": {
            "min": min(r["exact_us_per_trace"] for r in formulas),
            "max": worst_exact * 1e6,
        },
        "smooth_fwd_bwd_us_per_trace": {
            "min": min(r["smooth_fwd_bwd_us_per_trace"] for r in formulas),
            "max": worst_smooth * 1e6,
        },
        "predicate_signals_us_per_trace": {
            "numpy": t_sig / args.traces * 1e6,
            "torch": t_sig_torch / args.traces * 1e6,
        },
        "targets_us_per_trace": {"exact": EXACT_TARGET_US, "smooth": SMOOTH_TARGET_US},
    }
    record.write(args.json, figures, settings_of(args))


if __name__ == "__main__":
    main()
