"""Normalisation statistics of start poses and expert trajectories, per split."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from torch.utils.data import ConcatDataset, Subset

from loaders.dataset import EpisodeDataset


@dataclass(frozen=True)
class Normalization:
    """Per-component mean and standard deviation of ``(x, y, yaw)`` over one split.

    Yaw statistics are over the wrapped angle in (−π, π]; its mean is a plain mean, not a
    circular one, which is what a network that sees the raw yaw needs.
    """

    split: str  # split the statistics were computed on
    episodes: int  # number of episodes used
    start_mean: tuple[float, float, float]  # mean start pose
    start_std: tuple[float, float, float]  # std of the start pose (population, ddof=0)
    trajectory_mean: tuple[float, float, float]  # mean over all poses t = 1..T
    trajectory_std: tuple[float, float, float]  # std over all poses t = 1..T

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"normalisation needs at least one episode, got {self.episodes}")
        for name in ("start_mean", "start_std", "trajectory_mean", "trajectory_std"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(v) for v in value):
                raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
        if min(self.start_std) < 0 or min(self.trajectory_std) < 0:
            raise ValueError("standard deviations must be non-negative")


class _Moments:
    def __init__(self) -> None:
        self.n = 0
        self.sum = np.zeros(3)
        self.sq = np.zeros(3)

    def add(self, poses: np.ndarray) -> None:
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        self.n += len(poses)
        self.sum += poses.sum(axis=0)
        self.sq += np.square(poses).sum(axis=0)

    def result(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        mean = self.sum / self.n
        var = np.maximum(self.sq / self.n - np.square(mean), 0.0)
        return tuple(mean.tolist()), tuple(np.sqrt(var).tolist())  # type: ignore[return-value]


def _episodes(dataset: Any) -> Iterable[tuple[str, np.ndarray, np.ndarray]]:
    """``(split, start_pose, trajectory)`` per episode, without decoding images if possible."""
    if isinstance(dataset, EpisodeDataset):
        for i in range(len(dataset)):
            start, traj = dataset.poses(i)
            yield dataset.split, start, traj
    elif isinstance(dataset, Subset):
        inner = dataset.dataset
        if isinstance(inner, EpisodeDataset):
            for i in dataset.indices:
                start, traj = inner.poses(int(i))
                yield inner.split, start, traj
        else:
            for i in range(len(dataset)):
                yield _from_item(dataset[i])
    elif isinstance(dataset, ConcatDataset):
        for part in dataset.datasets:
            yield from _episodes(part)
    elif isinstance(dataset, (list, tuple)):
        for part in dataset:
            yield from _episodes(part)
    else:
        for i in range(len(dataset)):
            yield _from_item(dataset[i])


def _from_item(item: Any) -> tuple[str, np.ndarray, np.ndarray]:
    try:
        return (
            str(item["split"]),
            np.asarray(item["start_pose"], dtype=np.float64),
            np.asarray(item["trajectory"], dtype=np.float64),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"dataset items need split, start_pose and trajectory: {exc}") from None


def compute_normalization(dataset: Any) -> dict[str, Normalization]:
    """Mean/std of start poses and trajectories for each split found in ``dataset``.

    ``dataset`` is an :class:`loaders.dataset.EpisodeDataset` (images are not decoded), a
    ``Subset``/``ConcatDataset``/list of them, or any dataset of item dicts.
    """
    starts: dict[str, _Moments] = {}
    trajs: dict[str, _Moments] = {}
    counts: dict[str, int] = {}
    for split, start, traj in _episodes(dataset):
        starts.setdefault(split, _Moments()).add(start)
        trajs.setdefault(split, _Moments()).add(traj)
        counts[split] = counts.get(split, 0) + 1
    if not counts:
        raise ValueError("cannot compute normalisation statistics of an empty dataset")
    out = {}
    for split in sorted(counts):
        s_mean, s_std = starts[split].result()
        t_mean, t_std = trajs[split].result()
        out[split] = Normalization(split, counts[split], s_mean, s_std, t_mean, t_std)
    return out
