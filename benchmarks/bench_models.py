"""Inference and training speed of S-MSP vs the dense baseline (tiny config), side by side.

Prints a markdown table: ms per trajectory of KV-cached free-running decoding (encoders
included) at batch 1 and 16, the S-MSP / baseline ratio, the uncached decoding the authors use
(whole prefix and memory re-encoded every step) at batch 1, and training samples/s with
teacher forcing 1 (one parallel pass) and 0 (step-by-step). Runs in well under a minute::

    python benchmarks/bench_models.py [--threads 1] [--device cpu] [--repeats 7]

The machine may be shared: every row is the median of repeats interleaved between the two
models, and the load average is printed with the table.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np
import torch

from loaders.collate import collate_episodes
from models.config import get_config
from models.smsp import batch_to, build_model, parameter_count
from models.train import make_optimizer, train_step
from schemas.cli import HelpFormatter
from schemas.geometry import Region, oriented_box
from schemas.stl import PAPER_EXAMPLES, structural_tokens

REGIONS = [
    Region.circle("A", (-6.0, 6.0), 1.0),
    Region.rect("B", (6.0, 6.0), (2.0, 2.0)),
    Region.circle("C", (6.0, -6.0), 1.0),
    Region.rect("D", (-6.0, -6.0), (2.0, 3.0)),
]


def synthetic_batch(n: int, image_size: tuple[int, int], seed: int = 0) -> dict:
    """``n`` random episodes in the loaders' batch format (4 views, the Fig. 3 formulas)."""
    rng = np.random.default_rng(seed)
    items = []
    for i in range(n):
        f = PAPER_EXAMPLES[i % len(PAPER_EXAMPLES)]
        start = rng.uniform(-2, 2, 3).astype(np.float32)
        steps = rng.normal(0, 0.5, (80, 3)).astype(np.float32)
        traj = start + np.cumsum(steps, axis=0)
        traj[:, 2] = np.arctan2(np.sin(traj[:, 2]), np.cos(traj[:, 2]))
        box = np.asarray(oriented_box((0.0, 3.0), (4.0, 1.0), 0.2), np.float32)[None]
        items.append(
            {
                "images": torch.from_numpy(
                    rng.integers(0, 256, (4, 3, *image_size), dtype=np.uint8)
                ),
                "start_pose": torch.from_numpy(start),
                "trajectory": torch.from_numpy(traj),
                "arena": torch.tensor([-10.0, -10.0, 10.0, 10.0]),
                "limits": torch.tensor([1.5, 0.6, 0.3]),
                "obstacles": torch.from_numpy(box),
                "obstacle_mask": torch.ones(1, dtype=torch.bool),
                "vertex_mask": torch.ones(1, 4, dtype=torch.bool),
                "formula": str(f),
                "stl_tokens": structural_tokens(f),
                "regions": REGIONS,
                "horizon": 80,
            }
        )
    return collate_episodes(items)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time(fn, device: torch.device) -> float:
    _sync(device)
    tic = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - tic


def _interleaved(fns: dict[str, object], repeats: int, device: torch.device) -> dict[str, float]:
    """Median seconds of each function, the repeats interleaved so that all see the same load."""
    times: dict[str, list[float]] = {n: [] for n in fns}
    for _ in range(repeats):
        for n, fn in fns.items():
            times[n].append(_time(fn, device))
    return {n: statistics.median(t) for n, t in times.items()}


def _load() -> str:
    return ", ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=HelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=7, help="timed repeats (median reported)")
    args = ap.parse_args()
    if args.repeats < 1:
        raise SystemExit("--repeats must be at least 1")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cfg = get_config("tiny")
    load_before = _load()
    models = {n: build_model(n, cfg.model, seed=0).to(device).eval() for n in ("smsp", "baseline")}
    rows: dict[str, dict[str, float]] = {n: {} for n in models}

    for bs in (1, 16):
        batch = batch_to(synthetic_batch(bs, cfg.model.image_size), device)
        for m in models.values():  # warm-up
            m.generate(batch)
        fns = {n: (lambda m=m, b=batch: m.generate(b)) for n, m in models.items()}
        for n, t in _interleaved(fns, args.repeats, device).items():
            rows[n][f"ms/traj b={bs}"] = 1e3 * t / bs

    batch = batch_to(synthetic_batch(1, cfg.model.image_size), device)
    fns = {n: (lambda m=m: m.generate(batch, use_cache=False)) for n, m in models.items()}
    for n, t in _interleaved(fns, max(1, args.repeats // 3), device).items():
        rows[n]["ms/traj uncached b=1"] = 1e3 * t

    bs = cfg.train.batch_size
    batch = batch_to(synthetic_batch(bs, cfg.model.image_size, seed=1), device)
    trained = {n: build_model(n, cfg.model, seed=0).to(device) for n in models}
    opts = {n: make_optimizer(m, cfg) for n, m in trained.items()}
    gens = {n: torch.Generator().manual_seed(0) for n in models}
    for tf, label in ((1.0, "train samples/s tf=1"), (0.0, "train samples/s tf=0")):

        def step(n: str, tf: float = tf) -> None:
            train_step(trained[n], batch, opts[n], cfg, tf, 1.0, gens[n])

        for n in models:  # warm-up
            step(n)
        fns = {n: (lambda n=n: step(n)) for n in models}
        for n, t in _interleaved(fns, max(1, args.repeats // 2), device).items():
            rows[n][label] = bs / t
    for n, m in trained.items():
        rows[n]["parameters (M)"] = parameter_count(m) / 1e6

    cols = list(rows["smsp"])
    print(
        f"device {device}, threads {args.threads}, tiny config "
        f"(d={cfg.model.d_model}, views 4×{cfg.model.image_size}, T={cfg.model.horizon}); "
        f"medians of {args.repeats} interleaved repeats (fewer for the slow rows)\n"
        f"load average (1, 5, 15 min) before: {load_before}; after: {_load()}\n"
    )
    print("| metric | S-MSP | baseline | S-MSP / baseline |")
    print("| --- | ---: | ---: | ---: |")
    for c in cols:
        a, b = rows["smsp"][c], rows["baseline"][c]
        ratio = a / b if b else math.nan
        print(f"| {c} | {a:.2f} | {b:.2f} | {ratio:.3f} |")
    for n in models:
        speed = rows[n]["ms/traj uncached b=1"] / rows[n]["ms/traj b=1"]
        print(f"\n{n}: KV cache speed-up over uncached decoding at b=1: {speed:.1f}×", end="")
    print()


if __name__ == "__main__":
    main()
