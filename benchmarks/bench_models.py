"""Inference and training speed of S-MSP vs the dense baseline (tiny config), side by side.

Prints a markdown table: ms per trajectory of KV-cached free-running decoding (encoders
included) at batch 1 and 16, the S-MSP / baseline ratio, the uncached decoding the authors use
(whole prefix and memory re-encoded every step) at batch 1, and training samples/s with
teacher forcing 1 (one parallel pass) and 0 (step-by-step). Runs in well under a minute::

    python benchmarks/bench_models.py [--threads 1] [--device cpu] [--repeats 5]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import torch

from loaders.collate import collate_episodes
from models.config import get_config
from models.smsp import batch_to, build_model, parameter_count
from models.train import make_optimizer, train_step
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cfg = get_config("tiny")
    models = {n: build_model(n, cfg.model, seed=0).to(device).eval() for n in ("smsp", "baseline")}
    rows: dict[str, dict[str, float]] = {n: {} for n in models}

    for bs in (1, 16):
        batch = batch_to(synthetic_batch(bs, cfg.model.image_size), device)
        for m in models.values():  # warm-up
            m.generate(batch)
        times: dict[str, list[float]] = {n: [] for n in models}
        for _ in range(args.repeats):  # interleaved so that both see the same machine load
            for n, m in models.items():
                times[n].append(_time(lambda m=m, b=batch: m.generate(b), device))
        for n in models:
            rows[n][f"ms/traj b={bs}"] = 1e3 * statistics.median(times[n]) / bs

    batch = batch_to(synthetic_batch(1, cfg.model.image_size), device)
    for n, m in models.items():
        t = [_time(lambda m=m: m.generate(batch, use_cache=False), device) for _ in range(2)]
        rows[n]["ms/traj uncached b=1"] = 1e3 * min(t)

    bs = cfg.train.batch_size
    batch = batch_to(synthetic_batch(bs, cfg.model.image_size, seed=1), device)
    for n in models:
        model = build_model(n, cfg.model, seed=0).to(device)
        opt = make_optimizer(model, cfg)
        gen = torch.Generator().manual_seed(0)
        for tf, label in ((1.0, "train samples/s tf=1"), (0.0, "train samples/s tf=0")):
            train_step(model, batch, opt, cfg, tf, 1.0, gen)  # warm-up

            def step(model=model, opt=opt, tf=tf, gen=gen, b=batch):
                train_step(model, b, opt, cfg, tf, 1.0, gen)

            t = [_time(step, device) for _ in range(3)]
            rows[n][label] = bs / statistics.median(t)
        rows[n]["parameters (M)"] = parameter_count(model) / 1e6

    cols = list(rows["smsp"])
    print(
        f"device {device}, threads {args.threads}, tiny config "
        f"(d={cfg.model.d_model}, views 4×{cfg.model.image_size}, T={cfg.model.horizon})\n"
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
