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
import ctypes
import enum
import hashlib
import importlib
import json
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from datagen.group_build import (
    GroupJob,
    GroupResult,
    episode_id,
    episode_path,
    run_group,
    set_episode_hook,
)
from datagen.viewer_files import VIEWER_FILES, write_viewer_files
from schemas import __version__ as GENERATOR_VERSION
from schemas.episode import CorruptEpisodeError, read_metadata
from schemas.episode_names import EpisodeNameError, parse_episode_name
from schemas.errors import ConfigError, WarehouseSTLError
from schemas.locks import FolderInUseError, folder_lock
from schemas.manifest import (
    MANIFEST_NAME,
    FileEntry,
    Manifest,
    ManifestError,
    ModelEntry,
    entry_problem,
    load_manifest,
    save_manifest,
    sha256_file,
)
from schemas.splits import SPLIT_NAMES, split_spec
from schemas.stl import DEFAULT_HORIZON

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

#: The content settings of a very small corpus, for tests, smoke runs and quick benchmarks:
#: four ceiling views of 96×144 (the ``tiny`` models' image size), the stream with the robot
#: every 40 steps, four episodes per layout. :func:`tiny_build_args` gives them as
#: ``datagen build`` options; ``BuildConfig(**TINY_CONTENT, ...)`` in Python.
TINY_CONTENT: dict[str, int] = {
    "views": 4,
    "height": 96,
    "width": 144,
    "frame_stride": 40,
    "episodes_per_layout": 4,
}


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
    # Train episodes of the corpus at ``out`` when this build leaves ``train`` out (read from
    # its manifest by :func:`build`); None: the preset's train count.
    corpus_train: int | None = None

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
            per = self.episodes_per_layout
            raise ConfigError(
                f"--train-layouts {n} is more than {self.train_source} fill at "
                f"{per} per layout (at most {blocks}); lower it, or --episodes-per-layout"
            )

    def count(self, split: str) -> int:
        """Episodes to build in ``split``."""
        return self.episodes if self.episodes is not None else PRESETS[self.preset][split]

    @property
    def train_count(self) -> int:
        """Train episodes the training layouts are spread over.

        This build's own train count when it builds ``train``; otherwise the train episodes
        of the corpus it adds to (:attr:`corpus_train`), else the preset's: ``--episodes``
        sizes the splits a build makes, so ``--split val --episodes 40`` leaves the train
        split, and so the training layouts, of the preset as they are.
        """
        if "train" in self.splits:
            return self.count("train")
        if self.corpus_train is not None:
            return self.corpus_train
        return PRESETS[self.preset]["train"]

    @property
    def train_source(self) -> str:
        """Where :attr:`train_count` comes from, for messages."""
        n = self.train_count
        if "train" in self.splits:
            return f"the {n} train episode(s) of this build"
        if self.corpus_train is not None:
            return f"the {n} train episode(s) of the corpus in {self.out}"
        return f"the {n} train episode(s) of --preset {self.preset}"

    @property
    def train_blocks(self) -> int:
        """Blocks of ``episodes_per_layout`` train episodes (the last one may be short)."""
        return -(-self.train_count // self.episodes_per_layout)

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

    try:
        with folder_lock(root, "datagen build"):
            yield
    except FolderInUseError as exc:
        raise BuildError(str(exc)) from None


def _remove_stale_temp_files(root: Path, splits: Sequence[str]) -> int:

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


#: Called in the builder with (split, index, written) for each finished episode.
EpisodeHook = Callable[[str, int, bool], None]


@contextlib.contextmanager
def _quiet_fds() -> Iterator[None]:
    """Send what C code writes to this process's stdout and stderr to /dev/null meanwhile
    (pybullet prints a "pybullet build time" banner when it is imported)."""

    with contextlib.suppress(AttributeError, ValueError):
        sys.stdout.flush()
        sys.stderr.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # no such descriptor: nothing to silence
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


def _import_quietly(render: bool) -> None:
    """Import the native libraries of a build without their start-up output. An import that
    fails is left to fail, with its message, where the build needs the library."""

    names = ["ompl.base", "ompl.geometric", *(["pybullet"] if render else [])]
    with _quiet_fds():
        for name in names:
            with contextlib.suppress(Exception):
                importlib.import_module(name)


def _init_worker(parent_alive: Any, events: Any, render: bool) -> None:
    """Pool worker initializer: leave Ctrl-C to the builder, report each finished episode
    on ``events``, import the native libraries quietly, and end this worker as soon as the
    builder is gone, so that no worker writes on after a ``kill -9`` of the builder has
    released the corpus lock.

    ``parent_alive`` is the read end of a pipe whose write end only the builder holds: a
    thread waits on it and ends the process at its end of file. On Linux the kernel also
    sends SIGKILL when the worker's parent (the fork server, which exits with the builder)
    dies, which stops a worker even inside C code that holds the GIL.
    """

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the builder stops the pool on Ctrl-C
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    def watch() -> None:
        with contextlib.suppress(EOFError, OSError):
            parent_alive.recv()
        os._exit(1)  # a temporary file may stay behind: the next build removes it

    threading.Thread(target=watch, name="datagen-parent-watch", daemon=True).start()
    if events is not None:
        set_episode_hook(lambda split, index, ok: events.put((split, index, ok)))
    _import_quietly(render)


@contextlib.contextmanager
def worker_pool(workers: int, events: Any = None, render: bool = True) -> Iterator[Any]:
    """A pool of ``workers`` build processes (forkserver) that stop when this process dies.

    With ``events`` (a queue of the same context), each worker puts ``(split, index,
    written)`` on it after each episode it finishes.
    """

    # forkserver: pybullet and OMPL keep process-global state that must not be forked mid-use.
    ctx = mp.get_context("forkserver")
    alive_r, alive_w = ctx.Pipe(duplex=False)
    try:
        with ctx.Pool(
            processes=workers,
            maxtasksperchild=64,
            initializer=_init_worker,
            initargs=(alive_r, events, render),
        ) as pool:
            yield pool
    finally:
        alive_w.close()
        alive_r.close()


def _run_local(
    jobs: Sequence[GroupJob], workers: int, render: bool, on_episode: EpisodeHook
) -> Iterator[GroupResult]:

    if workers == 1:
        _import_quietly(render)
        set_episode_hook(on_episode)
        try:
            for job in jobs:
                yield run_group(job)
        finally:
            set_episode_hook(None)
        return

    events = mp.get_context("forkserver").SimpleQueue()

    def drain() -> None:
        while not events.empty():
            on_episode(*events.get())

    try:
        with worker_pool(workers, events, render) as pool:
            results = pool.imap_unordered(run_group, jobs)
            while True:
                try:
                    result = results.next(timeout=0.2)
                except mp.TimeoutError:
                    drain()
                    continue
                except StopIteration:
                    break
                drain()
                yield result
            drain()
    finally:
        events.close()


def _run_ray(jobs: Sequence[GroupJob], workers: int, address: str | None) -> Iterator[GroupResult]:
    try:  # Ray is the [ray] extra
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
    the viewer files in its root (:mod:`datagen.viewer_files`, files of no split).

    ``hashes`` holds the digests already known from this run; other files are hashed here.
    """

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
    export and its Croissant description, :mod:`datagen.release.export`; the reference models of
    :mod:`datagen.release.checkpoints`) whose files are still there at their listed size, and the
    models whose checkpoint is one of them. They are kept as they are: ``datagen verify``
    tells whether they still match the episodes."""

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


#: The command-line option of each content field (None: only the library sets it).
CONTENT_FLAGS: dict[str, str | None] = {
    "seed": "--seed",
    "views": "--views",
    "height": "--height",
    "width": "--width",
    "frame_stride": "--frame-stride",
    "episodes_per_layout": "--episodes-per-layout",
    "train_layouts": "--train-layouts",
    "image_format": "--image-format",
    "jpeg_quality": None,
    "max_attempts": None,
    "render": "--no-render",
}


def _as_option(name: str, value: Any) -> str:
    """The command-line words that give ``name`` the value ``value``."""
    flag = CONTENT_FLAGS.get(name)
    if name == "render":
        return "without --no-render" if value else "--no-render"
    if flag is None:
        return f"BuildConfig({name}={value!r}) (no command-line option)"
    return f"{flag} {value}"


def tiny_build_args(**overrides: int) -> list[str]:
    """:data:`TINY_CONTENT` as ``datagen build`` options, e.g. ``["--views", "4", ...]``.

    Args:
        overrides: settings that replace the tiny ones, by field name
            (``episodes_per_layout=8``).

    Raises:
        ValueError: ``overrides`` names a field that is not one of :data:`TINY_CONTENT`.
    """
    unknown = sorted(set(overrides) - set(TINY_CONTENT))
    if unknown:
        raise ValueError(f"not a tiny corpus setting: {', '.join(unknown)}")
    args: list[str] = []
    for name, value in {**TINY_CONTENT, **overrides}.items():
        args += [str(CONTENT_FLAGS[name]), str(value)]
    return args


def config_differences(recorded: dict[str, Any], config: BuildConfig) -> list[str]:
    """What differs between the content config ``recorded`` (a manifest's ``config``, plus
    ``generator_version`` when known) and ``config``, one phrase per field: the field, both
    values and the option that gives the recorded one."""
    phrases: list[str] = []
    version = recorded.get("generator_version")
    if version is not None and version != GENERATOR_VERSION:
        phrases.append(
            f"this corpus was built by generator {version}, this is {GENERATOR_VERSION} "
            f"(build it with warehouse-stl {version})"
        )
    for name, new in config.content().items():
        if name not in recorded or recorded[name] == new:
            continue
        old = recorded[name]
        note = ""
        if name == "train_layouts" and config.train_layouts is None:
            note = (
                f" (without --train-layouts: the preset's, at most one per block of "
                f"{config.train_source})"
            )
        phrases.append(
            f"this corpus was built with {_as_option(name, old)} ({name}={old!r}), this build "
            f"asks for {new!r}{note}"
        )
    return phrases


def _mismatch(where: str, recorded: dict[str, Any], config: BuildConfig) -> BuildError:
    phrases = config_differences(recorded, config)
    if not phrases:
        return BuildError(
            f"{where} was built with another config (config_hash "
            f"{recorded.get('config_hash')}, this build {config.config_hash}); rerun with the "
            f"options that built it or use another --out"
        )
    fixes = [
        _as_option(name, recorded[name])
        for name, new in config.content().items()
        if name in recorded and recorded[name] != new
    ]
    rerun = f"rerun with {' '.join(fixes)} or use another --out" if fixes else "use another --out"
    return BuildError(f"{where} holds another config: {'; '.join(phrases)}: {rerun}")


def check_compatible(config: BuildConfig) -> None:
    """Refuse to add to a corpus folder that was built with another content config; the
    error names each field that differs, both values and the option that would match."""

    if not (config.out / MANIFEST_NAME).exists():
        _check_episodes_compatible(config)
        return
    try:
        manifest = load_manifest(config.out)
    except ManifestError as exc:
        raise BuildError(f"{config.out}: {exc}") from None
    existing = manifest.config.get("config_hash")
    if existing and existing != config.config_hash:
        recorded = {**manifest.config, "generator_version": manifest.generator_version}
        raise _mismatch(str(config.out), recorded, config)


def _check_episodes_compatible(config: BuildConfig) -> None:
    """Without a manifest (an interrupted build), the episodes on disk decide the config;
    they record only some of its fields (the generator version and the frame stride)."""

    for split in SPLIT_NAMES:
        folder = config.out / split
        for path in sorted(folder.glob(f"{split}_*.mcap")) if folder.is_dir() else []:
            try:
                meta = read_metadata(path)
            except (CorruptEpisodeError, OSError):
                continue
            if meta.get("config_hash") != config.config_hash:
                recorded: dict[str, Any] = {"config_hash": meta.get("config_hash")}
                if "generator_version" in meta:
                    recorded["generator_version"] = meta["generator_version"]
                with contextlib.suppress(KeyError, ValueError):
                    recorded["frame_stride"] = int(meta["frame_stride"])
                raise _mismatch(str(path), recorded, config)
            break


def _corpus_train_count(config: BuildConfig) -> BuildConfig:
    """``config`` with :attr:`BuildConfig.corpus_train` read from the manifest at its
    ``out`` when it leaves ``train`` out and the corpus there lists train episodes."""

    if "train" in config.splits or config.corpus_train is not None:
        return config
    if not (config.out / MANIFEST_NAME).is_file():
        return config
    try:
        manifest = load_manifest(config.out)
    except ManifestError:
        return config  # check_compatible reports it
    n = sum(1 for e in manifest.files if e.split == "train" and e.path.endswith(".mcap"))
    return replace(config, corpus_train=n) if n else config


ProgressHook = Callable[[GroupResult], None]

# Per-episode figures of one worker for the estimate a build prints first: generator 0.4.0,
# `python benchmarks/bench_build.py --geometry-only --episodes 40` (docs/benchmarks.md): a
# rendered episode at the defaults (4 JPEG views of 480×720, a stream frame every 10 of 80
# steps) takes 0.288 s and 1.243 MiB, a geometry-only one 0.059 s and 0.095 MiB; the rest
# is the images, which scale with their count and pixels.
_GEOMETRY_SECONDS = 0.059
_GEOMETRY_BYTES = 0.095 * 2**20
_IMAGE_SECONDS = 0.288 - _GEOMETRY_SECONDS  # at the reference image load below
_IMAGE_BYTES = (1.243 - 0.095) * 2**20
_REFERENCE_IMAGES = 4 * (1 + 80 // 10)  # views × (static view + stream frames)
_REFERENCE_PIXELS = 480 * 720
_PNG_BYTES_FACTOR = 4.0  # PNG files of these renders are several times their JPEG size


@dataclass(frozen=True)
class BuildEstimate:
    """A rough expectation of a build's output size and wall time (see :func:`estimate`)."""

    episodes: int  # episodes to build
    bytes: float  # bytes of their files
    seconds: float  # wall time with the build's workers

    def format(self) -> str:
        """``about 16.4 GiB and 35 min``."""
        return f"about {_format_bytes(self.bytes)} and {_format_seconds(self.seconds)}"


def estimate(config: BuildConfig, episodes: int) -> BuildEstimate:
    """Expected bytes and wall time of ``episodes`` episodes built with ``config``.

    Scaled from per-episode figures of generator 0.4.0 on a 2-core machine by the images
    an episode holds (views, stream frames, pixels; none with ``render`` false) and by the
    workers (at most the CPU count for local builds): an estimate, not a measurement.
    """
    seconds, size = _GEOMETRY_SECONDS, _GEOMETRY_BYTES
    if config.render:
        images = config.views * (1 + DEFAULT_HORIZON // config.frame_stride)
        load = images / _REFERENCE_IMAGES * (config.height * config.width) / _REFERENCE_PIXELS
        seconds += _IMAGE_SECONDS * load
        size += _IMAGE_BYTES * load * (_PNG_BYTES_FACTOR if config.image_format == "png" else 1)
    parallel = config.workers
    if config.executor is Executor.LOCAL:
        parallel = max(1, min(config.workers, os.cpu_count() or 1))
    return BuildEstimate(episodes, episodes * size, episodes * seconds / parallel)


def _format_bytes(n: float) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n:.0f} B"


def _format_seconds(s: float) -> str:
    if s < 60:
        return f"{max(s, 1):.0f} s"
    if s < 3600:
        return f"{s / 60:.0f} min"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"


@dataclass(frozen=True)
class BuildPlan:
    """What a build is about to do, handed to ``before_start`` of :func:`build`."""

    config: BuildConfig  # the config, with the corpus's train count filled in
    total: int  # episodes of the requested splits
    complete: int  # of them already complete on disk
    estimate: BuildEstimate  # of the episodes still to build

    @property
    def to_build(self) -> int:
        """Episodes this run will make."""
        return self.total - self.complete

    def line(self) -> str:
        """One line for people: what will be made, where, and the estimate."""
        c = self.config
        images = (
            f"{c.views} {c.image_format.upper()} view(s) of {c.height}×{c.width}"
            if c.render
            else "geometry only"
        )
        counts = f"--preset {c.preset}" if c.episodes is None else f"--episodes {c.episodes}"
        done = f"; {self.complete} already on disk" if self.complete else ""
        return (
            f"building {self.to_build} episode(s) into {c.out} ({', '.join(c.splits)}; "
            f"{counts}; {images}): {self.estimate.format()} with {c.workers} worker(s), an "
            f"estimate from per-episode figures{done}"
        )


class _BuildInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a build; the message says what is kept and how to resume (a
    KeyboardInterrupt still, so that no ``except Exception`` swallows it)."""


def _episodes_on_disk(config: BuildConfig) -> int:
    n = 0
    for split in config.splits:
        folder = config.out / split
        if folder.is_dir():
            n += sum(1 for _ in folder.glob(f"{split}_*.mcap"))
    return n


def build(
    config: BuildConfig,
    on_group: ProgressHook | None = None,
    before_start: Callable[[BuildPlan], None] | None = None,
) -> BuildReport:
    """Build (or resume) the requested splits of a corpus, then write its viewer files and
    its manifest.

    ``before_start`` sees the plan (episodes to make, the estimate) once the folder is locked
    and checked, before any episode is made; an error it raises ends the build there. Ctrl-C
    stops the workers and raises a :class:`KeyboardInterrupt` whose message counts the
    episodes kept on disk (a rerun of the same build resumes from them).
    """

    report = BuildReport()
    start = time.perf_counter()
    with build_lock(config.out):
        config = _corpus_train_count(config)
        check_compatible(config)
        _remove_stale_temp_files(config.out, config.splits)
        jobs, report.skipped, total = plan_jobs(config)
        if before_start is not None:
            plan = BuildPlan(
                config, total, report.skipped, estimate(config, total - report.skipped)
            )
            before_start(plan)
        try:
            hashes = _run_jobs(config, jobs, report, total, start, on_group)
            write_viewer_files(config.out, config.views)
            report.manifest = write_manifest(config, hashes)
        except KeyboardInterrupt:
            kept = _episodes_on_disk(config)
            raise _BuildInterrupted(
                f"interrupted: {kept} of {total} episode(s) are on disk; run the same command "
                f"again to resume (it keeps them and builds the rest)"
            ) from None
    report.seconds = time.perf_counter() - start
    return report


def _run_jobs(
    config: BuildConfig,
    jobs: Sequence[GroupJob],
    report: BuildReport,
    total: int,
    start: float,
    on_group: ProgressHook | None,
) -> dict[tuple[str, int], str]:
    """Run ``jobs``, filling ``report`` and a per-episode bar; the digests written."""
    hashes: dict[tuple[str, int], str] = {}
    bar = _progress_bar(config, total, report.skipped)
    counted: set[tuple[str, int]] = set()
    failed_now = 0

    def on_episode(split: str, index: int, written: bool) -> None:
        nonlocal failed_now
        if (split, index) in counted:
            return
        counted.add((split, index))
        failed_now += not written
        if bar is not None:
            bar.update(1)
            if not written:
                _postfix(bar, report, failed_now)

    results = (
        _run_ray(jobs, config.workers, config.address)
        if config.executor is Executor.RAY
        else _run_local(jobs, config.workers, config.render, on_episode)
    )
    try:
        for result in results:
            for index, digest in result.written:
                hashes[(result.split, index)] = digest
            report.built += len(result.written)
            report.failed.extend(
                f"{episode_id(result.split, i)}: {why}" for i, why in result.failed
            )
            report.rejections.update(result.rejections)
            report.stage_seconds.update(result.stage_seconds)
            # Episodes whose own report has not come (Ray reports whole groups).
            for index, _ in result.written:
                on_episode(result.split, index, True)
            for index, _ in result.failed:
                on_episode(result.split, index, False)
            if bar is not None:
                _postfix(bar, report, len(report.failed))
            if on_group is not None:
                on_group(result)
    finally:
        results.close()  # stops the workers first when the loop ends early
        if bar is not None:
            bar.close()
    return hashes


def _postfix(bar: Any, report: BuildReport, failed: int) -> None:
    bar.set_postfix_str(
        f"rejected draws {sum(report.rejections.values())}, failed {failed}", refresh=False
    )


def _progress_bar(config: BuildConfig, total: int, initial: int) -> Any:
    if not config.progress:
        return None
    try:  # tqdm is the [gen] extra, and `datagen --help` loads this module without it
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(
        total=total,
        initial=initial,
        unit=" episodes",
        desc="build",
        dynamic_ncols=True,
        smoothing=0.1,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} "
        "[{elapsed}<{remaining}, {rate_noinv_fmt}{postfix}]",
    )


__all__ = [
    "CONTENT_FLAGS",
    "PRESETS",
    "PRESET_TRAIN_LAYOUTS",
    "TINY_CONTENT",
    "BuildConfig",
    "BuildError",
    "BuildEstimate",
    "BuildPlan",
    "BuildReport",
    "Executor",
    "GroupJob",
    "GroupResult",
    "build",
    "config_differences",
    "episode_id",
    "estimate",
    "episode_path",
    "tiny_build_args",
    "worker_pool",
]
