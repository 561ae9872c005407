"""Loader throughput against another checkout's loader, the decode limit and the trainer.

On the same episodes, in one run, at the training size (``--train-size``, 96x144 as in the
tiny config), rows of samples per second (episodes per second of wall time, best round) and
CPU milliseconds per sample (the loading process and its workers, all their threads):

- ``make_loader`` rows: ``EpisodeDataset(image_size=...)`` + ``collate_episodes`` through
  ``make_loader``: the default (0 workers, one reading thread per CPU), ``decode_threads=1``
  and 2 workers. With ``--baseline CHECKOUT`` each is also run with that checkout's
  ``loaders`` (e.g. the main branch), and the two are timed alternately, round after round
  (which one goes first alternates too), each in a process of its own whose ``PYTHONPATH``
  is its checkout. The ``new / baseline`` column is the ratio of the best rounds and, in
  brackets, the median over rounds of the ratio of that round's pair.
- ``decode limit``: libjpeg-turbo (``simplejpeg``) decoding each sample's views from bytes
  already in memory at the reduced DCT scale the size allows, then ``INTER_AREA`` resize,
  in a tight loop with no container and no tensors, by 1 and 2 threads: what no loader of
  these JPEGs can beat.
- ``trainer``: samples per second that ``train_step`` of the tiny S-MSP config consumes on
  batches of these episodes (``--trainer-steps`` timed steps, teacher forcing 1 and 0, torch
  threads as ``smsp train`` leaves them), measured after the loader rounds. The ``x trainer``
  column is a loader row over the faster of the two: with 0 workers the loader's time adds to
  every step, so 10x the trainer's rate costs training at most 1/11 of its time.

An epoch visits the episodes ``--repeats`` times, so that starting an epoch weighs as little
as it does in training. Episodes come from ``--corpus`` or are written with
:func:`loaders.testing.write_corpus` (4 views of 480x720 JPEG of a projected warehouse
layout); ``--render`` builds them with ``datagen build`` (pybullet renders) instead.

    python benchmarks/bench_loader.py --baseline ../main [--corpus ROOT --split train]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
#: The loader rows: constructor and ``make_loader`` keyword arguments.
LOADERS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "make_loader, default (0 workers)": ({}, {}),
    "make_loader, decode_threads=1": ({"decode_threads": 1}, {}),
    "make_loader, 2 workers": ({}, {"num_workers": 2}),
}


def _cpu_seconds() -> float:
    """CPU seconds used so far by this process and its child processes (all their threads)."""
    total = time.process_time()
    children: set[int] = set()
    for task in Path("/proc/self/task").glob("*/children"):
        try:
            children.update(int(p) for p in task.read_text().split())
        except (OSError, ValueError):
            continue
    for pid in children:
        for stat in Path(f"/proc/{pid}/task").glob("*/schedstat"):
            try:
                total += int(stat.read_text().split()[0]) / 1e9  # ns on a CPU
            except (OSError, ValueError, IndexError):
                continue  # the thread ended
    return total


def serve(root: str, split: str, size: tuple[int, int], batch: int, repeats: int) -> None:
    """Time epochs of the ``LOADERS`` rows with the ``loaders`` found on ``PYTHONPATH``: one
    row's name per line on stdin, ``{"wall": s, "cpu": s}`` per line on stdout."""
    import torch

    import loaders
    from loaders import EpisodeDataset, make_loader

    torch.set_num_threads(1)  # collation single-threaded, as in DataLoader workers
    runs = {}
    for name, (options, loader_options) in LOADERS.items():
        ds = EpisodeDataset(root, split, image_size=size, **options)
        ds.files = ds.files * repeats
        runs[name] = make_loader(ds, batch, **loader_options)
    for loader in runs.values():  # warm-up: workers started, page cache and caches filled
        for _ in range(2):
            for _batch in loader:
                pass
    out = sys.stdout
    out.write(json.dumps({"ready": str(Path(loaders.__file__).resolve().parent)}) + "\n")
    out.flush()
    for line in sys.stdin:
        loader = runs[line.strip()]
        c0, t0 = _cpu_seconds(), time.perf_counter()
        for _batch in loader:
            pass
        wall, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
        out.write(json.dumps({"wall": wall, "cpu": cpu}) + "\n")
        out.flush()


