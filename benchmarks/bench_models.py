"""Inference and training speed of S-MSP vs the dense baseline (tiny config), side by side.

Without ``--corpus``: a markdown table of ms per trajectory of KV-cached free-running decoding
(encoders included) at batch 1 and 16, the S-MSP / baseline ratio, the uncached decoding the
authors use (whole prefix and memory re-encoded every step) at batch 1, and training
samples/s with teacher forcing 1 (one parallel pass) and 0 (step-by-step) on synthetic
batches. Runs in well under a minute::

    python benchmarks/bench_models.py [--threads 1] [--device cpu] [--repeats 7]

With ``--corpus ROOT``: the training rate of ``models.train.train`` (what ``smsp train``
runs, its defaults included: the item cache, no views for a model that reads none) on that
corpus's ``train`` split, per model: ``baseline``, ``smsp`` and ``smsp`` with the geometry
encoder, at ``--threads`` torch threads (default 2). A run is ``--epochs`` epochs of the
``tiny`` schedule (teacher forcing falling from 1 towards 0, two-pass sampling), one
validation batch at the end; the rate of the first epoch and of the later ones (samples per
second of wall time, loading included, validation not) come from its ``metrics.csv`` rows.
With ``--baseline CHECKOUT`` every run is repeated with that checkout's code, alternating
round after round (which one goes first alternates too), each run a process of its own whose
``PYTHONPATH`` is its checkout; ``new / baseline`` is the ratio of the best rounds and, in
brackets, the median of the per-round ratios. CPU milliseconds per sample (of the whole
``train`` call, all threads) move least with load from other processes. ``--breakdown`` adds
where one training step's time goes (this checkout only)::

    python benchmarks/bench_models.py --corpus ROOT --baseline ../main [--rounds 5]

The machine may be shared: every row is the median (or best) of repeats interleaved between
the models (and checkouts), and the load average is printed with the table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from figures_file import FiguresFile, settings_of

from loaders.collate import collate_episodes
from models.config import get_config
from models.smsp import batch_to, build_model, parameter_count
from models.train import make_optimizer, train_step
from schemas.cli import HelpFormatter
from schemas.geometry import Region, oriented_box
from schemas.stl import PAPER_EXAMPLES, structural_tokens

REPO = Path(__file__).resolve().parents[1]
#: The models whose training rate ``--corpus`` measures: model name and encoder.
TRAIN_MODELS: dict[str, tuple[str, str]] = {
    "baseline": ("baseline", "images"),
    "smsp": ("smsp", "images"),
    "smsp, geometry encoder": ("smsp", "geometry"),
}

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


def measure_training(root: str, key: str, epochs: int, threads: int) -> dict[str, float]:
    """Samples/s of ``models.train.train`` (the code on ``PYTHONPATH``) on ``root``'s train
    split: ``{"first": epoch 1, "later": epochs 2.., "steps": optimiser steps}``."""
    import warnings

    from loaders.dataset import EpisodeDataset
    from models.train import train

    torch.set_num_threads(threads)
    name, encoder = TRAIN_MODELS[key]
    cfg = get_config("tiny")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        episodes = len(EpisodeDataset(root, "train"))
    per_epoch = episodes // cfg.train.batch_size
    if per_epoch < 1:
        raise SystemExit(f"{root} has fewer train episodes than one batch")
    steps = epochs * per_epoch
    cfg = cfg.replace(
        model={"encoder": encoder},
        train={"max_steps": steps, "log_every": per_epoch, "val_every": steps, "val_batches": 1},
    )
    cpu = time.process_time()
    with tempfile.TemporaryDirectory(prefix="bench-models-") as tmp:
        result = train(root, name, cfg, run_dir=tmp, progress=False)
    cpu = time.process_time() - cpu
    rates = [float(row["samples_per_s"]) for row in result.history]
    later = rates[1:] or rates
    # Every window holds the same number of samples: their rate is the harmonic mean.
    return {
        "first": rates[0],
        "later": len(later) / sum(1.0 / r for r in later),
        "steps": steps,
        # CPU of the whole call (all threads; the datasets' opening and the one validation
        # batch included) per training sample: what load from other processes moves least.
        "cpu_ms": 1e3 * cpu / (steps * cfg.train.batch_size),
    }


def _run_child(checkout: Path, args: argparse.Namespace, key: str) -> dict[str, float]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--measure", key]
    cmd += ["--corpus", str(Path(args.corpus).resolve()), "--epochs", str(args.epochs)]
    cmd += ["--threads", str(args.threads)]
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    proc = subprocess.run(
        cmd, cwd=checkout, env=env, capture_output=True, text=True, check=False, timeout=3600
    )
    if proc.returncode != 0:
        raise SystemExit(f"{key} with {checkout} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _ratio(new: list[float], old: list[float]) -> str:
    best = max(new) / max(old)
    paired = statistics.median(a / b for a, b in zip(new, old, strict=True))
    return f"{best:.2f}× ({paired:.2f}×)"


def training_table(args: argparse.Namespace) -> dict:
    """Print the training rate of every model, paired against ``--baseline`` if given.

    Returns:
        Every run's figures, per model and side, for the figures file.
    """
    sides = {"new": REPO}
    if args.baseline:
        sides["baseline"] = Path(args.baseline).resolve()
        if not (sides["baseline"] / "models" / "train.py").is_file():
            raise SystemExit(f"{sides['baseline']} is not a checkout of this project")
    runs: dict[tuple[str, str], list[dict[str, float]]] = {
        (key, side): [] for key in TRAIN_MODELS for side in sides
    }
    load_before = _load()
    for r in range(args.rounds):
        order = list(sides) if r % 2 == 0 else list(reversed(sides))
        for key in TRAIN_MODELS:
            for side in order:
                runs[key, side].append(_run_child(sides[side], args, key))
        print(f"round {r + 1}/{args.rounds} done, load average {_load()}", file=sys.stderr)
    steps = runs[next(iter(runs))][0]["steps"]
    figures = {
        "mode": "training",
        "corpus": str(args.corpus),
        "baseline": None if not args.baseline else str(args.baseline),
        "runs": {f"{key} | {side}": got for (key, side), got in runs.items()},
    }
    print(
        f"training samples/s of models.train.train, tiny config, {args.threads} torch threads, "
        f"{args.epochs} epochs ({steps:.0f} steps of 4) of {args.corpus}; best of "
        f"{args.rounds} rounds, each run a process of its own\n"
        f"load average (1, 5, 15 min) before: {load_before}; after: {_load()}\n"
    )
    if len(sides) == 1:
        print("| model | epoch 1 | later epochs |")
        print("| --- | ---: | ---: |")
        for key in TRAIN_MODELS:
            got = runs[key, "new"]
            first = max(x["first"] for x in got)
            print(f"| {key} | {first:.1f} | {max(x['later'] for x in got):.1f} |")
        return figures
    print(
        "| model | epoch 1: new | baseline | new / baseline | later epochs: new | baseline "
        "| new / baseline | CPU ms per sample: new | baseline | baseline / new |"
    )
    print("| --- |" + " ---: |" * 9)
    for key in TRAIN_MODELS:
        cells = []
        for part in ("first", "later"):
            new = [x[part] for x in runs[key, "new"]]
            old = [x[part] for x in runs[key, "baseline"]]
            cells += [f"{max(new):.1f}", f"{max(old):.1f}", _ratio(new, old)]
        new = [1.0 / x["cpu_ms"] for x in runs[key, "new"]]
        old = [1.0 / x["cpu_ms"] for x in runs[key, "baseline"]]
        cells += [f"{1 / max(new):.1f}", f"{1 / max(old):.1f}", _ratio(new, old)]
        print(f"| {key} | " + " | ".join(cells) + " |")
    print("\nper round, later epochs (new / baseline samples/s):")
    for key in TRAIN_MODELS:
        pairs = zip(runs[key, "new"], runs[key, "baseline"], strict=True)
        print(f"- {key}: " + ", ".join(f"{a['later']:.1f} / {b['later']:.1f}" for a, b in pairs))
    return figures


def breakdown(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    """Print where one training step's time goes, per model (this checkout), in ms: loading
    (the trainer's dataset, its item cache filled), forward, loss, backward, clipping and the
    optimiser, at teacher forcing 0.5 (two-pass sampling); returns the medians per model."""
    from torch.utils.data import DataLoader

    from loaders.collate import collate_episodes
    from loaders.item_cache import CachedItems
    from models.losses import composite_loss
    from models.train import open_split

    torch.set_num_threads(args.threads)
    phases = ("load", "forward", "loss", "backward", "clip", "optimiser")
    print(f"\nms per training step (batch 4) by phase, {args.threads} threads, medians:\n")
    print("| model | " + " | ".join(phases) + " | total |")
    print("| --- |" + " ---: |" * (len(phases) + 1))
    result: dict[str, dict[str, float]] = {}
    for key, (name, encoder) in TRAIN_MODELS.items():
        cfg = get_config("tiny").replace(model={"encoder": encoder})
        data = open_split(args.corpus, "train", cfg)
        assert data is not None
        cached = CachedItems(data)
        cached.fill()
        model = build_model(name, cfg.model, seed=0)
        opt = make_optimizer(model, cfg)
        gen = torch.Generator().manual_seed(0)
        times: dict[str, list[float]] = {p: [] for p in phases}
        for epoch in range(2):
            loader = DataLoader(cached, batch_size=4, shuffle=True, collate_fn=collate_episodes)
            it = iter(loader)
            while True:
                t0 = time.perf_counter()
                batch = next(it, None)
                if batch is None:
                    break
                t1 = time.perf_counter()
                model.train()
                out = model(batch, teacher_forcing=0.5, generator=gen, sampling="two_pass")
                t2 = time.perf_counter()
                loss = composite_loss(
                    out.trajectory, batch, out.routing, cfg.loss, cfg.model.num_buckets
                )
                t3 = time.perf_counter()
                opt.zero_grad(set_to_none=True)
                loss.total.backward()
                t4 = time.perf_counter()
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
                t5 = time.perf_counter()
                opt.step()
                t6 = time.perf_counter()
                if epoch:
                    marks = (t0, t1, t2, t3, t4, t5, t6)
                    for p, a, b in zip(phases, marks[:-1], marks[1:], strict=True):
                        times[p].append(1e3 * (b - a))
        med = [statistics.median(times[p]) for p in phases]
        print(f"| {key} | " + " | ".join(f"{m:.1f}" for m in med) + f" | {sum(med):.1f} |")
        result[key] = {**dict(zip(phases, med, strict=True)), "total": sum(med)}
    return result


def main() -> None:
    record = FiguresFile("bench_models")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=HelpFormatter)
    ap.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default 1; 2 with --corpus)"
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=7, help="timed repeats (median reported)")
    ap.add_argument("--corpus", default=None, help="measure training on this corpus's train split")
    ap.add_argument("--baseline", default=None, help="checkout to pair against (with --corpus)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds per model and checkout")
    ap.add_argument("--epochs", type=int, default=3, help="epochs per training run")
    ap.add_argument("--breakdown", action="store_true", help="time each phase of a step too")
    ap.add_argument("--measure", default=None, help=argparse.SUPPRESS)  # one run, as JSON
    record.add_argument(ap)
    args = ap.parse_args()
    if args.repeats < 1 or args.rounds < 1 or args.epochs < 1:
        raise SystemExit("--repeats, --rounds and --epochs must be at least 1")
    if args.threads is None:
        args.threads = 2 if args.corpus else 1
    if args.measure is not None:
        if args.measure not in TRAIN_MODELS or not args.corpus:
            raise SystemExit(f"--measure needs --corpus and one of {list(TRAIN_MODELS)}")
        print(json.dumps(measure_training(args.corpus, args.measure, args.epochs, args.threads)))
        return
    if args.corpus:
        figures = training_table(args)
        if args.breakdown:
            figures["breakdown_ms_per_step"] = breakdown(args)
        record.write(record.variant(args.json, "bench_models_training"), figures, settings_of(args))
        return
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
    figures = {
        "mode": "latency",
        "config": "tiny",
        "decoding": cfg.model.decoding,
        "candidates": cfg.model.candidates,
        "models": rows,
        "smsp_over_baseline": {
            c: rows["smsp"][c] / rows["baseline"][c] if rows["baseline"][c] else None for c in cols
        },
    }
    record.write(args.json, figures, settings_of(args))


if __name__ == "__main__":
    main()
