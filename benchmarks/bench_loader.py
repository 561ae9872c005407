"""Loader throughput and size: MCAP episodes vs the authors' per-sample files, side by side.

On the same episodes, in one run, with interleaved rounds (the best round of each counts,
which filters out noise from other processes on the machine):

- the decode limit: ``cv2.imdecode`` of each sample's V images from bytes in memory, no
  container, no tensors (1 thread; and 2 threads, the fair mate of 2 workers);
- ``EpisodeDataset`` + ``collate_episodes`` through a ``DataLoader`` with 0 and 2 workers;
- the authors' format: per sample one ``.npy`` image per view (their sample has one 480x720
  top-down image; here each of our V views becomes one ``.npy`` so both sides carry the same
  pixels), ``meta.json`` and ``trajectory.csv``, read into the same tensors;
- both formats "cold": every file evicted from the page cache (``posix_fadvise``) before
  each pass, as when a corpus is larger than memory.

Episodes come from ``--corpus`` (e.g. ``datagen build --preset mini``) or are synthesised
with the real episode writer: 4 views of 480x720 JPEG of a projected warehouse layout.

    python benchmarks/bench_loader.py [--corpus ROOT --split train] [--episodes 40]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from loaders.dataset import EpisodeDataset, make_loader  # noqa: E402
from schemas.episode import read_episode  # noqa: E402


def synthesise(root: Path, episodes: int, seed: int, stream_stride: int) -> Path:
    from tests.loaders.conftest import write_corpus

    return write_corpus(
        root,
        {"train": episodes},
        seed=seed,
        per_split={"train": {"height": 480, "width": 720, "frame_stride": stream_stride}},
    )


def to_authors_format(ds: EpisodeDataset, out: Path) -> list[Path]:
    """One folder per sample: ``image_<v>.npy`` (HxWx3 RGB), ``meta.json``, ``trajectory.csv``."""
    folders = []
    for f in ds.files:
        ep = read_episode(f.path, stream=False)
        d = out / ep.episode_id
        d.mkdir(parents=True, exist_ok=True)
        for v, cam in enumerate(ep.cameras):
            bgr = cv2.imdecode(np.frombuffer(ep.images[cam.name].data, np.uint8), cv2.IMREAD_COLOR)
            np.save(d / f"image_{v}.npy", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        a = ep.arena
        meta = {
            "formula": ep.formula,
            "start_pose": list(ep.start_pose),
            "image_extent": [a.x_min, a.x_max, a.y_min, a.y_max],
            "views": len(ep.cameras),
        }
        (d / "meta.json").write_text(json.dumps(meta))
        with open(d / "trajectory.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t", "x", "y", "yaw", "v", "w"])
            for t, (x, y, yaw) in enumerate(ep.trajectory.tolist()):
                w.writerow([t, repr(x), repr(y), repr(yaw), repr(ep.v[t]), repr(ep.w[t])])
        folders.append(d)
    return folders


class AuthorsFormat(Dataset):
    """Reads the per-sample folders into the same tensors as ``EpisodeDataset``."""

    def __init__(self, folders: list[Path]) -> None:
        self.folders = [str(f) for f in folders]

    def __len__(self) -> int:
        return len(self.folders)

    def __getitem__(self, i: int) -> dict:
        d = self.folders[i]
        meta = json.loads(Path(d, "meta.json").read_text())
        views = [np.load(os.path.join(d, f"image_{v}.npy")) for v in range(meta["views"])]
        images = np.ascontiguousarray(np.stack(views).transpose(0, 3, 1, 2))
        with open(os.path.join(d, "trajectory.csv"), newline="") as fh:
            rows = list(csv.reader(fh))[1:]
        traj = np.array([[float(r[1]), float(r[2]), float(r[3])] for r in rows], np.float32)
        return {
            "images": torch.from_numpy(images),
            "start_pose": torch.tensor(meta["start_pose"], dtype=torch.float32),
            "trajectory": torch.from_numpy(traj[1:]),
            "formula": meta["formula"],
        }


def authors_collate(items: list[dict]) -> dict:
    return {
        "images": torch.stack([it["images"] for it in items]),
        "start_pose": torch.stack([it["start_pose"] for it in items]),
        "trajectory": torch.stack([it["trajectory"] for it in items]),
        "formula": [it["formula"] for it in items],
    }


def evict(paths: Iterable[Path]) -> None:
    """Drop these files (only these) from the page cache."""
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def tree_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--corpus", type=Path, default=None, help="existing corpus root")
    parser.add_argument("--split", default="train")
    parser.add_argument("--episodes", type=int, default=40, help="episodes to synthesise/use")
    parser.add_argument("--stream-stride", type=int, default=0, help="synthetic stream frames")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    # Collation runs single-threaded, as it does in DataLoader workers (torch.stack of uint8
    # with several intra-op threads is several times slower on small machines).
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory(prefix="bench_loader_") as tmp:
        work = Path(tmp)
        if args.corpus is None:
            t0 = time.perf_counter()
            root = synthesise(work / "corpus", args.episodes, args.seed, args.stream_stride)
            print(f"synthesised {args.episodes} episodes in {time.perf_counter() - t0:.1f} s")
            source = "synthetic (real writer), 4 views 480x720 JPEG q90"
        else:
            root = args.corpus
            source = f"corpus {root} (split {args.split})"
        ds = EpisodeDataset(root, args.split)
        if args.corpus is not None and len(ds) > args.episodes:
            ds.files = ds.files[: args.episodes]
        n = len(ds)
        folders = to_authors_format(ds, work / "authors")
        authors = AuthorsFormat(folders)
        mcap_files = [Path(f.path) for f in ds.files]
        authors_files = tree_files(work / "authors")
        mcap_bytes = sum(p.stat().st_size for p in mcap_files)
        authors_bytes = sum(p.stat().st_size for p in authors_files)
        sample = ds[0]
        V, _, H, W = sample["images"].shape
        stream_frames = sum(len(read_episode(p).stream) for p in mcap_files[:1])

        encoded = []
        for p in mcap_files:
            images = read_episode(p, stream=False).images.values()
            encoded.append([np.frombuffer(im.data, np.uint8) for im in images])

        def decode_limit() -> None:
            for views in encoded:
                for buf in views:
                    cv2.imdecode(buf, cv2.IMREAD_COLOR)

        pool = ThreadPoolExecutor(2)

        def decode_limit_2threads() -> None:
            def one(views: list[np.ndarray]) -> None:
                for buf in views:
                    cv2.imdecode(buf, cv2.IMREAD_COLOR)

            list(pool.map(one, encoded))

        def loader_pass(loader: DataLoader) -> Callable[[], None]:
            def run() -> None:
                for _ in loader:
                    pass

            return run

        bs = args.batch_size
        ours0 = make_loader(ds, batch_size=bs)
        ours2 = make_loader(ds, batch_size=bs, num_workers=2, persistent_workers=True)
        theirs0 = DataLoader(authors, batch_size=bs, collate_fn=authors_collate)
        theirs2 = DataLoader(
            authors,
            batch_size=bs,
            collate_fn=authors_collate,
            num_workers=2,
            persistent_workers=True,
        )

        def cold(run: Callable[[], None], files: list[Path]) -> Callable[[], None]:
            def go() -> None:
                evict(files)
                run()

            return go

        methods: dict[str, Callable[[], None]] = {
            "decode limit (cv2.imdecode, 1 thread)": decode_limit,
            "decode limit (cv2.imdecode, 2 threads)": decode_limit_2threads,
            "EpisodeDataset, 0 workers": loader_pass(ours0),
            "EpisodeDataset, 2 workers": loader_pass(ours2),
            "authors' format, 0 workers": loader_pass(theirs0),
            "authors' format, 2 workers": loader_pass(theirs2),
            "EpisodeDataset, 0 workers, cold": cold(loader_pass(ours0), mcap_files),
            "authors' format, 0 workers, cold": cold(loader_pass(theirs0), authors_files),
        }
        for run in methods.values():  # warm-up: workers started, files in the page cache
            run()
        wall = {name: float("inf") for name in methods}
        cpu = {name: float("inf") for name in methods}
        for _ in range(args.rounds):
            for name, run in methods.items():
                c0, t0 = time.process_time(), time.perf_counter()
                run()
                wall[name] = min(wall[name], time.perf_counter() - t0)
                cpu[name] = min(cpu[name], time.process_time() - c0)
        pool.shutdown()
        del ours2, theirs2

    # Worker processes' CPU time is not in process_time(): those rows compare wall time.
    in_process = {name: "2 workers" not in name for name in methods}
    limit1, limit2 = (
        "decode limit (cv2.imdecode, 1 thread)",
        "decode limit (cv2.imdecode, 2 threads)",
    )
    print(
        f"\nsource: {source}; {n} episodes, {V} views {H}x{W}, batch {bs}, stream frames "
        f"per file: {stream_frames}; best of {args.rounds} interleaved rounds; "
        f"{os.cpu_count()} CPUs\n"
    )
    print("| method | samples/s (wall) | CPU ms/sample | vs decode limit | vs authors' format |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name in methods:
        rate = n / wall[name]
        cpu_ms = f"{1e3 * cpu[name] / n:.2f}" if in_process[name] else "(workers)"
        if name.startswith("decode"):
            vs_limit = "100%" if name == limit1 else f"{100 * cpu[limit1] / cpu[name]:.0f}% (CPU)"
        elif "cold" in name:
            vs_limit = f"{100 * wall[limit1] / wall[name]:.0f}% (wall)"
        elif in_process[name]:
            vs_limit = f"{100 * cpu[limit1] / cpu[name]:.0f}% (CPU)"
        else:
            vs_limit = f"{100 * wall[limit2] / wall[name]:.0f}% (wall, 2 threads)"
        vs_other = ""
        if name.startswith("EpisodeDataset"):
            other = name.replace("EpisodeDataset", "authors' format")
            vs_other = f"{wall[other] / wall[name]:.2f}x (wall)"
            if in_process[name] and "cold" not in name:
                vs_other += f", {cpu[other] / cpu[name]:.2f}x (CPU)"
        print(f"| {name} | {rate:.1f} | {cpu_ms} | {vs_limit} | {vs_other} |")
    print()
    print("| format | bytes on disk | bytes/sample | ratio |")
    print("| --- | ---: | ---: | ---: |")
    print(f"| MCAP episodes | {mcap_bytes:,} | {mcap_bytes // n:,} | 1.00 |")
    print(
        f"| authors' format (.npy per view + meta.json + trajectory.csv) | {authors_bytes:,} | "
        f"{authors_bytes // n:,} | {authors_bytes / mcap_bytes:.2f}x larger |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
