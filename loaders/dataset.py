"""``EpisodeDataset``: a map-style torch dataset over the MCAP episodes of one corpus split.

Files are read by :mod:`schemas.episode_head`: an item reads only the chunks that hold the
topics it needs (the t = 0 chunk holds the task, layout, cameras, static images and expert
trajectory; stream images live in chunks of their own and are not touched with
``frames="static"``), decodes only the messages it uses, checks the CRC of every chunk it reads
and the metadata record against the messages, and decodes the selected views' JPEGs with
libjpeg-turbo (:mod:`loaders.decode`; at a reduced DCT scale when a smaller ``image_size``
allows). Images are channels-last in memory unless ``channels_last=False``.

Each process keeps, per file version (size, mtime, inode), the file's summary and its parsed
t = 0 messages other than images (of the first :data:`HEAD_CACHE_FILES` files it reads), so a
later read of the file only decompresses and checks the chunk of the images it decodes (and
reads nothing when the image cache has them).

The dataset object holds only the file list and its options, so it pickles cheaply into
``DataLoader`` workers, which open files as they read them; their batches reach the main
process through torch's own worker transport.
"""

from __future__ import annotations

import math
import os
import threading
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, get_worker_info

from loaders.collate import collate_episodes
from loaders.decode import REDUCTION_FACTORS, decode_rgb, reduction_factor
from loaders.download import default_target, download
from loaders.image_cache import ImageCache, cache_key
from schemas.episode import (
    PARSE_ERRORS,
    SUBSETS,
    CorruptEpisodeError,
    FileSummary,
    read_metadata,
    read_summary,
)
from schemas.episode_head import (
    EpisodeHead,
    ImageBytes,
    ImageRef,
    check_place,
    read_head,
    read_images,
    stream_images,
)
from schemas.episode_messages import region_from_message
from schemas.errors import WarehouseSTLError
from schemas.jpeg import jpeg_size
from schemas.manifest import ManifestError, load_manifest, resolve_inside
from schemas.proto import warehouse_stl_pb2 as pb
from schemas.splits import split_spec
from schemas.stl import StlToken

__all__ = [
    "DECODE_THREADS_MAX",
    "HEAD_CACHE_FILES",
    "REDUCTION_FACTORS",
    "CorpusError",
    "EpisodeDataset",
    "EpisodeFile",
    "available_cpus",
    "decode_rgb",
    "jpeg_size",
    "make_loader",
    "reduction_factor",
]

Item = dict[str, Any]
FRAMES = ("static", "stream")
ON_ERROR = ("raise", "skip")
# Bumped whenever decoded pixels for the same options would change.
_PIXEL_VERSION = 2
_READ_ERRORS = (*PARSE_ERRORS, OSError)


class CorpusError(WarehouseSTLError, ValueError):
    """The corpus holds no episodes for what the dataset was asked for (an empty split or
    subsets, or a split its manifest does not list)."""


@dataclass(frozen=True)
class EpisodeFile:
    """One episode file of the dataset."""

    path: str  # local path of the .mcap file
    sha256: str  # hex digest from the manifest ("" when listed without one)
    subset: str  # STL subset ("" when unknown)


@dataclass(frozen=True)
class _FileIndex:
    """The summary of one episode file: enough to find its messages without re-parsing."""

    ident: tuple[int, int, int]  # (size, mtime_ns, inode) of the file it was read from
    summary: FileSummary  # channels, chunk indexes and the ``episode`` metadata record


@dataclass(frozen=True)
class _Head:
    """What the dataset keeps of one episode file's head (read-only arrays)."""

    ident: tuple[int, int, int]  # (size, mtime_ns, inode) of the file it was read from
    task: pb.Task
    cameras: tuple[str, ...]  # selected camera names, in order
    sizes: tuple[tuple[int, int], ...]  # native (height, width) per selected camera
    poses: np.ndarray  # [T+1, 3] float64
    arrays: dict[str, np.ndarray]  # fields copied into each item: K (items' size) and more
    values: dict[str, Any]  # immutable item fields (see _item_fields)
    images: dict[str, ImageRef]  # where each t = 0 image's bytes lie, by camera name


@dataclass
class _Raw:
    """What one read of an episode file gives, before tensors are made."""

    meta: dict[str, str]  # the ``episode`` metadata record (read-only)
    head: _Head  # the parsed t = 0 messages, shared by every read of the file
    static: dict[str, ImageBytes]  # t = 0 image per selected camera
    stream: dict[int, dict[str, ImageBytes]]  # t -> camera -> image

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.head.cameras

    @property
    def sizes(self) -> tuple[tuple[int, int], ...]:
        return self.head.sizes


