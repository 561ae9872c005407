"""Loader throughput and size: MCAP episodes vs the authors' per-sample files, side by side.

On the same episodes, in one run, with interleaved rounds (the best round of each row counts,
which filters out noise from other processes on the machine), at two output sizes: the
stored resolution ("full") and the training resolution (``--train-size``, 96x144 as in the
tiny config). Every row produces the same model input at that size: uint8 RGB
``[B, V, 3, H, W]`` batches plus poses.

Throughput table, one row per method and size; columns:

- ``samples/s``: episodes per second of wall time, best round;
- ``CPU ms/sample``: CPU time of this process per episode (rows with workers do their work
  in other processes, so they have none);
- ``vs decode limit``: the decode limit's time over this row's time, in %. The limit is
  libjpeg-turbo (``simplejpeg``, the fastest decoder measured here, into one reused buffer)
  decoding each sample's V images from bytes already in memory in a tight loop, no
  container, no tensors, with the best method for the size (full: plain decoding; training
  size: reduced-scale JPEG decoding where the size allows it, then ``INTER_AREA`` resize).
  ``cv2.imdecode`` of the same bytes (a fresh output array per image) is shown for reference,
  and so is the limit with each sample written into its slot of a batch array (a loader cannot
  write every sample into one hot buffer).
  0-worker rows compare CPU time with the 1-thread limit (robust to load) and wall time;
  2-worker rows compare wall time with the limit run by 2 threads;
- ``vs authors``: the authors' format time over ours (>1: ours is faster), wall (and CPU).

Methods: ``decode limit`` (1 and 2 threads) and its ``cv2.imdecode`` reference;
``EpisodeDataset`` + ``collate_episodes`` through a ``DataLoader`` with 0 and 2 workers;
the authors' format: per sample one ``.npy`` image per view (their sample has one 480x720
top-down image; each of our V views becomes one ``.npy`` so both sides carry the same
pixels), ``meta.json`` and ``trajectory.csv``, read into the same tensors (at the training
size each image is resized with ``INTER_AREA``);
``cold``: every file of that format evicted from the page cache (``posix_fadvise``) before
each pass, as when a corpus is larger than memory; ``memory cache, epoch >= 2``:
``EpisodeDataset(cache="memory")`` after a first epoch filled the cache (each worker keeps
its own), the realistic comparison for multi-epoch training, against the authors' format
(which has no cache) read the same epoch.

Disk table: bytes of the MCAP episodes (a) rewritten with their static t = 0 views only,
the content of the authors' sample, like for like, and (b) as stored, with stream frames.

Episodes come from ``--corpus`` (e.g. ``datagen build --preset mini``) or are synthesised
with the real episode writer: 4 views of 480x720 JPEG of a projected warehouse layout.

    python benchmarks/bench_loader.py [--corpus ROOT --split train] [--episodes 40]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import simplejpeg
import torch
from torch.utils.data import DataLoader, Dataset

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from loaders.dataset import (  # noqa: E402
    EpisodeDataset,
    jpeg_size,
    make_loader,
    reduction_factor,
)
from schemas.episode import read_episode, write_episode  # noqa: E402

_REDUCED = {
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}


def render_corpus(root: Path, episodes: int, seed: int) -> Path:
    """A real corpus: ``datagen build`` of ``episodes`` train episodes (pybullet renders)."""
    from datagen.build import BuildConfig, build

    build(BuildConfig(out=root, splits=("train",), episodes=episodes, seed=seed, progress=False))
    return root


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
    """Reads the per-sample folders into the same tensors as ``EpisodeDataset`` (images in
    the same memory layout: channels-last unless ``channels_last=False``)."""

    def __init__(
        self, folders: list[Path], size: tuple[int, int] | None = None, channels_last: bool = True
    ) -> None:
        self.folders = [str(f) for f in folders]
        self.size = size
        self.channels_last = channels_last

    def __len__(self) -> int:
        return len(self.folders)

    def __getitem__(self, i: int) -> dict:
        d = self.folders[i]
        meta = json.loads(Path(d, "meta.json").read_text())
        views = [np.load(os.path.join(d, f"image_{v}.npy")) for v in range(meta["views"])]
        if self.size is not None:
            h, w = self.size
            views = [cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in views]
        hwc = np.stack(views)
        images = hwc if self.channels_last else np.ascontiguousarray(hwc.transpose(0, 3, 1, 2))
        with open(os.path.join(d, "trajectory.csv"), newline="") as fh:
            rows = list(csv.reader(fh))[1:]
        traj = np.array([[float(r[1]), float(r[2]), float(r[3])] for r in rows], np.float32)
        return {
            "images": torch.from_numpy(images),  # [V, H, W, 3] when channels-last
            "channels_last": self.channels_last,
            "start_pose": torch.tensor(meta["start_pose"], dtype=torch.float32),
            "trajectory": torch.from_numpy(traj[1:]),
            "formula": meta["formula"],
        }


def authors_collate(items: list[dict]) -> dict:
    images = torch.stack([it["images"] for it in items])
    return {
        "images": images.permute(0, 1, 4, 2, 3) if items[0]["channels_last"] else images,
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


def static_only_bytes(paths: list[Path], out: Path) -> int:
    """Bytes of the episodes rewritten without their stream frames (t = 0 views only)."""
    out.mkdir(parents=True, exist_ok=True)
    total = 0
    for p in paths:
        ep = read_episode(p)
        target = out / p.name
        write_episode(target, dataclasses.replace(ep, stream=[]))
        total += target.stat().st_size
    return total


def decoder(size: tuple[int, int] | None, library: str) -> Callable[[np.ndarray], np.ndarray]:
    """The fastest decoding of one encoded view to ``size`` (None: stored size) with
    ``library``: ``simplejpeg`` into a reused buffer, or ``cv2.imdecode``."""
    scratch = np.empty(0, np.uint8)

    def decode(buf: np.ndarray) -> np.ndarray:
        nonlocal scratch
        stored = jpeg_size(buf.data)
        assert stored is not None, "the benchmark's episodes hold JPEGs"
        factor = 1 if size is None else reduction_factor(stored, size)
        if library == "cv2":
            img = cv2.imdecode(buf, _REDUCED[factor] if factor > 1 else cv2.IMREAD_COLOR)
        else:
            h, w = -(-stored[0] // factor), -(-stored[1] // factor)
            if scratch.size != h * w * 3:
                scratch = np.empty((h, w, 3), np.uint8)
            img = simplejpeg.decode_jpeg(
                buf, "RGB", min_height=h, min_width=w, min_factor=factor, buffer=scratch
            )
        if size is not None and img.shape[:2] != size:
            img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)
        return img

    return decode


def loader_pass(loader: DataLoader) -> Callable[[], None]:
    def run() -> None:
        for _ in loader:
            pass

    return run


def cold(run: Callable[[], None], files: list[Path]) -> Callable[[], None]:
    def go() -> None:
        evict(files)
        run()

    return go


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--corpus", type=Path, default=None, help="existing corpus root")
    parser.add_argument(
        "--synthetic",
        action="store_true",
        help="without --corpus: synthetic projected-layout images instead of a datagen build",
    )
    parser.add_argument(
        "--channels-first",
        action="store_true",
        help="contiguous [V, 3, H, W] images on both sides instead of channels-last",
    )
    parser.add_argument("--split", default="train")
    parser.add_argument("--episodes", type=int, default=32, help="episodes to synthesise/use")
    parser.add_argument("--stream-stride", type=int, default=0, help="synthetic stream frames")
    parser.add_argument("--train-size", type=int, nargs=2, default=(96, 144), metavar=("H", "W"))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    # Collation runs single-threaded, as it does in DataLoader workers (torch.stack of uint8
    # with several intra-op threads is several times slower on small machines).
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    t_start = time.perf_counter()

    with tempfile.TemporaryDirectory(prefix="bench_loader_") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        if args.corpus is None and args.synthetic:
            root = synthesise(work / "corpus", args.episodes, args.seed, args.stream_stride)
            print(f"synthesised {args.episodes} episodes in {time.perf_counter() - t0:.1f} s")
            source = "synthetic (real writer), 4 views 480x720 JPEG q90"
        elif args.corpus is None:
            root = render_corpus(work / "corpus", args.episodes, args.seed)
            print(f"built {args.episodes} episodes in {time.perf_counter() - t0:.1f} s")
            source = "datagen build (pybullet renders, 4 views 480x720 JPEG q90)"
        else:
            root = args.corpus
            source = f"corpus {root} (split {args.split})"
        channels_last = not args.channels_first
        full = EpisodeDataset(root, args.split, channels_last=channels_last)
        if len(full) > args.episodes:
            full.files = full.files[: args.episodes]
        n = len(full)
        train_hw = (int(args.train_size[0]), int(args.train_size[1]))
        small = EpisodeDataset(root, args.split, image_size=train_hw, channels_last=channels_last)
        small.files = list(full.files)
        mcap_files = [Path(f.path) for f in full.files]
        folders = to_authors_format(full, work / "authors")
        authors_files = tree_files(work / "authors")
        mcap_bytes = sum(p.stat().st_size for p in mcap_files)
        static_bytes = static_only_bytes(mcap_files, work / "static")
        authors_bytes = sum(p.stat().st_size for p in authors_files)
        V, _, H, W = full[0]["images"].shape
        stream_frames = len({fr.t for fr in read_episode(mcap_files[0]).stream})
        factor = reduction_factor((H, W), train_hw)

        encoded = []
        for p in mcap_files:
            images = read_episode(p, stream=False).images.values()
            encoded.append([np.frombuffer(im.data, np.uint8) for im in images])
        pool = ThreadPoolExecutor(2)

        def limit(
            size: tuple[int, int] | None, threads: int, library: str = "simplejpeg"
        ) -> Callable[[], None]:
            decoders = threading.local()  # one scratch buffer per thread

            def one(views: list[np.ndarray]) -> None:
                if not hasattr(decoders, "decode"):
                    decoders.decode = decoder(size, library)
                for buf in views:
                    decoders.decode(buf)

            def run() -> None:
                if threads == 1:
                    for views in encoded:
                        one(views)
                else:
                    list(pool.map(one, encoded))

            return run

        bs = args.batch_size

        def limit_into_batches(size: tuple[int, int] | None) -> Callable[[], None]:
            """The 1-thread limit, each sample's views written into its slot of one of three
            batch arrays (in the loader's layout), as any loader must, not one hot buffer."""
            decode = decoder(size, "simplejpeg")
            h, w = size if size is not None else (H, W)
            pixel = (h, w, 3) if channels_last else (3, h, w)
            batches = [np.zeros((bs, V, *pixel), np.uint8) for _ in range(3)]

            def run() -> None:
                for i, views in enumerate(encoded):
                    slot = batches[(i // bs) % 3][i % bs]
                    for v, buf in enumerate(views):
                        if not channels_last:
                            cv2.split(decode(buf), [slot[v, 0], slot[v, 1], slot[v, 2]])
                        elif size is None:
                            simplejpeg.decode_jpeg(buf, "RGB", buffer=slot[v])
                        else:  # reduced decode and area resize, then into the slot
                            slot[v] = decode(buf)

            return run

        sizes = {"full": None, "train": train_hw}
        label = {"full": f"{H}x{W}", "train": f"{train_hw[0]}x{train_hw[1]}"}
        methods: dict[tuple[str, str], Callable[[], None]] = {}
        loaders: list[DataLoader] = []
        for key, size in sizes.items():
            ours = full if size is None else small
            cached = EpisodeDataset(
                root, args.split, image_size=size, cache="memory", channels_last=channels_last
            )
            cached.files = list(full.files)
            theirs = AuthorsFormat(folders, size, channels_last)
            two = {"num_workers": 2, "persistent_workers": True}
            o0, o2 = make_loader(ours, bs), make_loader(ours, bs, **two)
            c0, c2 = make_loader(cached, bs), make_loader(cached, bs, **two)
            t0 = DataLoader(theirs, batch_size=bs, collate_fn=authors_collate)
            t2 = DataLoader(theirs, batch_size=bs, collate_fn=authors_collate, **two)
            loaders += [o2, c2, t2]
            # Both sides hand the model the same tensors: same pixels at the stored size (close
            # ones at the training size, where ours decode at a reduced DCT scale), same layout.
            mine, other = next(iter(o0))["images"], next(iter(t0))["images"]
            assert mine.shape == other.shape and mine.stride() == other.stride(), key
            assert size is not None or torch.equal(mine, other), "pixels differ at full size"
            methods[key, "decode limit, 1 thread"] = limit(size, 1)
            methods[key, "decode limit, 2 threads"] = limit(size, 2)
            methods[key, "cv2.imdecode, 1 thread (reference)"] = limit(size, 1, "cv2")
            methods[key, "decode into batches, 1 thread (reference)"] = limit_into_batches(size)
            methods[key, "EpisodeDataset, 0 workers"] = loader_pass(o0)
            methods[key, "EpisodeDataset, 2 workers"] = loader_pass(o2)
            methods[key, "authors' format, 0 workers"] = loader_pass(t0)
            methods[key, "authors' format, 2 workers"] = loader_pass(t2)
            methods[key, "EpisodeDataset, 0 workers, cold"] = cold(loader_pass(o0), mcap_files)
            methods[key, "authors' format, 0 workers, cold"] = cold(loader_pass(t0), authors_files)
            methods[key, "EpisodeDataset, memory cache, epoch >= 2, 0 workers"] = loader_pass(c0)
            methods[key, "EpisodeDataset, memory cache, epoch >= 2, 2 workers"] = loader_pass(c2)
        for run in methods.values():  # warm-up: workers started, caches and page cache filled
            run()
        wall = dict.fromkeys(methods, float("inf"))
        cpu = dict.fromkeys(methods, float("inf"))
        for _ in range(args.rounds):
            for name, run in methods.items():
                c0_, t0_ = time.process_time(), time.perf_counter()
                run()
                wall[name] = min(wall[name], time.perf_counter() - t0_)
                cpu[name] = min(cpu[name], time.process_time() - c0_)
        pool.shutdown()
        del loaders

    print(
        f"\nsource: {source}; {n} episodes, {V} views {H}x{W} (training size "
        f"{train_hw[0]}x{train_hw[1]}: JPEG decoded at 1/{factor} scale), batch {bs}, stream "
        f"frames per file: {stream_frames}; images {'channels-last' if channels_last else 'CHW'}; "
        f"best of {args.rounds} interleaved rounds; "
        f"{os.cpu_count()} CPUs; load average before {load_before[0]:.2f}, after "
        f"{os.getloadavg()[0]:.2f}; {time.perf_counter() - t_start:.0f} s\n"
    )
    print("| size | method | samples/s | CPU ms/sample | vs decode limit | vs authors' format |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for key, name in methods:
        in_process = "2 workers" not in name
        lim1, lim2 = (key, "decode limit, 1 thread"), (key, "decode limit, 2 threads")
        rate = n / wall[key, name]
        cpu_ms = f"{1e3 * cpu[key, name] / n:.2f}" if in_process else "(workers)"
        if name.startswith("decode limit"):
            vs_limit = "100%" if "1 thread" in name else ""
        elif "cold" in name:
            vs_limit = f"{100 * wall[lim1] / wall[key, name]:.0f}% wall"
        elif in_process:
            vs_limit = (
                f"{100 * cpu[lim1] / cpu[key, name]:.0f}% CPU, "
                f"{100 * wall[lim1] / wall[key, name]:.0f}% wall"
            )
        else:
            vs_limit = f"{100 * wall[lim2] / wall[key, name]:.0f}% wall (2 threads)"
        vs_other = ""
        if name.startswith("EpisodeDataset"):
            other = (key, name.replace("EpisodeDataset", "authors' format"))
            if "cache" in name:
                other = (key, f"authors' format, {name.rsplit(', ', 1)[1]}")
            vs_other = f"{wall[other] / wall[key, name]:.2f}x wall"
            if in_process and "cold" not in name:
                vs_other += f", {cpu[other] / cpu[key, name]:.2f}x CPU"
        print(f"| {label[key]} | {name} | {rate:.1f} | {cpu_ms} | {vs_limit} | {vs_other} |")
    print()
    print("| content | MCAP bytes/sample | authors' format bytes/sample | authors / MCAP |")
    print("| --- | ---: | ---: | ---: |")
    per = authors_bytes // n
    print(
        f"| static t = 0 views only (like for like) | {static_bytes // n:,} | {per:,} | "
        f"{authors_bytes / static_bytes:.2f}x |"
    )
    print(
        f"| whole MCAP file, {stream_frames} stream frames x {V} views too (authors' sample "
        f"has none) | {mcap_bytes // n:,} | {per:,} | {authors_bytes / mcap_bytes:.2f}x |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