class Server:
    """A :func:`serve` process over one checkout."""

    def __init__(self, checkout: Path, args: argparse.Namespace, root: Path) -> None:
        env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": "1"}
        cmd = [sys.executable, str(Path(__file__).resolve()), "--serve", str(root), args.split]
        cmd += [*map(str, args.train_size), str(args.batch_size), str(args.repeats)]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=checkout
        )
        self.where = self._answer()["ready"]

    def _answer(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the loader process exited ({self.proc.wait()})")
        return json.loads(line)

    def time(self, name: str) -> tuple[float, float]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(name + "\n")
        self.proc.stdin.flush()
        got = self._answer()
        return got["wall"], got["cpu"]

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(60)


def decode_limit(paths: list[Path], size: tuple[int, int], repeats: int, threads: int):
    """One pass of the decode limit over the episodes' t = 0 views (see the module doc)."""
    import cv2
    import numpy as np
    import simplejpeg

    from loaders.dataset import jpeg_size, reduction_factor
    from schemas.episode import read_episode

    views = []
    for p in paths:
        images = read_episode(p, stream=False).images.values()
        views.append([np.frombuffer(im.data, np.uint8) for im in images])
    views *= repeats
    local = threading.local()  # one reused output buffer per thread

    def one(sample: list[np.ndarray]) -> None:
        for buf in sample:
            stored = jpeg_size(buf.data)
            assert stored is not None, "the benchmark's episodes hold JPEGs"
            f = reduction_factor(stored, size)
            shape = (-(-stored[0] // f), -(-stored[1] // f), 3)
            if getattr(local, "buf", None) is None or local.buf.shape != shape:
                local.buf = np.empty(shape, np.uint8)
            img = simplejpeg.decode_jpeg(
                buf, "RGB", min_height=shape[0], min_width=shape[1], min_factor=f, buffer=local.buf
            )
            if img.shape[:2] != size:
                cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)

    pool = ThreadPoolExecutor(threads)

    def run() -> None:
        if threads == 1:
            for sample in views:
                one(sample)
        else:
            list(pool.map(one, views))

    return run


def trainer_rates(root: Path, split: str, steps: int) -> dict[float, float]:
    """Samples/s of ``train_step`` (tiny S-MSP), by teacher-forcing probability."""
    import torch

    from loaders import EpisodeDataset, make_loader
    from models.config import get_config
    from models.smsp import build_model
    from models.train import make_optimizer, train_step

    torch.set_num_threads(os.cpu_count() or 1)  # as smsp train runs
    cfg = get_config("tiny")
    bs = cfg.train.batch_size
    data = EpisodeDataset(root, split, image_size=cfg.model.image_size)
    batches = list(make_loader(data, bs, drop_last=True))
    model = build_model("smsp", cfg.model, seed=0)
    opt = make_optimizer(model, cfg)
    gen = torch.Generator().manual_seed(0)
    rates = {}
    for tf in (1.0, 0.0):
        train_step(model, batches[0], opt, cfg, tf, 1.0, gen)  # warm-up
        best = float("inf")
        for k in range(steps):
            t0 = time.perf_counter()
            train_step(model, batches[k % len(batches)], opt, cfg, tf, 1.0, gen)
            best = min(best, time.perf_counter() - t0)
        rates[tf] = bs / best
    return rates


def main(argv: list[str] | None = None) -> int:
    from figures_file import FiguresFile, settings_of

    from schemas.cli import HelpFormatter

    record = FiguresFile("bench_loader")

    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=HelpFormatter
    )
    parser.add_argument("--corpus", type=Path, default=None, help="existing corpus root")
    parser.add_argument("--render", action="store_true", help="without --corpus: datagen build")
    parser.add_argument("--baseline", type=Path, default=None, help="checkout to compare with")
    parser.add_argument("--split", default="train")
    parser.add_argument("--episodes", type=int, default=32, help="episodes to write or use")
    parser.add_argument("--train-size", type=int, nargs=2, default=(96, 144), metavar=("H", "W"))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=4, help="passes over the episodes")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--trainer-steps", type=int, default=6, help="0: no trainer rows")
    record.add_argument(parser)
    args = parser.parse_args(argv)
    if min(args.rounds, args.repeats, args.batch_size, args.episodes) < 1:
        parser.error("--rounds, --repeats, --batch-size and --episodes must be >= 1")
    size = (int(args.train_size[0]), int(args.train_size[1]))
    load_before = os.getloadavg()[0]
    t_start = time.perf_counter()

    with tempfile.TemporaryDirectory(prefix="bench_loader_") as tmp:
        if args.corpus is not None:
            root, source = args.corpus, f"corpus {args.corpus} (split {args.split})"
        elif args.render:
            from datagen.build import BuildConfig, build

            root, source = Path(tmp) / "corpus", "datagen build (4 views 480x720 JPEG)"
            build(
                BuildConfig(out=root, splits=(args.split,), episodes=args.episodes, progress=False)
            )
        else:
            from loaders.testing import write_corpus

            root, source = Path(tmp) / "corpus", "loaders.testing (4 views 480x720 JPEG q90)"
            hw = {"height": 480, "width": 720}
            write_corpus(root, {args.split: args.episodes}, per_split={args.split: hw})
        if args.corpus is not None:  # the first --episodes episodes, in a corpus of their own
            from loaders import EpisodeDataset

            files = EpisodeDataset(root, args.split).files[: args.episodes]
            root = Path(tmp) / "subset"
            (root / args.split).mkdir(parents=True)
            for f in files:
                os.symlink(Path(f.path).resolve(), root / args.split / Path(f.path).name)
        paths = sorted((root / args.split).glob("*.mcap"))
        n = len(paths) * args.repeats

        sides = {"new": Server(REPO, args, root)}
        if args.baseline is not None:
            sides["baseline"] = Server(args.baseline.resolve(), args, root)
        limits = {t: decode_limit(paths, size, args.repeats, t) for t in (1, 2)}
        for run in limits.values():
            run()
        best: dict[tuple[str, str], list[float]] = {}  # (row, side) -> [wall, cpu]
        pairs: dict[str, list[float]] = {name: [] for name in LOADERS}
        for r in range(args.rounds):
            for name in LOADERS:
                order = list(sides) if r % 2 == 0 else list(sides)[::-1]
                walls = {}
                for side in order:
                    wall, cpu = sides[side].time(name)
                    walls[side] = wall
                    old = best.get((name, side), [float("inf")] * 2)
                    best[name, side] = [min(old[0], wall), min(old[1], cpu)]
                if "baseline" in walls:
                    pairs[name].append(walls["baseline"] / walls["new"])
            for t, run in limits.items():
                c0, t0 = time.process_time(), time.perf_counter()
                run()
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                old = best.get((f"decode limit, {t} thread(s)", ""), [float("inf")] * 2)
                best[f"decode limit, {t} thread(s)", ""] = [min(old[0], wall), min(old[1], cpu)]
        where = {side: s.where for side, s in sides.items()}
        for s in sides.values():
            s.close()
        trainer = trainer_rates(root, args.split, args.trainer_steps) if args.trainer_steps else {}

    print(
        f"\nsource: {source}; {len(paths)} episodes x {args.repeats} passes = {n} samples per "
        f"epoch, batch {args.batch_size}, output {size[0]}x{size[1]}; best of {args.rounds} "
        f"alternating rounds; {os.cpu_count()} CPUs; load average before {load_before:.2f}, "
        f"after {os.getloadavg()[0]:.2f}; {time.perf_counter() - t_start:.0f} s"
    )
    for side, path in where.items():
        print(f"{side}: loaders from {path}")
    top = max(trainer.values(), default=None)
    limit2 = n / best["decode limit, 2 thread(s)", ""][0]
    print(
        "\n| row | samples/s | CPU ms/sample | new / baseline: best (paired median) "
        "| vs 2-thread decode limit | x trainer |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for (name, side), (wall, cpu) in best.items():
        rate = n / wall
        versus = ""
        if side == "new" and (name, "baseline") in best:
            ratio = best[name, "baseline"][0] / wall
            versus = f"{ratio:.2f}x ({statistics.median(pairs[name]):.2f}x)"
        times = f"{rate / top:.1f}x" if top and side != "" else ""
        label = f"{name} [{side}]" if side else name
        print(
            f"| {label} | {rate:.0f} | {1e3 * cpu / n:.2f} | {versus} "
            f"| {100 * rate / limit2:.0f}% | {times} |"
        )
    for tf, rate in trainer.items():
        print(f"| trainer, tiny S-MSP train_step, teacher forcing {tf:g} | {rate:.1f} | | | | |")
    figures = {
        "source": source,
        "samples_per_epoch": n,
        "rows": [
            {
                "row": name,
                "side": side,
                "samples_per_s": n / wall,
                "cpu_ms_per_sample": 1e3 * cpu / n,
                "new_over_baseline_best": (
                    best[name, "baseline"][0] / wall
                    if side == "new" and (name, "baseline") in best
                    else None
                ),
                "new_over_baseline_paired": (
                    statistics.median(pairs[name]) if side == "new" and pairs.get(name) else None
                ),
            }
            for (name, side), (wall, cpu) in best.items()
        ],
        "trainer_samples_per_s": {f"teacher forcing {tf:g}": r for tf, r in trainer.items()},
        "loaders_from": {side: str(path) for side, path in where.items()},
    }
    record.write(args.json, figures, settings_of(args))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--serve":
        _, _, root, split, h, w, bs, repeats = sys.argv
        serve(root, split, (int(h), int(w)), int(bs), int(repeats))
        raise SystemExit(0)
    sys.path.insert(0, str(REPO))
    raise SystemExit(main())
