"""The corpus builder: layouts, renders, tasks and experts into MCAP episodes.

Episodes come in *blocks* of ``E = --episodes-per-layout`` consecutive indices on one layout:
block ``b`` holds the episodes ``[b·E, (b+1)·E)`` of a split. A split with layouts of its own
(``ood0``–``ood3``) draws a new layout per block; ``train``, ``val`` and ``test`` cycle their
blocks through the ``N = --train-layouts`` training layouts (block ``b`` is on training layout
``b mod N``), so every ``val``/``test`` layout is a ``train`` layout and each training layout
holds about ``n_train / N`` train episodes. A *layout group*, the episodes of one split on one
layout, is the unit of work handed to the executor (local processes or Ray) and shares one
static render and one roadmap. Every episode is written atomically, so an interrupted build
loses at most the episodes in flight, and a re-run resumes by skipping the episodes already on
disk. The bytes of an episode depend only on (build seed, split, index) and the content config,
never on the executor or the worker count; adding episodes to a split never changes the ones
already built.
"""

from __future__ import annotations

import contextlib
import enum
import hashlib
import json
import os
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datagen.episodes import GroupJob, GroupResult, episode_id, episode_path, run_group
from schemas import __version__ as GENERATOR_VERSION
from schemas.errors import ConfigError, WarehouseSTLError
from schemas.manifest import FileEntry, Manifest, ModelEntry, save_manifest, sha256_file
from schemas.splits import SPLIT_NAMES, split_spec

#: Episode counts per split of the published presets (all five subsets balanced).
PRESETS: dict[str, dict[str, int]] = {
    "v1": {
        "train": 8000,
        "val": 1000,
        "test": 1000,
        "ood0": 800,
        "ood1": 800,
        "ood2": 800,
        "ood3": 800,
    },
    "mini": {
        "train": 50,
        "val": 10,
        "test": 10,
        "ood0": 10,
        "ood1": 10,
        "ood2": 10,
        "ood3": 10,
    },
    # Sized for training and evaluating the tiny models on a CPU (scripts/reproduce.py).
    "cpu": {
        "train": 2000,
        "val": 100,
        "test": 100,
        "ood0": 50,
        "ood1": 50,
        "ood2": 50,
        "ood3": 50,
    },
}
#: Distinct training layouts of each preset (``--train-layouts``). With 8 episodes per layout
#: block: ``v1`` puts 80 train episodes (16 per subset) on each of 100 layouts, and its 125
#: val/test blocks visit every one; ``cpu`` puts 100 on each of 20, so that the small models
#: see every layout many times; ``mini`` spreads its 7 train blocks over 3 layouts.
PRESET_TRAIN_LAYOUTS: dict[str, int] = {"v1": 100, "mini": 3, "cpu": 20}


class BuildError(WarehouseSTLError, RuntimeError):
    """A build cannot start or cannot finish."""


class Executor(enum.Enum):
    """Where layout groups run."""

    LOCAL = "local"  # a pool of local worker processes
    RAY = "ray"  # tasks on a Ray cluster (a local instance by default)