def _yaw(qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    """Yaw of pure z-rotations ``(0, 0, sin(ψ/2), cos(ψ/2))``, wrapped to (−π, π]."""
    yaw = 2.0 * np.arctan2(qz, qw)
    yaw = np.where(yaw > math.pi, yaw - 2.0 * math.pi, yaw)
    return np.where(yaw <= -math.pi, yaw + 2.0 * math.pi, yaw)


#: Most padded obstacle vertices (``O * P``) an item may hold (real layouts: a few hundred).
MAX_OBSTACLE_POINTS = 1 << 20


def _obstacles(layout: pb.Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Footprints padded to ``[O, P, 2]`` with obstacle and vertex masks."""
    n_vert = max((len(ob.polygon) for ob in layout.obstacles), default=0)
    if len(layout.obstacles) * n_vert > MAX_OBSTACLE_POINTS:
        raise ValueError(
            f"{len(layout.obstacles)} obstacles of up to {n_vert} vertices: more than "
            f"{MAX_OBSTACLE_POINTS} padded vertices"
        )
    polys = [[(p.x, p.y) for p in ob.polygon] for ob in layout.obstacles]
    out = np.zeros((len(polys), n_vert, 2), dtype=np.float32)
    vmask = np.zeros((len(polys), n_vert), dtype=bool)
    for i, poly in enumerate(polys):
        if poly:
            out[i, : len(poly)] = poly
            vmask[i, : len(poly)] = True
    return out, np.ones(len(polys), dtype=bool), vmask


def _item_fields(
    task: pb.Task, layout: pb.Layout, world_from_camera: np.ndarray, poses: np.ndarray
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """An episode's item fields that no option changes: read-only arrays (copied into each
    item's tensors) and immutable values (tuples of frozen objects)."""
    obstacles, obstacle_mask, vertex_mask = _obstacles(layout)
    sp, a = task.start_pose, layout.arena
    arrays = {
        "world_from_camera": world_from_camera.astype(np.float32),
        "start_pose": np.array([sp.x, sp.y, sp.yaw], dtype=np.float32),
        "trajectory": poses[1:].astype(np.float32),
        "arena": np.array([a.x_min, a.y_min, a.x_max, a.y_max], dtype=np.float32),
        "limits": np.array([task.d_max, task.dpsi_max, task.robot_radius], dtype=np.float32),
        "obstacles": obstacles,
        "obstacle_mask": obstacle_mask,
        "vertex_mask": vertex_mask,
    }
    for arr in arrays.values():
        arr.setflags(write=False)
    values = {
        "formula": task.formula,
        "stl_tokens": tuple(
            StlToken(n.op, n.a, n.b, n.region, n.depth, n.arity) for n in task.nodes
        ),
        "regions": tuple(region_from_message(r) for r in layout.regions),
    }
    return arrays, values


def _scaled_intrinsics(
    K: np.ndarray, sizes: Sequence[tuple[int, int]], hw: tuple[int, int]
) -> np.ndarray:
    """Intrinsics of views resized to ``hw``, pixel centres at integer coordinates."""
    out = K.copy()
    for v, (h, w) in enumerate(sizes):
        sx, sy = hw[1] / w, hw[0] / h
        out[v, 0, 0] *= sx
        out[v, 0, 1] *= sx
        out[v, 0, 2] = (K[v, 0, 2] + 0.5) * sx - 0.5
        out[v, 1, 1] *= sy
        out[v, 1, 2] = (K[v, 1, 2] + 0.5) * sy - 0.5
    return out


_CACHE_LOCK = threading.Lock()
#: Episode files whose chunk index and parsed t = 0 messages (task, layout, calibration,
#: trajectory) each process keeps: the first ones it reads, about 10 KiB each (80 MiB for
#: 8192, the largest split of the ``v1`` preset). Epochs visit every file, in a new order each
#: time, so keeping the first files gives a hit rate of HEAD_CACHE_FILES / files, where
#: evicting the least recently used would give almost none.
HEAD_CACHE_FILES = 8192


def _remember(cache: dict[str, Any], key: str, value: Any) -> None:
    """Cache ``value`` unless the cache is full (a key already there is replaced)."""
    with _CACHE_LOCK:
        if key in cache or len(cache) < HEAD_CACHE_FILES:
            cache[key] = value


# (messages, cached pixels, cached stream times, cache key)
_Fetched = tuple[_Raw, np.ndarray | None, np.ndarray | None, str | None]


#: Most threads that read the items of a batch in the main process when ``decode_threads`` is
#: None.
DECODE_THREADS_MAX = 8
# (process id, threads) -> the pool reading batches in that process: a forked child (a
# DataLoader worker asked for threads) makes its own, the parent's threads do not exist there.
_EXECUTORS: dict[tuple[int, int], ThreadPoolExecutor] = {}
_EXECUTORS_LOCK = threading.Lock()


def available_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def _executor(threads: int) -> ThreadPoolExecutor:
    """This process's pool of ``threads`` threads (made on first use)."""
    key = (os.getpid(), threads)
    with _EXECUTORS_LOCK:
        pool = _EXECUTORS.get(key)
        if pool is None:
            pool = _EXECUTORS[key] = ThreadPoolExecutor(threads, thread_name_prefix="loaders")
        return pool


class EpisodeDataset(Dataset):
    """The episodes of one split of a WarehouseSTL corpus, one item per episode.

    ``root`` is the corpus folder (``<root>/manifest.json``, ``<root>/<split>/*.mcap``);
    without a manifest the split folder is globbed (with a warning). ``subsets`` keeps only
    episodes of those STL subsets. ``views`` picks cameras: a list of names (in that order)
    or a count (the first ``n`` cameras of each file). ``image_size=(H, W)`` resizes every
    view with ``cv2.INTER_AREA`` and scales ``K`` to match; with ``reduced_decode`` (the
    default) a JPEG view at least 2, 4 or 8 times larger than ``image_size`` in both
    dimensions is first decoded at that reduced scale by libjpeg (DCT scaling, about twice as
    fast), within about one grey level on average of full decoding + ``INTER_AREA``;
    ``reduced_decode=False`` gives exactly the latter. ``frames="stream"`` adds the
    stream frames as ``stream_images [S, V, 3, H, W]`` and ``stream_t [S]``.
    ``transform`` is applied to each item dict. ``on_error="skip"`` replaces an unreadable
    episode by the next readable one (index order, wrapping; a warning names the file);
    ``"raise"`` raises :class:`schemas.episode.CorruptEpisodeError`. ``cache`` is None,
    ``"memory"`` or a folder for decoded images (see :mod:`loaders.image_cache`).
    ``images=False`` reads and decodes no camera view: items have no ``images`` key (for
    models that use only the map, such as the ``geometry`` encoder); after a file's first read
    an item then costs no chunk read at all.
    ``channels_last`` (the default) lays image tensors out channels-last in memory, as
    ``torch.channels_last`` does: the shape stays ``[..., 3, H, W]`` and
    ``images.permute(0, 2, 3, 1)`` is a free HWC view. JPEGs then decode straight into the
    item's tensor, and convolutions take that layout as it is; ``channels_last=False`` gives
    contiguous ``[..., 3, H, W]`` tensors (the channels split at decode time).
    ``decode_threads`` threads read and decode the episodes of a batch (``__getitems__``)
    side by side; None (the default) means one per CPU (at most :data:`DECODE_THREADS_MAX`)
    in the main process and 1 in a ``DataLoader`` worker, where the workers already run in
    parallel. Items and their order do not depend on it.

    An item is a dict: ``images`` uint8 ``[V, 3, H, W]`` (RGB, t = 0; absent with
    ``images=False``), ``K`` ``[V, 3, 3]``,
    ``world_from_camera`` ``[V, 4, 4]``, ``start_pose`` ``[3]``, ``trajectory`` ``[T, 3]``
    (t = 1..T), ``arena`` ``[4]`` (x_min, y_min, x_max, y_max), ``limits`` ``[3]`` (d_max,
    dpsi_max, robot_radius), ``obstacles`` ``[O, P, 2]`` with ``obstacle_mask [O]`` and
    ``vertex_mask [O, P]`` (float32 / bool tensors), and ``formula``, ``stl_tokens``,
    ``regions``, ``cameras``, ``subset``, ``episode_id``, ``split``, ``layout_id``,
    ``template_id``, ``horizon``, ``dt``. The item of a geometry-only episode (``datagen build
    --no-render``) has no ``images`` (nor ``stream_images``, ``stream_t``): the rest is there,
    the cameras' ``K`` and ``world_from_camera`` included.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str,
        subsets: Sequence[str] | None = None,
        views: Sequence[str] | int | None = None,
        image_size: tuple[int, int] | None = None,
        frames: str = "static",
        transform: Callable[[Item], Item] | None = None,
        on_error: str = "raise",
        cache: str | os.PathLike[str] | None = None,
        reduced_decode: bool = True,
        channels_last: bool = True,
        decode_threads: int | None = None,
        images: bool = True,
    ) -> None:
        split_spec(split)
        if subsets is not None:
            subsets = [subsets] if isinstance(subsets, str) else list(subsets)
            unknown = sorted(set(subsets) - set(SUBSETS))
            if unknown or not subsets:
                raise ValueError(f"unknown subsets {unknown} (expected some of {SUBSETS})")
        if isinstance(views, bool) or (isinstance(views, int) and views < 1):
            raise ValueError(f"views must be a positive count or camera names, got {views!r}")
        if views is not None and not isinstance(views, int):
            views = [views] if isinstance(views, str) else list(views)
            if not views or not all(isinstance(v, str) and v for v in views):
                raise ValueError(f"views must be a positive count or camera names, got {views!r}")
            if len(set(views)) != len(views):
                raise ValueError(f"views names a camera twice: {views}")
        if image_size is not None:
            if len(image_size) != 2 or not all(
                isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s > 0
                for s in image_size
            ):
                raise ValueError(f"image_size must be (height, width) > 0, got {image_size!r}")
            image_size = (int(image_size[0]), int(image_size[1]))
        if frames not in FRAMES:
            raise ValueError(f"frames must be one of {FRAMES}, got {frames!r}")
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error must be one of {ON_ERROR}, got {on_error!r}")
        if transform is not None and not callable(transform):
            raise ValueError("transform must be callable")
        if not isinstance(reduced_decode, bool):
            raise ValueError(f"reduced_decode must be True or False, got {reduced_decode!r}")
        if not isinstance(channels_last, bool):
            raise ValueError(f"channels_last must be True or False, got {channels_last!r}")
        if not isinstance(images, bool):
            raise ValueError(f"images must be True or False, got {images!r}")
        if not images and frames == "stream":
            raise ValueError('frames="stream" needs images=True')
        if decode_threads is not None and (
            isinstance(decode_threads, bool)
            or not isinstance(decode_threads, (int, np.integer))
            or decode_threads < 1
        ):
            raise ValueError(f"decode_threads must be None or >= 1, got {decode_threads!r}")

        self.root = Path(root).expanduser()
        self.split = split
        self.subsets = None if subsets is None else tuple(subsets)
        self.views = views
        self.image_size = image_size
        self.frames = frames
        self.transform = transform
        self.on_error = on_error
        self.reduced_decode = reduced_decode
        self.channels_last = channels_last
        self.images = images
        self.decode_threads = None if decode_threads is None else int(decode_threads)
        self.cache = None if cache is None else ImageCache(cache)
        self.files: list[EpisodeFile] = self._list_files()
        if not self.files:
            which = f" of subsets {list(self.subsets)}" if self.subsets else ""
            raise CorpusError(f"no episodes{which} in split {split!r} of {self.root}")
        self._bad: set[int] = set()
        self._indexes: dict[str, _FileIndex] = {}
        self._heads: dict[str, _Head] = {}

    def __getstate__(self) -> dict[str, Any]:
        # Workers rebuild file indexes lazily; only the file list and options travel.
        state = self.__dict__.copy()
        state["_indexes"] = {}
        state["_heads"] = {}
        return state

    # ------------------------------------------------------------------ listing

    def _list_files(self) -> list[EpisodeFile]:
        if not self.root.is_dir():
            raise FileNotFoundError(f"corpus folder does not exist: {self.root}")
        try:
            manifest = load_manifest(self.root)
        except ManifestError as exc:
            if (self.root / "manifest.json").exists():
                raise
            warnings.warn(
                f"{self.root}: {exc}; listing {self.split}/*.mcap instead",
                stacklevel=3,
            )
            return self._glob_files()
        if self.split not in manifest.splits:
            raise CorpusError(
                f"split {self.split!r} is not in {self.root / 'manifest.json'} "
                f"(has {', '.join(sorted(manifest.splits)) or 'none'})"
            )
        out = []
        for entry in manifest.select([self.split]):
            if not entry.path.endswith(".mcap"):
                continue
            if self.subsets is not None and entry.subset not in self.subsets:
                continue
            out.append(
                EpisodeFile(str(resolve_inside(self.root, entry.path)), entry.sha256, entry.subset)
            )
        return out

    def _glob_files(self) -> list[EpisodeFile]:
        paths = sorted((self.root / self.split).glob("*.mcap"))
        out = []
        for path in paths:
            subset = ""
            if self.subsets is not None:
                try:
                    subset = read_metadata(path)["subset"]
                except CorruptEpisodeError as exc:
                    if self.on_error == "raise":
                        raise
                    warnings.warn(f"skipping unreadable episode {exc}", stacklevel=4)
                    continue
                if subset not in self.subsets:
                    continue
            out.append(EpisodeFile(str(path), "", subset))
        return out

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_source(
        cls,
        source: str,
        split: str = "train",
        root: str | os.PathLike[str] | None = None,
        *,
        workers: int = 4,
        progress: bool = True,
        **kwargs: Any,
    ) -> EpisodeDataset:
        """Download ``split`` from ``source`` into ``root`` (verified, resumable), then open it.

        ``source`` is anything :func:`loaders.download.download` accepts (URL, folder,
        ``hf://datasets/ORG/NAME``); files already present and intact are not fetched again.
        ``root`` defaults to a folder named after the source. ``kwargs`` go to the dataset.
        """
        split_spec(split)
        target = Path(root) if root is not None else Path(default_target(source))
        download(source, to=target, splits=[split], workers=workers, progress=progress)
        return cls(target, split, **kwargs)

    # ------------------------------------------------------------------ access

    def __len__(self) -> int:
        return len(self.files)

    @property
    def skipped(self) -> list[int]:
        """Indices of the episodes this process found unreadable and skipped (``on_error``
        ``"skip"``; each ``DataLoader`` worker keeps its own)."""
        return sorted(self._bad)

    def drop_unreadable(self) -> list[tuple[str, str]]:
        """Check every file's summary and ``episode`` metadata (the footer, the summary
        section and its CRC: a truncated, empty or foreign file fails) and leave out those
        that fail; ``(path, reason)`` of each one left out. Damage inside a chunk is found
        when the chunk is read."""
        kept: list[EpisodeFile] = []
        dropped: list[tuple[str, str]] = []
        for f in self.files:
            try:
                read_metadata(f.path)
            except CorruptEpisodeError as exc:
                dropped.append((f.path, exc.reason))
                continue
            except OSError as exc:
                dropped.append((f.path, f"cannot read: {exc}"))
                continue
            kept.append(f)
        if dropped:
            self.files = kept
            self._bad = set()
        return dropped

    def __getitem__(self, index: int) -> Item:
        item = self._load_readable(index)
        return self.transform(item) if self.transform is not None else item

    def _load_readable(self, index: int) -> Item:
        """:meth:`load` of the first readable episode from ``index`` on (see ``on_error``)."""
        for i in self._candidates(index):
            try:
                return self.load(i)
            except CorruptEpisodeError as exc:
                if self.on_error == "raise":
                    raise
                self._skip(i, exc)
        raise CorruptEpisodeError(
            self.root / self.split, f"no readable episode among {len(self.files)}"
        )

    def _candidates(self, index: int) -> Iterator[int]:
        n = len(self.files)
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"dataset index must be an int, got {type(index).__name__}")
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for {n} episodes")
        start = int(index) % n
        for k in range(n):
            i = (start + k) % n
            if i not in self._bad:
                yield i

    def __getitems__(self, indices: Sequence[int]) -> list[Item]:
        """The items of a batch (what ``DataLoader`` asks for), in order, each as
        ``self[i]`` gives it.

        With :meth:`threads` > 1, this thread reads the episodes and builds their items while
        a pool of that many threads decodes their t = 0 views.
        """
        threads = self.threads()
        if threads == 1 or len(indices) < 2:
            return [self[i] for i in indices]
        # libjpeg-turbo and OpenCV release the GIL, so views decode in parallel while this
        # thread reads on: with 0 workers on 2 shared CPUs (benchmarks/bench_loader.py at
        # 96x144) 1.05-1.45x the samples/s of one thread. Only decoding goes to the pool:
        # reading stays in one thread, which took 13 % less CPU per sample than threads
        # reading whole items side by side and contending for the GIL.
        pool = _executor(threads)
        started = [self._start_readable(index, pool) for index in indices]
        items = []
        for i, parts, item, decoding in started:
            try:
                item = self._complete(i, parts, item, decoding)
            except CorruptEpisodeError as exc:
                if self.on_error == "raise":
                    raise
                self._skip(i, exc)
                item = self._load_readable(i)
            items.append(self.transform(item) if self.transform is not None else item)
        return items

    def _start_readable(
        self, index: int, pool: ThreadPoolExecutor
    ) -> tuple[int, _Fetched, Item, list[Future[None]]]:
        """Read the first readable episode from ``index`` on and start decoding its views."""
        for i in self._candidates(index):
            try:
                parts = self._fetch(i)
                item, decoding = self._start(i, parts, pool)
            except CorruptEpisodeError as exc:
                if self.on_error == "raise":
                    raise
                self._skip(i, exc)
                continue
            return i, parts, item, decoding
        raise CorruptEpisodeError(
            self.root / self.split, f"no readable episode among {len(self.files)}"
        )

    def threads(self) -> int:
        """Threads that read a batch here: ``decode_threads``, or its default for this
        process (see the class docstring)."""
        if self.decode_threads is not None:
            return self.decode_threads
        if get_worker_info() is not None:
            return 1
        return min(DECODE_THREADS_MAX, available_cpus())

    def _skip(self, index: int, exc: CorruptEpisodeError) -> None:
        self._bad.add(index)
        why = f"skipping episode {index} ({exc}); using the next readable one"
        warnings.warn(why, stacklevel=4)

    def load(self, index: int) -> Item:
        """Item ``index`` without skipping or transform; ``CorruptEpisodeError`` if unreadable."""
        parts = self._fetch(index)
        item, decoding = self._start(index, parts, None)
        return self._complete(index, parts, item, decoding)

    def _fetch(self, index: int) -> _Fetched:
        """The file's messages (and cached pixels, when the cache has them)."""
        f = self.files[index]
        key = None
        cached: np.ndarray | None = None
        cached_t: np.ndarray | None = None
        if not self.images:
            return self._read(f.path, images=False), None, None, None
        if self.cache is not None:
            try:
                identity = self.cache.file_identity(f.path)
            except OSError as exc:
                raise CorruptEpisodeError(f.path, f"cannot read: {exc}") from exc
            key = cache_key(identity, self._pixel_options())
            cached = self.cache.get(key)
            if cached is not None and self.frames == "stream":
                cached_t = self.cache.get(key + "-t")
                if cached_t is None:
                    cached = None
        raw = self._read(f.path, images=cached is None)
        if cached is not None and not self._cached_fits(raw, cached, cached_t):
            # A damaged or foreign entry: decode afresh (and store the result over it).
            cached = cached_t = None
            raw = self._read(f.path, images=True)
        return raw, cached, cached_t, key

    def _cached_fits(self, raw: _Raw, cached: np.ndarray, cached_t: np.ndarray | None) -> bool:
        """Whether cached arrays have the shapes and types this item's images would have."""
        try:
            H, W = self._out_size(raw.sizes)
        except ValueError:
            return False
        V = len(raw.cameras)
        view = (V, H, W, 3) if self.channels_last else (V, 3, H, W)
        if cached.dtype != np.uint8:
            return False
        if self.frames != "stream":
            return cached.shape == view
        return (
            cached_t is not None
            and cached.ndim == 5
            and cached.shape[1:] == view
            and cached_t.dtype == np.int64
            and cached_t.shape == (cached.shape[0] - 1,)
        )

    def _start(
        self, index: int, parts: _Fetched, pool: ThreadPoolExecutor | None
    ) -> tuple[Item, list[Future[None]]]:
        """The item of a fetched episode, its t = 0 views decoding in ``pool`` (None: here,
        now); :meth:`_complete` finishes it."""
        raw, cached, cached_t, _ = parts
        decoding: list[Future[None]] = []
        try:
            item = self._item(raw, cached, cached_t, pool, decoding)
        except (ValueError, KeyError) as exc:
            raise CorruptEpisodeError(self.files[index].path, str(exc)) from exc
        return item, decoding

    def _complete(
        self, index: int, parts: _Fetched, item: Item, decoding: list[Future[None]]
    ) -> Item:
        """The item once its views are decoded (and cached)."""
        _, cached, _, key = parts
        for job in decoding:
            try:
                job.result()
            except ValueError as exc:
                raise CorruptEpisodeError(self.files[index].path, str(exc)) from exc
        if key is not None and cached is None and "images" in item:
            assert self.cache is not None
            images = self._in_memory_order(item["images"]).numpy()
            if self.frames == "stream":
                stream = self._in_memory_order(item["stream_images"]).numpy()
                self.cache.put(key, np.concatenate([images[None], stream]))
                self.cache.put(key + "-t", item["stream_t"].numpy())
            else:
                self.cache.put(key, images.copy())
        return item

    def _image_tensor(self, array: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Images as laid out in memory (``[..., H, W, 3]`` when channels-last) as the
        ``[..., 3, H, W]`` tensor of an item, without copying."""
        t = torch.from_numpy(array) if isinstance(array, np.ndarray) else array
        if not self.channels_last:
            return t
        n = t.ndim
        return t.permute(*range(n - 3), n - 1, n - 3, n - 2)

    def _in_memory_order(self, images: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`_image_tensor` (a view; contiguous for dataset tensors)."""
        if not self.channels_last:
            return images
        n = images.ndim
        return images.permute(*range(n - 3), n - 2, n - 1, n - 3)

    def poses(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``(start_pose [3], trajectory [T, 3])`` in float64 without reading any image."""
        f = self.files[index]
        raw = self._read(f.path, images=False)
        sp = raw.head.task.start_pose
        return np.array([sp.x, sp.y, sp.yaw]), raw.head.poses[1:].copy()

    def _pixel_options(self) -> dict[str, Any]:
        return {
            "version": _PIXEL_VERSION,
            "views": self.views,
            "image_size": self.image_size,
            "frames": self.frames,
            "reduced_decode": self.reduced_decode,
            "channels_last": self.channels_last,
        }

    # ------------------------------------------------------------------ reading

    def _read(self, path: str, *, images: bool) -> _Raw:
        try:
            # Unbuffered: reads here are whole chunks, and a raw file opens faster.
            with open(path, "rb", buffering=0) as fh:
                return self._read_open(fh, path, images=images)
        except CorruptEpisodeError:
            raise
        except _READ_ERRORS as exc:
            raise CorruptEpisodeError(path, str(exc) or type(exc).__name__) from exc

    def _select_cameras(self, names: list[str]) -> list[str]:
        if self.views is None:
            return names
        if isinstance(self.views, int):
            if self.views > len(names):
                raise ValueError(f"asked for {self.views} views, the episode has {len(names)}")
            return names[: self.views]
        missing = [v for v in self.views if v not in names]
        if missing:
            raise ValueError(f"no camera {missing} in the episode (cameras: {names})")
        return list(self.views)

    def _file_index(self, fh: Any, path: str) -> _FileIndex:
        """The summary of one file, parsed once per process and file version."""
        st = os.fstat(fh.fileno())
        ident = (st.st_size, st.st_mtime_ns, st.st_ino)
        hit = self._indexes.get(path)
        if hit is not None and hit.ident == ident:
            return hit
        index = _FileIndex(ident, read_summary(fh))  # metadata keys and format version checked
        _remember(self._indexes, path, index)
        return index

    def _head(self, fh: Any, path: str, index: _FileIndex) -> tuple[_Head, dict[str, ImageBytes]]:
        """The file's parsed t = 0 messages (cached per process and file version), and the
        t = 0 images of all cameras when they had to be read for it (empty on a cache hit)."""
        head = self._heads.get(path)
        if head is not None and head.ident == index.ident:
            return head, {}
        episode_head, static = read_head(fh, index.summary)
        check_place(index.summary.metadata, path, self.split)
        head = self._dataset_head(index.ident, episode_head)
        _remember(self._heads, path, head)
        return head, static

    def _dataset_head(self, ident: tuple[int, int, int], eh: EpisodeHead) -> _Head:
        """What items of this dataset take from a file's head: the selected cameras' arrays
        (``K`` at the items' size) and the fields no option changes."""
        cameras = self._select_cameras(list(eh.cameras))
        rows = [eh.cameras.index(name) for name in cameras]
        K = eh.K[rows]
        pose = eh.world_from_camera[rows]
        sizes = [eh.sizes[r] for r in rows]
        traj = eh.trajectory
        q = np.array(
            [(p.position.x, p.position.y, p.orientation.z, p.orientation.w) for p in traj.poses]
        )
        poses = np.stack([q[:, 0], q[:, 1], _yaw(q[:, 2], q[:, 3])], axis=-1)
        poses.setflags(write=False)  # shared by every item of this file
        arrays, values = _item_fields(eh.task, eh.layout, pose, poses)
        if self.image_size is not None:  # the intrinsics of the resized views, once per file
            K_item = _scaled_intrinsics(K, sizes, self.image_size).astype(np.float32)
        else:
            K_item = K.astype(np.float32)
        K_item.setflags(write=False)
        return _Head(
            ident=ident,
            task=eh.task,
            cameras=tuple(cameras),
            sizes=tuple(sizes),
            poses=poses,
            arrays={"K": K_item, **arrays},
            values=values,
            images=eh.images,
        )

    def _read_open(self, fh: Any, path: str, *, images: bool) -> _Raw:
        index = self._file_index(fh, path)
        meta = index.summary.metadata
        head, static = self._head(fh, path, index)
        cameras = head.cameras
        static_sel: dict[str, ImageBytes] = {}
        stream: dict[int, dict[str, ImageBytes]] = {}
        if images and head.images:  # a geometry-only episode has no image to read
            if not static:  # the head came from the cache: read (and check) the image chunk
                static = read_images(fh, {n: head.images[n] for n in cameras})
            static_sel = {name: static[name] for name in cameras}
            if self.frames == "stream":
                for t, name, image in stream_images(fh, index.summary, cameras):
                    stream.setdefault(t, {})[name] = image
        return _Raw(meta=meta, head=head, static=static_sel, stream=stream)

    # ------------------------------------------------------------------ decoding

    def _out_size(self, sizes: Sequence[tuple[int, int]]) -> tuple[int, int]:
        if self.image_size is not None:
            return self.image_size
        if len(set(sizes)) != 1:
            raise ValueError(f"views have different sizes {sorted(set(sizes))}; set image_size")
        return sizes[0]

    def _decode_views(
        self,
        images: Sequence[ImageBytes],
        sizes: Sequence[tuple[int, int]],
        pool: ThreadPoolExecutor | None = None,
        decoding: list[Future[None]] | None = None,
    ) -> np.ndarray:
        """Decode (and resize) views into one RGB uint8 array, ``[V, H, W, 3]`` when
        channels-last, else ``[V, 3, H, W]``. With ``pool``, each view decodes there (its
        future added to ``decoding``): the array is filled once they are done."""
        H, W = self._out_size(sizes)
        shape = (len(images), H, W, 3) if self.channels_last else (len(images), 3, H, W)
        out = np.empty(shape, dtype=np.uint8)
        views = []
        for v, img in enumerate(images):
            h, w = sizes[v]
            stored = img.jpeg_hw if img.jpeg_hw is not None else jpeg_size(img.data)
            if stored is not None and stored != (h, w):
                raise ValueError(
                    f"image of view {v} is {stored[1]}x{stored[0]}, calibration says {w}x{h}"
                )
            factor = 1
            if stored is not None and self.reduced_decode and (h, w) != (H, W):
                factor = reduction_factor(stored, (H, W))
            views.append((img, v, stored, factor, (h, w), out[v]))
        if pool is None:
            self._decode_all(views)
        else:  # one job per item: fewer hand-overs between threads than one per view
            assert decoding is not None
            decoding.append(pool.submit(self._decode_all, views))
        return out

    def _decode_all(self, views: list[tuple[Any, ...]]) -> None:
        for args in views:
            self._decode_view(*args)

    def _decode_view(
        self,
        img: ImageBytes,
        v: int,
        stored: tuple[int, int] | None,
        factor: int,
        size: tuple[int, int],
        out: np.ndarray,
    ) -> None:
        """Decode view ``v`` (stored at ``size``, decoded at ``1/factor`` scale) into ``out``,
        resized to it: ``[H, W, 3]`` when channels-last, else ``[3, H, W]``."""
        h, w = size
        H, W = out.shape[:2] if self.channels_last else out.shape[1:]
        decoded = (-(-h // factor), -(-w // factor))
        direct = self.channels_last and decoded == (H, W)
        try:
            pixels = decode_rgb(img.data, factor, out=out if direct else None, stored=stored)
        except ValueError as exc:
            raise ValueError(f"image of view {v} ({img.format}) does not decode: {exc}") from exc
        if pixels.shape[:2] != decoded:
            raise ValueError(
                f"image of view {v} is {pixels.shape[1] * factor}x"
                f"{pixels.shape[0] * factor}, calibration says {w}x{h}"
            )
        if direct:
            return
        if self.channels_last:
            cv2.resize(pixels, (W, H), dst=out, interpolation=cv2.INTER_AREA)
            return
        if pixels.shape[:2] != (H, W):
            pixels = cv2.resize(pixels, (W, H), interpolation=cv2.INTER_AREA)
        # The channel split is the HWC -> CHW transposition, written straight into ``out``.
        cv2.split(pixels, [out[0], out[1], out[2]])

    def _item(
        self,
        raw: _Raw,
        cached: np.ndarray | None,
        cached_t: np.ndarray | None,
        pool: ThreadPoolExecutor | None = None,
        decoding: list[Future[None]] | None = None,
    ) -> Item:
        meta = raw.meta
        stream_images: np.ndarray | None = None
        stream_t: np.ndarray | None = None
        images: np.ndarray | None = None  # stays None with images=False
        if not raw.head.images:
            pass  # a geometry-only episode: the item has no image keys
        elif cached is not None:
            if self.frames == "stream":
                images, stream_images, stream_t = cached[0], cached[1:], cached_t
            else:
                images = cached
        elif self.images:
            static = [raw.static[n] for n in raw.cameras]
            images = self._decode_views(static, raw.sizes, pool, decoding)
            if self.frames == "stream":
                times = sorted(raw.stream)
                stream_t = np.array(times, dtype=np.int64)
                frames = []
                for t in times:
                    missing = [n for n in raw.cameras if n not in raw.stream[t]]
                    if missing:
                        raise ValueError(f"stream frame t={t} lacks cameras {missing}")
                    frames.append(
                        self._decode_views([raw.stream[t][n] for n in raw.cameras], raw.sizes)
                    )
                H, W = self._out_size(raw.sizes)
                empty = (0, len(raw.cameras), *((H, W, 3) if self.channels_last else (3, H, W)))
                stream_images = np.stack(frames) if frames else np.zeros(empty, dtype=np.uint8)
        item: Item = {} if images is None else {"images": self._image_tensor(images)}
        for key, arr in raw.head.arrays.items():
            item[key] = torch.from_numpy(arr.copy())
        values = raw.head.values
        item.update(
            formula=values["formula"],
            stl_tokens=list(values["stl_tokens"]),
            regions=list(values["regions"]),
        )
        item.update(
            cameras=list(raw.cameras),
            subset=meta["subset"],
            episode_id=meta["episode_id"],
            split=meta["split"],
            layout_id=meta["layout_id"],
            template_id=meta["template_id"],
            horizon=int(meta["horizon"]),
            dt=float(meta["dt"]),
        )
        if self.frames == "stream" and images is not None:
            assert stream_images is not None and stream_t is not None
            item["stream_images"] = self._image_tensor(stream_images)
            item["stream_t"] = torch.from_numpy(stream_t)
        return item

    def __repr__(self) -> str:
        return (
            f"EpisodeDataset({str(self.root)!r}, split={self.split!r}, episodes={len(self)}, "
            f"views={self.views!r}, image_size={self.image_size!r}, frames={self.frames!r}"
            f"{'' if self.images else ', images=False'})"
        )


def make_loader(
    dataset: Dataset,
    batch_size: int = 8,
    *,
    shuffle: bool = False,
    num_workers: int = 0,
    seed: int = 0,
    persistent_workers: bool | None = None,
    drop_last: bool = False,
    **kwargs: Any,
) -> DataLoader:
    """A ``DataLoader`` batching with :func:`loaders.collate.collate_episodes`.

    Shuffling draws from a ``torch.Generator`` seeded with ``seed``, so the batch order is
    reproducible. Workers persist across epochs by default when ``num_workers > 0``.
    ``kwargs`` go to the ``DataLoader`` (a ``collate_fn`` of the caller's replaces
    ``collate_episodes``).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {num_workers}")
    if shuffle and kwargs.get("sampler") is not None:
        raise ValueError("give either a sampler or shuffle=True, not both")
    generator = torch.Generator()
    generator.manual_seed(int(seed))
    if persistent_workers is None:
        persistent_workers = num_workers > 0
    collate_fn = kwargs.pop("collate_fn", None) or collate_episodes
    if "batch_sampler" not in kwargs:
        kwargs.update(batch_size=batch_size, shuffle=shuffle, drop_last=drop_last)
    return DataLoader(
        dataset,
        num_workers=num_workers,
        collate_fn=collate_fn,
        generator=generator,
        persistent_workers=persistent_workers,
        **kwargs,
    )
