"""Loader throughput and size: MCAP episodes vs the authors' per-sample files, side by side.

On the same episodes, in one run, with interleaved rounds (the best round of each row counts,
which filters out noise from other processes on the machine), at two output sizes: the
stored resolution ("full") and the training resolution (``--train-size``, 96x144 as in the
tiny config). Every row produces the same model input at that size: uint8 RGB
``[B, V, 3, H, W]`` batches plus poses.

Throughput table, one row per method and size; columns:

- ``samples/s``: episodes per second of wall time, best round;
- ``CPU ms/sample``: CPU time per episode of this process and its loader's workers (all
  their threads; workers from ``/proc/<pid>/task/*/schedstat``);
- ``vs decode limit``: the decode limit's time over this row's time, in %, against the limit
  run by as many threads. The limit is libjpeg-turbo (``simplejpeg``, the fastest decoder
  measured here, into one reused buffer per thread) decoding each sample's V images from
  bytes already in memory in a tight loop, no container, no tensors, with the best method for
  the size (full: plain decoding; training size: reduced-scale JPEG decoding where the size
  allows it, then ``INTER_AREA`` resize). ``cv2.imdecode`` of the same bytes (a fresh output
  array per image) is shown for reference, and so is the limit with each sample written into
  its slot of a batch array (a loader cannot write every sample into one hot buffer).
  Rows compare CPU time (robust to load; not for cold reads, which wait for the disk) and
  wall time, 2-thread and 2-worker rows with the limit run by 2 threads (best round of each);
- ``vs decode limit, paired``: the same ratio per round, with that limit run right before
  the row, median over the rounds: the two times then see the same load on the machine;
- ``vs authors``: the authors' format read the same way (same workers, same threads) over
  ours (>1: ours is faster), wall (and CPU).

Methods: ``decode limit`` (1 and 2 threads) and its references; ``EpisodeDataset`` +
``collate_episodes`` through ``make_loader``'s ``DataLoader`` with 0 workers (1 and 2 decode
threads; the default is one per CPU; the next batch is read and decoding while the loop uses
the current one; ``without reading ahead``: a plain ``DataLoader`` over the same dataset) and
with 2 workers (one decode thread each, the default); the
authors' format: per sample one ``.npy`` image per view (their sample has one 480x720
top-down image; each of our V views becomes one ``.npy`` so both sides carry the same
pixels), ``meta.json`` and ``trajectory.csv``, read into the same tensors (at the training
size each image is resized with ``INTER_AREA``) by 1 thread, by 2 threads (the samples of a
batch side by side) or by 2 workers. An epoch visits the episodes ``--repeats`` times (4),
for every reader and the limit alike: with 32 episodes and batch 8 an epoch would otherwise
be 4 batches, and the start of each (the first batch has nothing read ahead, workers start
on their prefetch) would weigh as it never does in training. ``cold``: every file of that
format evicted from the page cache (``posix_fadvise``) before each pass, which visits each
file once, and no file parsed before by the dataset, as when a corpus is larger than memory
and than the dataset's cache of parsed files;
``consumer reads the pixels``: the loop over the batches also reads every pixel once (their
maximum, in memory order), as a training step does; a worker's batch arrives in shared
memory that this process has to map, so reading it costs page faults unless the mapping is
kept (compared with the authors' format only: the decode limit has no consumer);
``memory cache, epoch >= 2``: ``EpisodeDataset(cache="memory")`` after a first epoch filled
the cache (each worker keeps its own), the realistic comparison for multi-epoch training,
against the authors' format (which has no cache) read the same epoch.

Disk table: bytes of the MCAP episodes (a) rewritten with their static t = 0 views only,
the content of the authors' sample, like for like, and (b) as stored, with stream frames.

Episodes come from ``--corpus`` (e.g. ``datagen build --preset mini``) or are synthesised
with the real episode writer: 4 views of 480x720 JPEG of a projected warehouse layout.

    python benchmarks/bench_loader.py [--corpus ROOT --split train] [--episodes 40]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import simplejpeg
import torch
from torch.utils.data import DataLoader, Dataset

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from loaders.collate import collate_episodes  # noqa: E402
from loaders.dataset import (  # noqa: E402
    EpisodeDataset,
    jpeg_size,
    make_loader,
    reduction_factor,
)
from loaders.shm import memory_order  # noqa: E402
from schemas.cli import HelpFormatter  # noqa: E402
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
        self,
        folders: list[Path],
        size: tuple[int, int] | None = None,
        channels_last: bool = True,
        pool: ThreadPoolExecutor | None = None,
    ) -> None:
        self.folders = [str(f) for f in folders]
        self.size = size
        self.channels_last = channels_last
        self.pool = pool  # reads the samples of a batch side by side, like our decode threads

    def __len__(self) -> int:
        return len(self.folders)

    def __getitems__(self, indices: list[int]) -> list[dict]:
        if self.pool is None:
            return [self[i] for i in indices]
        return list(self.pool.map(self.__getitem__, indices))

    def __getstate__(self) -> dict:
        return {**self.__dict__, "pool": None}  # a worker reads with one thread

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


@dataclasses.dataclass
class Row:
    """One measured method: what it runs, the threads it uses (``"1 thread"``, ``"2 threads"``
    or ``"workers"``), the rows it is compared with, and its best times over the rounds."""

    run: Callable[[], None]
    threads: str
    limit: str | None = None  # the decode-limit row with as many threads
    versus: str | None = None  # the authors'-format row read the same way
    samples: int = 0  # samples per pass
    wall: float = float("inf")  # best seconds per sample
    cpu: float = float("inf")
    # The limit's time over this row's in each round, the limit run right before the row.
    paired_wall: list[float] = dataclasses.field(default_factory=list)
    paired_cpu: list[float] = dataclasses.field(default_factory=list)


def loader_pass(loader: DataLoader, read: bool = False) -> Callable[[], None]:
    """One epoch of ``loader``; with ``read``, the consumer also reads every pixel of each
    batch once (as a training step does), which is when the pages of a batch that came from
    a worker are first touched in this process."""

    def run() -> None:
        for batch in loader:
            if read:
                images = batch["images"]  # read in memory order: one pass, no copy
                images.permute(*memory_order(images)).reshape(-1).numpy().max()

    run.loader = loader  # type: ignore[attr-defined]
    return run


def timed(row: Row) -> tuple[float, float]:
    """Wall and CPU seconds per sample of one pass of ``row`` (CPU of this process and of its
    loader's workers)."""
    c0, w0 = time.process_time(), workers_cpu(row.run)
    t0 = time.perf_counter()
    row.run()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0 + workers_cpu(row.run) - w0
    return wall / row.samples, cpu / row.samples


def workers_cpu(run: Callable[[], None]) -> float:
    """CPU seconds used so far by the worker processes (all their threads) of the loader
    that ``run`` iterates; 0 without workers."""
    loader = getattr(run, "loader", None)
    iterator = getattr(loader, "_iterator", None)
    total = 0
    for worker in getattr(iterator, "_workers", ()):
        for stat in Path(f"/proc/{worker.pid}/task").glob("*/schedstat"):
            with contextlib.suppress(OSError, ValueError, IndexError):  # the thread ended
                total += int(stat.read_text().split()[0])  # ns on a CPU
    return total / 1e9


def cold(
    run: Callable[[], None], files: list[Path], dataset: EpisodeDataset | None = None
) -> Callable[[], None]:
    """``run`` with ``files`` evicted from the page cache first and, for ``dataset``, no file
    parsed before: every file is read as for the first time (a corpus larger than memory and
    than the dataset's cache of parsed files)."""

    def go() -> None:
        evict(files)
        if dataset is not None:
            dataset._indexes.clear()
            dataset._heads.clear()
        run()

    return go


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=HelpFormatter
    )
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
    parser.add_argument(
        "--repeats",
        type=int,
        default=4,
        help="passes over the episodes per epoch (not for cold reads), so an epoch has as "
        "many batches as in training and starting one is not a quarter of its time",
    )
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.rounds < 1 or args.batch_size < 1 or args.episodes < 1:
        parser.error("--repeats, --rounds, --batch-size and --episodes must be >= 1")
    repeats = args.repeats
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
        encoded *= repeats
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
        rows: dict[tuple[str, str], Row] = {}
        loaders: list[DataLoader] = []
        one, two = "1 thread", "2 threads"
        for key, size in sizes.items():

            def ours(
                size: tuple[int, int] | None,
                threads: int | None = None,
                cache: str | None = None,
                repeats: int = repeats,
            ) -> EpisodeDataset:
                ds = EpisodeDataset(
                    root,
                    args.split,
                    image_size=size,
                    cache=cache,
                    channels_last=channels_last,
                    decode_threads=threads,
                )
                ds.files = list(full.files) * repeats
                return ds

            # Two decode threads, like the 2-thread limit (the default on a 2-CPU machine).
            default, single = ours(size, threads=2), ours(size, threads=1)
            cached = ours(size, cache="memory")

            def authors(
                size: tuple[int, int] | None,
                passes: int,
                pool: ThreadPoolExecutor | None = None,
                **kwargs: Any,
            ) -> DataLoader:
                """The authors' format at ``size``, every sample visited ``passes`` times per
                epoch."""
                data = AuthorsFormat(folders * passes, size, channels_last, pool=pool)
                return DataLoader(data, batch_size=bs, collate_fn=authors_collate, **kwargs)

            workers = {"num_workers": 2, "persistent_workers": True}
            o0, o1 = make_loader(default, bs), make_loader(single, bs)
            # Cold rows forget what their datasets parsed: datasets of their own, which visit
            # each file once per pass (a second visit would find it in the page cache).
            cold2, cold1 = ours(size, threads=2, repeats=1), ours(size, threads=1, repeats=1)
            tc0, tc02 = authors(size, 1), authors(size, 1, pool)
            o2 = make_loader(default, bs, **workers)
            c0, c2 = make_loader(cached, bs), make_loader(cached, bs, **workers)
            t0, t02 = authors(size, repeats), authors(size, repeats, pool)
            t2 = authors(size, repeats, **workers)
            loaders += [o2, c2, t2]
            # Both sides hand the model the same tensors: same pixels at the stored size (close
            # ones at the training size, where ours decode at a reduced DCT scale), same layout.
            mine, other = next(iter(o0))["images"], next(iter(t0))["images"]
            assert mine.shape == other.shape and mine.stride() == other.stride(), key
            assert size is not None or torch.equal(mine, other), "pixels differ at full size"
            assert torch.equal(next(iter(o1))["images"], mine), "threads change the pixels"
            lim1, lim2 = "decode limit, 1 thread", "decode limit, 2 threads"
            a1, a12 = (
                "authors' format, 0 workers, 1 thread",
                "authors' format, 0 workers, 2 threads",
            )
            a2, a1c = "authors' format, 2 workers", "authors' format, 0 workers, 1 thread, cold"
            a12c = "authors' format, 0 workers, 2 threads, cold"
            a12r = "authors' format, 0 workers, 2 threads, consumer reads the pixels"
            a2r = "authors' format, 2 workers, consumer reads the pixels"
            table = {
                lim1: Row(limit(size, 1), one),
                lim2: Row(limit(size, 2), two),
                "cv2.imdecode, 1 thread (reference)": Row(limit(size, 1, "cv2"), one, lim1),
                "decode into batches, 1 thread (reference)": Row(
                    limit_into_batches(size), one, lim1
                ),
                "EpisodeDataset, 0 workers, 1 decode thread": Row(loader_pass(o1), one, lim1, a1),
                "EpisodeDataset, 0 workers, 2 decode threads": Row(loader_pass(o0), two, lim2, a12),
                "EpisodeDataset, 0 workers, 2 decode threads, without reading ahead": Row(
                    loader_pass(DataLoader(default, batch_size=bs, collate_fn=collate_episodes)),
                    two,
                    lim2,
                    a12,
                ),
                "EpisodeDataset, 2 workers": Row(loader_pass(o2), "workers", lim2, a2),
                a1: Row(loader_pass(t0), one, lim1),
                a12: Row(loader_pass(t02), two, lim2),
                a2: Row(loader_pass(t2), "workers", lim2),
                "EpisodeDataset, 0 workers, 1 decode thread, cold": Row(
                    cold(loader_pass(make_loader(cold1, bs)), mcap_files, cold1), one, lim1, a1c
                ),
                "EpisodeDataset, 0 workers, 2 decode threads, cold": Row(
                    cold(loader_pass(make_loader(cold2, bs)), mcap_files, cold2), two, lim2, a12c
                ),
                a1c: Row(cold(loader_pass(tc0), authors_files), one, lim1),
                a12c: Row(cold(loader_pass(tc02), authors_files), two, lim2),
                "EpisodeDataset, 0 workers, 2 decode threads, consumer reads the pixels": Row(
                    loader_pass(o0, read=True), two, None, a12r
                ),
                "EpisodeDataset, 2 workers, consumer reads the pixels": Row(
                    loader_pass(o2, read=True), "workers", None, a2r
                ),
                a12r: Row(loader_pass(t02, read=True), two),
                a2r: Row(loader_pass(t2, read=True), "workers"),
                "EpisodeDataset, memory cache, epoch >= 2, 0 workers": Row(
                    loader_pass(c0), two, lim2, a12
                ),
                "EpisodeDataset, memory cache, epoch >= 2, 2 workers": Row(
                    loader_pass(c2), "workers", lim2, a2
                ),
            }
            for name, row in table.items():
                row.samples = n if "cold" in name else n * repeats
            rows.update({(key, name): row for name, row in table.items()})
        # Warm-up: workers started, caches and page cache filled; twice, because starting a
        # worker (a fork) makes this process's buffers copy-on-write until written once more.
        for _ in range(2):
            for row in rows.values():
                row.run()
        for _ in range(args.rounds):
            for (key, _name), row in rows.items():
                limit_row = rows[key, row.limit] if row.limit is not None else None
                before = timed(limit_row) if limit_row is not None else None
                wall, cpu = timed(row)
                row.wall, row.cpu = min(row.wall, wall), min(row.cpu, cpu)
                if before is not None:
                    row.paired_wall.append(before[0] / wall)
                    row.paired_cpu.append(before[1] / cpu)
        pool.shutdown()
        del loaders

    print(
        f"\nsource: {source}; {n} episodes, {V} views {H}x{W} (training size "
        f"{train_hw[0]}x{train_hw[1]}: JPEG decoded at 1/{factor} scale), batch {bs}, stream "
        f"frames per file: {stream_frames}; images {'channels-last' if channels_last else 'CHW'}; "
        f"{n * repeats} samples per epoch ({repeats} passes; cold rows {n}); "
        f"best of {args.rounds} interleaved rounds; "
        f"{os.cpu_count()} CPUs; load average before {load_before[0]:.2f}, after "
        f"{os.getloadavg()[0]:.2f}; {time.perf_counter() - t_start:.0f} s\n"
    )
    print(
        "| size | method | samples/s | CPU ms/sample | vs decode limit | vs decode limit, paired "
        "| vs authors' format |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for (key, name), row in rows.items():
        rate = 1 / row.wall
        vs_limit = "100%" if name == "decode limit, 1 thread" else ""
        paired = ""
        if row.limit is not None:
            limit_row = rows[key, row.limit]
            vs_limit = f"{100 * limit_row.wall / row.wall:.0f}% wall"
            if "cold" not in name:  # reading from disk waits without using a CPU
                vs_limit = f"{100 * limit_row.cpu / row.cpu:.0f}% CPU, " + vs_limit
            if row.threads != one:
                vs_limit += " (of 2 threads)"
            paired = f"{100 * statistics.median(row.paired_wall):.0f}% wall"
            if "cold" not in name:
                paired = f"{100 * statistics.median(row.paired_cpu):.0f}% CPU, " + paired
        vs_other = ""
        if row.versus is not None:
            other = rows[key, row.versus]
            vs_other = f"{other.wall / row.wall:.2f}x wall"
            if "cold" not in name:
                vs_other += f", {other.cpu / row.cpu:.2f}x CPU"
        cpu_ms = 1e3 * row.cpu
        print(
            f"| {label[key]} | {name} | {rate:.1f} | {cpu_ms:.2f} | {vs_limit} | {paired} "
            f"| {vs_other} |"
        )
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