@dataclass(frozen=True)
class BuildConfig:
    """Everything a build needs; the content fields decide the bytes of every episode."""

    out: Path = Path("corpus")  # corpus root folder
    splits: tuple[str, ...] = SPLIT_NAMES  # splits to build
    preset: str = "v1"  # episode counts per split (see PRESETS)
    episodes: int | None = None  # override: this many episodes in each requested split
    seed: int = 0  # build seed; every layout and episode seed derives from it
    views: int = 4  # ceiling cameras per layout
    height: int = 480  # image height in pixels
    width: int = 720  # image width in pixels
    frame_stride: int = 10  # the stream with the robot is logged every this many steps
    episodes_per_layout: int = 8  # consecutive episodes on one layout (a block)
    train_layouts: int | None = None  # distinct training layouts; None: the preset's value
    image_format: str = "jpeg"  # "jpeg" or "png" for the compressed images
    jpeg_quality: int = 90  # JPEG quality 1..100
    max_attempts: int = 25  # task draws per episode before the build gives up on it
    render: bool = True  # False: geometry-only episodes, cameras calibrated but no images
    workers: int = 1  # worker processes (local) or concurrent tasks (Ray)
    executor: Executor = Executor.LOCAL  # local processes or Ray
    address: str | None = None  # Ray cluster address; None starts a local instance
    progress: bool = True  # show a progress bar

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ConfigError(f"unknown preset {self.preset!r} (expected {', '.join(PRESETS)})")
        for split in self.splits:
            split_spec(split)
        if not self.splits:
            raise ConfigError("no split to build")
        if self.episodes is not None and self.episodes < 1:
            raise ConfigError("--episodes must be at least 1")
        if self.seed < 0:
            raise ConfigError("--seed must be non-negative")
        if not 1 <= self.views <= 16:
            raise ConfigError("--views must be in 1..16")
        if not (32 <= self.height <= 4096 and 32 <= self.width <= 4096):
            raise ConfigError("image size must be within 32..4096 pixels")
        if self.frame_stride < 1:
            raise ConfigError("--frame-stride must be at least 1")
        if self.episodes_per_layout < 1:
            raise ConfigError("episodes per layout must be at least 1")
        if self.train_layouts is not None:
            self._check_train_layouts(self.train_layouts)
        if self.image_format not in ("jpeg", "png"):
            raise ConfigError("image format must be 'jpeg' or 'png'")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError("JPEG quality must be in 1..100")
        if self.workers < 1:
            raise ConfigError("--workers must be at least 1")
        if self.max_attempts < 1:
            raise ConfigError("max attempts must be at least 1")

    def _check_train_layouts(self, n: int) -> None:
        if n < 1:
            raise ConfigError(f"--train-layouts must be at least 1, got {n}")
        blocks = self.train_blocks
        if n > blocks:
            n_train, per = self.count("train"), self.episodes_per_layout
            raise ConfigError(
                f"--train-layouts {n} is more than {n_train} train episode(s) fill at "
                f"{per} per layout (at most {blocks}); lower it, or --episodes-per-layout"
            )

    def count(self, split: str) -> int:
        """Episodes to build in ``split``."""
        return self.episodes if self.episodes is not None else PRESETS[self.preset][split]

    @property
    def train_blocks(self) -> int:
        """Blocks of ``episodes_per_layout`` train episodes (the last one may be short)."""
        return -(-self.count("train") // self.episodes_per_layout)

    @property
    def layouts_in_train(self) -> int:
        """Distinct training layouts: ``train_layouts``, else the preset's value.

        The preset's value is lowered to :attr:`train_blocks` when the train split is too small
        to hold it (a small ``--episodes``), so that every training layout holds train
        episodes; an explicit ``train_layouts`` that does not fit is refused instead. The value
        is part of the content config: to add train episodes to a corpus whose value was
        lowered, pass the same ``train_layouts`` explicitly.
        """
        if self.train_layouts is not None:
            return self.train_layouts
        return min(PRESET_TRAIN_LAYOUTS[self.preset], self.train_blocks)

    def layout_group(self, split: str, index: int) -> int:
        """The layout group of episode ``index`` of ``split``.

        For splits on the training layouts, the index of the training layout (``block mod
        N``); for splits with layouts of their own, the block itself (a new layout per block).
        """
        if index < 0:
            raise ValueError(f"episode index must be non-negative, got {index}")
        block = index // self.episodes_per_layout
        if split_spec(split).layouts == "train":
            return block % self.layouts_in_train
        return block

    def content(self) -> dict[str, Any]:
        """The fields that decide episode bytes (hashed into ``config_hash``)."""
        return {
            "seed": self.seed,
            "views": self.views,
            "height": self.height,
            "width": self.width,
            "frame_stride": self.frame_stride,
            "episodes_per_layout": self.episodes_per_layout,
            "train_layouts": self.layouts_in_train,
            "image_format": self.image_format,
            "jpeg_quality": self.jpeg_quality,
            "max_attempts": self.max_attempts,
            "render": self.render,
        }

    @property
    def config_hash(self) -> str:
        text = json.dumps(
            {"generator_version": GENERATOR_VERSION, **self.content()}, sort_keys=True
        )
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class BuildReport:
    """The outcome of :func:`build`."""

    built: int = 0  # episodes written by this run
    skipped: int = 0  # episodes already complete on disk
    failed: list[str] = field(default_factory=list)  # episode ids given up on, with reasons
    rejections: Counter[str] = field(default_factory=Counter)
    stage_seconds: Counter[str] = field(default_factory=Counter)
    seconds: float = 0.0
    manifest: Path | None = None

    @property
    def episodes_per_second(self) -> float:
        return self.built / self.seconds if self.seconds > 0 else 0.0


@contextlib.contextmanager
def build_lock(root: Path) -> Iterator[None]:
    """Hold the corpus folder's lock (:func:`schemas.locks.folder_lock`) for a build;
    refuse, with the holder's PID, while another command writes into it."""
    from schemas.locks import FolderInUseError, folder_lock

    try:
        with folder_lock(root, "datagen build"):
            yield
    except FolderInUseError as exc:
        raise BuildError(str(exc)) from None


def _remove_stale_temp_files(root: Path, splits: Sequence[str]) -> int:
    from schemas.manifest import MANIFEST_NAME

    removed = 0
    stale = [root.glob(f".{MANIFEST_NAME}.*.tmp")]
    stale += [(root / split).glob(".*.tmp") for split in splits if (root / split).is_dir()]
    for pattern in stale:
        for tmp in list(pattern):
            tmp.unlink(missing_ok=True)
            removed += 1
    return removed


def _is_complete(path: Path, config_hash: str) -> bool:
    """Whether a complete episode built with ``config_hash`` is on disk at ``path``."""
    from schemas.episode import CorruptEpisodeError, read_metadata

    if not path.is_file():
        return False
    try:
        return read_metadata(path).get("config_hash") == config_hash
    except (CorruptEpisodeError, OSError, ValueError):
        return False


def plan_jobs(config: BuildConfig) -> tuple[list[GroupJob], int, int]:
    """Jobs for the episodes still missing, the number already complete, and the total count."""
    jobs: list[GroupJob] = []
    complete = 0
    total = 0
    for split in config.splits:
        n = config.count(split)
        total += n
        missing: dict[int, list[int]] = {}
        for index in range(n):
            if _is_complete(episode_path(config.out, split, index), config.config_hash):
                complete += 1
            else:
                missing.setdefault(config.layout_group(split, index), []).append(index)
        for group, indices in sorted(missing.items()):
            jobs.append(
                GroupJob(
                    split,
                    group,
                    tuple(indices),
                    config.content(),
                    config.config_hash,
                    str(config.out),
                )
            )
    return jobs, complete, total


def _die_with_parent(parent_alive: Any) -> None:
    """Pool worker initializer: end this worker as soon as the builder is gone, so that no
    worker writes on after a ``kill -9`` of the builder has released the corpus lock.

    ``parent_alive`` is the read end of a pipe whose write end only the builder holds: a
    thread waits on it and ends the process at its end of file. On Linux the kernel also
    sends SIGKILL when the worker's parent (the fork server, which exits with the builder)
    dies, which stops a worker even inside C code that holds the GIL.
    """
    import ctypes
    import signal
    import sys
    import threading

    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    def watch() -> None:
        with contextlib.suppress(EOFError, OSError):
            parent_alive.recv()
        os._exit(1)  # a temporary file may stay behind: the next build removes it

    threading.Thread(target=watch, name="datagen-parent-watch", daemon=True).start()


@contextlib.contextmanager
def worker_pool(workers: int) -> Iterator[Any]:
    """A pool of ``workers`` build processes (forkserver) that stop when this process dies."""
    import multiprocessing as mp

    # forkserver: pybullet and OMPL keep process-global state that must not be forked mid-use.
    ctx = mp.get_context("forkserver")
    alive_r, alive_w = ctx.Pipe(duplex=False)
    try:
        with ctx.Pool(
            processes=workers,
            maxtasksperchild=64,
            initializer=_die_with_parent,
            initargs=(alive_r,),
        ) as pool:
            yield pool
    finally:
        alive_w.close()
        alive_r.close()


def _run_local(jobs: Sequence[GroupJob], workers: int) -> Iterator[GroupResult]:
    if workers == 1:
        for job in jobs:
            yield run_group(job)
        return
    with worker_pool(workers) as pool:
        yield from pool.imap_unordered(run_group, jobs)


def _run_ray(jobs: Sequence[GroupJob], workers: int, address: str | None) -> Iterator[GroupResult]:
    try:
        import ray
    except ImportError:
        raise BuildError("--executor ray needs Ray: pip install 'warehouse-stl[ray]'") from None
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            kwargs["address"] = address
        else:
            kwargs["num_cpus"] = workers
        ray.init(**kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(run_group)
        pending = [remote.remote(job) for job in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
    finally:
        if started:
            ray.shutdown()


def write_manifest(config: BuildConfig, hashes: dict[tuple[str, int], str]) -> Path:
    """Write ``manifest.json`` listing every episode of every split folder in the corpus and
    the viewer files in its root (:mod:`datagen.viewers`, files of no split).

    ``hashes`` holds the digests already known from this run; other files are hashed here.
    """
    from datagen.viewers import VIEWER_FILES
    from schemas.episode import read_metadata
    from schemas.episode_names import EpisodeNameError, parse_episode_name

    entries: list[FileEntry] = []
    for split in SPLIT_NAMES:
        folder = config.out / split
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob(f"{split}_*.mcap")):
            try:
                _, index = parse_episode_name(path.name, split)
            except EpisodeNameError:
                continue  # a copy or an odd name: no episode; verify reports it as unlisted
            meta = read_metadata(path)
            if meta.get("config_hash") != config.config_hash:
                raise BuildError(f"{path} was built with another config; use a fresh --out")
            digest = hashes.get((split, index)) or sha256_file(path)
            entries.append(
                FileEntry(
                    path=f"{split}/{path.name}",
                    bytes=path.stat().st_size,
                    sha256=digest,
                    split=split,
                    subset=meta.get("subset", ""),
                )
            )
    for name in VIEWER_FILES:
        path = config.out / name
        if path.is_file():
            entries.append(
                FileEntry(path=name, bytes=path.stat().st_size, sha256=sha256_file(path))
            )
    kept, models = _exported_entries(config.out, {e.path for e in entries})
    manifest = Manifest(
        generator_version=GENERATOR_VERSION,
        config={**config.content(), "config_hash": config.config_hash},
        files=entries + kept,
        models=models,
    )
    return save_manifest(config.out, manifest)


def _exported_entries(root: Path, taken: set[str]) -> tuple[list[FileEntry], dict[str, ModelEntry]]:
    """Entries of the existing manifest that are neither episodes nor viewer files (a Parquet
    export and its Croissant description, :mod:`datagen.export`; the reference models of
    :mod:`datagen.checkpoints`) whose files are still there at their listed size, and the
    models whose checkpoint is one of them. They are kept as they are: ``datagen verify``
    tells whether they still match the episodes."""
    from datagen.viewers import VIEWER_FILES
    from schemas.manifest import MANIFEST_NAME, ManifestError, entry_problem, load_manifest

    if not (root / MANIFEST_NAME).is_file():
        return [], {}
    try:
        old = load_manifest(root)
    except ManifestError:
        return [], {}
    kept = [
        e
        for e in old.files
        if e.path not in taken
        and not e.path.endswith(".mcap")
        and e.path not in VIEWER_FILES
        and not entry_problem(root, e)[1]
    ]
    return kept, old.with_files(kept).models


def check_compatible(config: BuildConfig) -> None:
    """Refuse to add to a corpus folder that was built with another content config."""
    from schemas.manifest import MANIFEST_NAME, ManifestError, load_manifest

    if not (config.out / MANIFEST_NAME).exists():
        _check_episodes_compatible(config)
        return
    try:
        existing = load_manifest(config.out).config.get("config_hash")
    except ManifestError as exc:
        raise BuildError(f"{config.out}: {exc}") from None
    if existing and existing != config.config_hash:
        raise BuildError(
            f"{config.out} holds a corpus built with another config (config_hash {existing}, "
            f"this build {config.config_hash}); choose another --out"
        )


def _check_episodes_compatible(config: BuildConfig) -> None:
    """Without a manifest (an interrupted build), the episodes on disk decide the config."""
    from schemas.episode import CorruptEpisodeError, read_metadata

    for split in SPLIT_NAMES:
        folder = config.out / split
        for path in sorted(folder.glob(f"{split}_*.mcap")) if folder.is_dir() else []:
            try:
                existing = read_metadata(path).get("config_hash")
            except (CorruptEpisodeError, OSError):
                continue
            if existing != config.config_hash:
                raise BuildError(
                    f"{path} was built with another config (config_hash {existing}, this "
                    f"build {config.config_hash}); choose another --out"
                )
            break


ProgressHook = Callable[[GroupResult], None]


def build(config: BuildConfig, on_group: ProgressHook | None = None) -> BuildReport:
    """Build (or resume) the requested splits of a corpus, then write its viewer files and
    its manifest."""
    from datagen.viewers import write_viewer_files

    report = BuildReport()
    start = time.perf_counter()
    with build_lock(config.out):
        check_compatible(config)
        _remove_stale_temp_files(config.out, config.splits)
        jobs, report.skipped, total = plan_jobs(config)
        hashes: dict[tuple[str, int], str] = {}
        bar = _progress_bar(config, total, report.skipped)
        try:
            results = (
                _run_ray(jobs, config.workers, config.address)
                if config.executor is Executor.RAY
                else _run_local(jobs, config.workers)
            )
            for result in results:
                for index, digest in result.written:
                    hashes[(result.split, index)] = digest
                report.built += len(result.written)
                report.failed.extend(
                    f"{episode_id(result.split, i)}: {why}" for i, why in result.failed
                )
                report.rejections.update(result.rejections)
                report.stage_seconds.update(result.stage_seconds)
                if bar is not None:
                    bar.update(len(result.written) + len(result.failed))
                    elapsed = time.perf_counter() - start
                    bar.set_postfix(
                        eps=f"{report.built / max(elapsed, 1e-9):.2f}/s",
                        rejected=sum(report.rejections.values()),
                        failed=len(report.failed),
                    )
                if on_group is not None:
                    on_group(result)
        finally:
            if bar is not None:
                bar.close()
        write_viewer_files(config.out, config.views)
        report.manifest = write_manifest(config, hashes)
    report.seconds = time.perf_counter() - start
    return report


def _progress_bar(config: BuildConfig, total: int, initial: int) -> Any:
    if not config.progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, unit="ep", desc="build", dynamic_ncols=True)


__all__ = [
    "PRESETS",
    "PRESET_TRAIN_LAYOUTS",
    "BuildConfig",
    "BuildError",
    "BuildReport",
    "Executor",
    "GroupJob",
    "GroupResult",
    "build",
    "episode_id",
    "episode_path",
    "worker_pool",
]
