"""Trajectory predictors the evaluator scores: a trained model, the expert, standing still.

A predictor maps a batch of episodes to trajectories ``[B, T+1, 3]`` with pose 0 = start;
:func:`models.evaluate.evaluate` scores whatever it returns with the exact certificate.
The expert is the ceiling (it must score 100%), standing still the floor.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from schemas.episode import Episode

FloatArray = NDArray[np.float64]


class PredictorError(ValueError):
    """A predictor that cannot be built or run (missing checkpoint, unknown name, ...)."""


@runtime_checkable
class Predictor(Protocol):
    """Anything that predicts trajectories for a batch of episodes."""

    name: str  # method name in result tables
    checkpoint: str  # where its weights came from ("" when it has none)

    def predict(self, episodes: Sequence[Episode], paths: Sequence[Path]) -> FloatArray:
        """Poses ``[B, T+1, 3]`` (pose 0 = start) for episodes read from ``paths``."""
        ...


def _same_horizon(episodes: Sequence[Episode]) -> int:
    horizons = {ep.horizon for ep in episodes}
    if len(horizons) != 1:
        raise PredictorError(f"a batch must share one horizon, got {sorted(horizons)}")
    return horizons.pop()


class ExpertPredictor:
    """Returns the stored expert trajectory (every stored expert is certified)."""

    name = "Expert"
    checkpoint = ""

    def predict(self, episodes: Sequence[Episode], paths: Sequence[Path]) -> FloatArray:
        """The experts' poses ``[B, T+1, 3]``."""
        _same_horizon(episodes)
        return np.stack([np.asarray(ep.trajectory, dtype=np.float64) for ep in episodes])


class StandStillPredictor:
    """Stays at the start pose for the whole horizon."""

    name = "Stand-still"
    checkpoint = ""

    def predict(self, episodes: Sequence[Episode], paths: Sequence[Path]) -> FloatArray:
        """The start pose repeated ``T+1`` times, ``[B, T+1, 3]``."""
        horizon = _same_horizon(episodes)
        starts = np.array([ep.start_pose for ep in episodes], dtype=np.float64)
        return np.repeat(starts[:, None, :], horizon + 1, axis=1)


class ModelPredictor:
    """A trained S-MSP or baseline checkpoint, decoding free-running from the start pose.

    The model is loaded with ``models.train.load_model(path, device)``; episodes are turned
    into the model's input batch by :class:`loaders.EpisodeDataset` (at the model's image
    size) and :func:`loaders.collate.collate_episodes`.
    """

    def __init__(
        self, checkpoint: str | os.PathLike[str], device: str = "cpu", name: str | None = None
    ) -> None:
        path = Path(checkpoint)
        if not path.is_file():
            raise PredictorError(f"no checkpoint at {path}")
        try:
            from models.train import load_model
        except ImportError as exc:  # the training module is what knows the checkpoint format
            raise PredictorError(f"cannot load checkpoints: {exc}") from exc
        self.checkpoint = str(path)
        self.device = device
        try:
            self.model: Any = load_model(path, device)
        except Exception as exc:
            raise PredictorError(f"cannot load {path}: {exc}") from exc
        self.image_size = tuple(self.model.cfg.image_size)  # (H, W) the model was trained at
        self.name = name or ("S-MSP" if self.model.use_moe else "Baseline")
        self._datasets: dict[tuple[str, str], tuple[Any, dict[str, int]]] = {}

    def _dataset_index(self, path: Path) -> tuple[Any, int]:
        from loaders.dataset import EpisodeDataset

        path = path.resolve()
        key = (str(path.parent.parent), path.parent.name)
        if key not in self._datasets:
            ds = EpisodeDataset(key[0], key[1], image_size=self.image_size)
            index = {str(Path(f.path).resolve()): i for i, f in enumerate(ds.files)}
            self._datasets[key] = (ds, index)
        ds, index = self._datasets[key]
        if str(path) not in index:
            raise PredictorError(f"{path} is not listed in its corpus split {key[1]!r}")
        return ds, index[str(path)]

    def predict(self, episodes: Sequence[Episode], paths: Sequence[Path]) -> FloatArray:
        """The model's free-running rollout, with the start pose prepended."""
        import torch

        from loaders.collate import collate_episodes
        from models.smsp import batch_to

        if len(paths) != len(episodes):
            raise PredictorError("the model predictor needs the file path of every episode")
        items = []
        for p in paths:
            ds, i = self._dataset_index(Path(p))
            items.append(ds.load(i))
        batch = batch_to(collate_episodes(items), self.device)
        with torch.no_grad():
            out = self.model.generate(batch)
        poses = out.trajectory.detach().to("cpu", torch.float64).numpy()
        starts = np.array([ep.start_pose for ep in episodes], dtype=np.float64)
        return np.concatenate([starts[:, None, :], poses], axis=1)


PREDICTORS: tuple[str, ...] = ("model", "expert", "stand-still")


def make_predictor(
    kind: str, checkpoint: str | os.PathLike[str] | None = None, device: str = "cpu"
) -> Predictor:
    """A predictor by name: ``"model"`` (needs ``checkpoint``), ``"expert"``, ``"stand-still"``."""
    if kind == "expert":
        return ExpertPredictor()
    if kind == "stand-still":
        return StandStillPredictor()
    if kind == "model":
        if checkpoint is None:
            raise PredictorError("the model predictor needs --checkpoint")
        return ModelPredictor(checkpoint, device)
    raise PredictorError(f"unknown predictor {kind!r} (expected one of {', '.join(PREDICTORS)})")
