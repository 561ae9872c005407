"""Can the reference models learn? Overfitting 8 training episodes of one layout, over seeds.

Builds (or reuses) a corpus of 8 ``train`` episodes that share one layout, trains the ``tiny``
S-MSP and baseline for ``--steps`` optimiser steps per seed, and scores ``best.pt`` and
``last.pt`` free-running on those 8 episodes with the exact success check of ``smsp eval``.
Prints one row per model, seed and checkpoint, then the mean and range over seeds, so a change
is judged against seed noise (one episode of 8 is 12.5 points)::

    python benchmarks/bench_overfit.py [--steps 400] [--seeds 0 1 2] [--models smsp baseline]
        [--corpus DIR] [--jobs 2]

``--jobs`` trains that many runs at once, one thread each. The figures of
``docs/training.md`` ("Do the models learn?") come from this script.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from figures_file import FiguresFile, settings_of

from datagen.build import tiny_build_args
from schemas.cli import HelpFormatter

EPISODES = 8


def build_corpus(out: Path, seed: int) -> None:
    """8 train episodes on one layout at the tiny model's 96×144 views."""
    if (out / "manifest.json").is_file():
        return
    cmd = [
        sys.executable,
        "-m",
        "datagen.cli",
        "build",
        "--split",
        "train",
        "--episodes",
        str(EPISODES),
        *tiny_build_args(episodes_per_layout=EPISODES),
        "--seed",
        str(seed),
        "--out",
        str(out),
        "--quiet",
    ]
    subprocess.run(cmd, check=True)


def run_one(
    corpus: str, model: str, seed: int, steps: int, run_dir: str, settings: list[str]
) -> dict:
    """Train one model with one seed and score both checkpoints on the training episodes."""
    import torch
    from torch.utils.data import DataLoader

    from loaders.collate import collate_episodes
    from models.checkpoint import load_model
    from models.config import get_config, parse_settings
    from models.scoring import batch_certificates
    from models.train import Trainer, open_split

    torch.set_num_threads(1)
    cfg = get_config("tiny")
    sections = parse_settings(cfg, settings)
    sections.setdefault("train", {}).update(max_steps=steps, seed=seed)
    cfg = cfg.replace(**sections)
    data = open_split(corpus, "train", cfg)
    tic = time.perf_counter()
    result = Trainer(model, cfg, run_dir, progress=False).fit(data)
    row = {"model": model, "seed": seed, "train_s": time.perf_counter() - tic}
    row["best_step"] = result.best_step
    for name in ("best", "last"):
        net = load_model(Path(run_dir) / "checkpoints" / f"{name}.pt")
        certs, errors = [], []
        for batch in DataLoader(data, batch_size=EPISODES, collate_fn=collate_episodes):
            pred = net.generate(batch).trajectory
            certs += batch_certificates(pred, batch)
            gap = (pred[..., :2] - batch["trajectory"][..., :2]).norm(dim=-1).mean(-1)
            errors += gap.tolist()
        n = len(certs)
        row[name] = {
            "success": 100.0 * sum(c.success for c in certs) / n,
            "stl_ok": 100.0 * sum(c.stl_ok for c in certs) / n,
            "collision_free": 100.0 * sum(c.collision_free for c in certs) / n,
            "feasible": 100.0 * sum(c.feasible for c in certs) / n,
            "error_m": sum(errors) / n,
        }
    return row


def _fmt(values: list[float], digits: int = 1) -> str:
    mean = statistics.fmean(values)
    return f"{mean:.{digits}f} ({min(values):.{digits}f}–{max(values):.{digits}f})"


def main() -> None:
    record = FiguresFile("bench_overfit")
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=HelpFormatter
    )
    parser.add_argument("--steps", type=int, default=400, help="optimiser steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    parser.add_argument("--models", nargs="+", default=["smsp", "baseline"])
    parser.add_argument("--corpus", type=Path, default=None, help="reuse or build here")
    parser.add_argument("--build-seed", type=int, default=0, help="seed of the corpus build")
    parser.add_argument("--jobs", type=int, default=2, help="runs trained at once")
    parser.add_argument(
        "--set",
        dest="settings",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a field of the tiny config, as smsp train --set (repeatable)",
    )
    record.add_argument(parser)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_overfit_") as tmp:
        corpus = args.corpus or Path(tmp) / "corpus"
        build_corpus(corpus, args.build_seed)
        jobs = [(m, s) for m in args.models for s in args.seeds]
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [
                pool.submit(
                    run_one, str(corpus), m, s, args.steps, f"{tmp}/run-{m}-{s}", args.settings
                )
                for m, s in jobs
            ]
            rows = [f.result() for f in futures]

    changed = f" with {' '.join(args.settings)}" if args.settings else ""
    print(f"\n{EPISODES} train episodes of one layout, tiny config{changed}, {args.steps} steps\n")
    print("| model | seed | checkpoint | success % | STL met % | collision-free % | error m |")
    print("| --- | ---: | --- | ---: | ---: | ---: | ---: |")
    for row in rows:
        for name in ("best", "last"):
            r = row[name]
            label = f"{name}.pt" + (f" (step {row['best_step']})" if name == "best" else "")
            print(
                f"| {row['model']} | {row['seed']} | {label} | {r['success']:.1f} | "
                f"{r['stl_ok']:.1f} | {r['collision_free']:.1f} | {r['error_m']:.2f} |"
            )
    print("\nmean (range) over seeds\n")
    print("| model | checkpoint | success % | STL met % | collision-free % | error m | train s |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for model in args.models:
        mine = [r for r in rows if r["model"] == model]
        for name in ("best", "last"):
            cells = [
                _fmt([r[name][k] for r in mine], 2 if k == "error_m" else 1)
                for k in ("success", "stl_ok", "collision_free", "error_m")
            ]
            secs = statistics.fmean(r["train_s"] for r in mine)
            print(f"| {model} | {name}.pt | {' | '.join(cells)} | {secs:.0f} |")
    figures = {"episodes": EPISODES, "steps": args.steps, "settings": args.settings, "rows": rows}
    record.write(args.json, figures, settings_of(args))


if __name__ == "__main__":
    main()
