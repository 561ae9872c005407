"""Evaluation: the paper's success metric per split × subset (Table I), optionally after TSP.

:func:`evaluate` runs a :class:`models.predictors.Predictor` over the episode files of the
evaluation splits and scores every predicted trajectory ``[T+1, 3]`` with two criteria:

- ``success`` (strict, :func:`schemas.certify.certify`): exact robustness ρ > 0, the footprint
  disc swept along the trajectory collision-free and inside the arena, every step and turn
  within the task's ``d_max`` and ``dpsi_max``;
- ``success_authors`` (:func:`schemas.certify.certify_authors`), the criteria of the S-MSP
  authors' released test script, so that figures can be read against the paper's: the same
  exact ρ > 0, the waypoints themselves (points, no radius) outside every obstacle polygon and
  at least 0.5 m inside the arena walls, steps ≤ 1.65 m and turns ≤ 0.75 rad.

With a :class:`models.tsp.TspConfig` the repaired trajectories are scored with both too.
:class:`EvalResult` holds the per-episode scores, their rates per split × subset and the
content of ``results.json`` (:meth:`EvalResult.to_dict`); :mod:`models.report` turns it into
the tables, the files and the chart.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from models.predictors import Predictor, split_episode_files
from models.tsp import TspConfig, TspTask, repair
from schemas import stl
from schemas.certify import (
    AUTHORS_ARENA_INSET,
    AUTHORS_MAX_STEP,
    AUTHORS_MAX_TURN,
    AuthorsCertificate,
    Certificate,
    certify_authors,
)
from schemas.episode import CorruptEpisodeError, Episode, read_episode
from schemas.errors import WarehouseSTLError
from schemas.locks import folder_lock
from schemas.splits import EVAL_SPLITS, split_index, split_spec

#: Version of the ``results.json`` layout (2: the authors' criteria beside the strict ones).
RESULTS_FORMAT = 2
#: Key of the whole split in every per-split table.
ALL = "all"
#: The checks of each success criterion: (success, STL, collisions, kinematics). STL (exact
#: ρ > 0) is the same check in both.
CRITERIA: dict[str, tuple[str, str, str, str]] = {
    "success": ("success", "stl_ok", "collision_free", "feasible"),
    "success_authors": (
        "success_authors",
        "stl_ok",
        "collision_free_authors",
        "feasible_authors",
    ),
}
#: Rates reported per cell (percent of episodes for which the check holds).
RATES: tuple[str, ...] = tuple(dict.fromkeys(c for checks in CRITERIA.values() for c in checks))
#: What each criterion means, recorded in ``results.json``.
CRITERIA_DEFINITIONS: dict[str, dict[str, Any]] = {
    "success": {
        "stl": "exact robustness > 0",
        "collisions": "robot footprint disc swept along every segment, inside the arena",
        "max_step": "task d_max",
        "max_turn": "task dpsi_max",
    },
    "success_authors": {
        "stl": "exact robustness > 0",
        "collisions": "waypoints as points outside every obstacle polygon, inside the arena "
        "inset by arena_inset",
        "arena_inset": AUTHORS_ARENA_INSET,
        "max_step": AUTHORS_MAX_STEP,
        "max_turn": AUTHORS_MAX_TURN,
    },
}
#: TSP statistics reported per cell.
TSP_STATS: tuple[str, ...] = ("triggered", "repaired", "mean_displacement", "max_displacement")


class EvalError(WarehouseSTLError, ValueError):
    """Evaluation input that cannot be used (missing folder, unknown split, bad prediction)."""


@dataclass(frozen=True)
class Score:
    """The verdicts of one trajectory under both criteria."""

    success: bool  # strict success: stl_ok, collision_free and feasible
    stl_ok: bool  # exact robustness > 0 (shared by both criteria)
    collision_free: bool  # swept footprint clear of obstacles, inside the arena
    feasible: bool  # every step within d_max and every turn within dpsi_max
    success_authors: bool  # the authors' success: stl_ok and the two checks below
    collision_free_authors: bool  # waypoints outside obstacles, 0.5 m inside the walls
    feasible_authors: bool  # steps <= 1.65 m, turns <= 0.75 rad
    robustness: float  # exact robustness (NaN for a non-finite prediction)

    @classmethod
    def of(cls, cert: Certificate, authors: AuthorsCertificate) -> Score:
        """The score of a strict certificate and the authors' one of the same trajectory."""
        return cls(
            success=cert.success,
            stl_ok=cert.stl_ok,
            collision_free=cert.collision_free,
            feasible=cert.feasible,
            success_authors=authors.success,
            collision_free_authors=authors.collision_free,
            feasible_authors=authors.feasible,
            robustness=cert.robustness,
        )


#: The score of a prediction with non-finite values: it fails every check.
_NON_FINITE = Score(False, False, False, False, False, False, False, math.nan)


@dataclass(frozen=True)
class EpisodeScore:
    """How one episode's prediction (and its TSP repair) scored."""

    episode_id: str  # e.g. "test_000012"
    split: str  # corpus split
    subset: str  # STL subset (table column)
    predicted: Score  # the raw prediction
    repaired: Score | None = None  # after TSP (None without TSP)
    tsp_triggered: int = 0  # times TSP's trigger fired
    tsp_segments: int = 0  # segments TSP replaced
    tsp_mean_displacement: float = 0.0  # mean over poses of the position change, metres
    tsp_max_displacement: float = 0.0  # largest position change, metres


def _pct(values: Sequence[bool]) -> float | None:
    return None if not values else 100.0 * float(np.mean(values))


def _mean(values: Sequence[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return None if not finite else float(np.mean(finite))


@dataclass
class EvalResult:
    """Per-episode scores of one predictor on some splits, and their rates per cell."""

    predictor: str  # method name (table row)
    checkpoint: str  # checkpoint path ("" when none)
    data_root: str  # corpus folder
    splits: tuple[str, ...]  # evaluated splits, in order
    scores: list[EpisodeScore] = field(default_factory=list)  # one per evaluated episode
    tsp_config: dict[str, Any] | None = None  # TspConfig used (None without TSP)
    seed: int = 0  # seed of the TSP generators

    # -- aggregation ---------------------------------------------------------------------------

    def _cells(self) -> Iterator[tuple[str, str, list[EpisodeScore]]]:
        for split in self.splits:
            in_split = [s for s in self.scores if s.split == split]
            for subset in (*stl.SUBSETS, ALL):
                yield split, subset, [s for s in in_split if subset in (ALL, s.subset)]

    def _table(self, value: Any) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {split: {} for split in self.splits}
        for split, subset, cell in self._cells():
            out[split][subset] = value(cell)
        return out

    def counts(self) -> dict[str, dict[str, int]]:
        """Episodes per split × subset (and ``all``)."""
        return self._table(len)

    def rate(self, check: str, repaired: bool = False) -> dict[str, dict[str, float | None]]:
        """Percent of episodes passing ``check`` (one of :data:`RATES`) per split × subset."""
        if check not in RATES:
            raise EvalError(f"unknown check {check!r} (expected one of {RATES})")
        if repaired and self.tsp_config is None:
            raise EvalError("this evaluation ran without TSP")

        def value(cell: list[EpisodeScore]) -> float | None:
            picked = [s.repaired if repaired else s.predicted for s in cell]
            return _pct([getattr(p, check) for p in picked if p is not None])

        return self._table(value)

    @property
    def success(self) -> dict[str, dict[str, float | None]]:
        """Success rate in percent per split × subset (``None`` for an empty cell)."""
        return self.rate("success")

    def mean_robustness(self, repaired: bool = False) -> dict[str, dict[str, float | None]]:
        """Mean exact robustness per split × subset."""

        def value(cell: list[EpisodeScore]) -> float | None:
            picked = [s.repaired if repaired else s.predicted for s in cell]
            return _mean([p.robustness for p in picked if p is not None])

        return self._table(value)

    def tsp_stats(self) -> dict[str, dict[str, dict[str, float | None]]]:
        """TSP trigger/repair rates (percent of episodes) and displacements per cell."""
        if self.tsp_config is None:
            raise EvalError("this evaluation ran without TSP")
        stats: dict[str, Any] = {
            "triggered": lambda c: _pct([s.tsp_triggered > 0 for s in c]),
            "repaired": lambda c: _pct([s.tsp_segments > 0 for s in c]),
            "mean_displacement": lambda c: _mean([s.tsp_mean_displacement for s in c]),
            "max_displacement": lambda c: (
                None if not c else float(max(s.tsp_max_displacement for s in c))
            ),
        }
        return {name: self._table(fn) for name, fn in stats.items()}

    # -- output --------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The content of ``results.json``."""
        out: dict[str, Any] = {
            "format": RESULTS_FORMAT,
            "predictor": self.predictor,
            "checkpoint": self.checkpoint,
            "data_root": self.data_root,
            "splits": list(self.splits),
            "subsets": list(stl.SUBSETS),
            "seed": self.seed,
            "criteria": CRITERIA_DEFINITIONS,
            "n": self.counts(),
        }
        for check in RATES:
            out[check] = self.rate(check)
        out["mean_robustness"] = self.mean_robustness()
        if self.tsp_config is None:
            out["tsp"] = None
        else:
            tsp: dict[str, Any] = {"config": dict(self.tsp_config)}
            for check in RATES:
                tsp[check] = self.rate(check, repaired=True)
            tsp["mean_robustness"] = self.mean_robustness(repaired=True)
            tsp.update(self.tsp_stats())
            out["tsp"] = tsp
        out["episodes"] = [
            {
                k: v
                for k, v in asdict(s).items()
                if s.repaired is not None or not k.startswith("tsp")
            }
            for s in self.scores
        ]
        return out


# -- evaluation --------------------------------------------------------------------------------


def _episode_files(root: Path, split: str) -> list[Path]:
    files = split_episode_files(root, split)
    if not files:
        raise EvalError(f"no episode files (*.mcap) in {root / split}")
    return files


def _batches(paths: Sequence[Path], size: int) -> Iterator[tuple[int, list[Path]]]:
    for start in range(0, len(paths), size):
        yield start, list(paths[start : start + size])


def _score(traj: np.ndarray, ep: Episode, formula: stl.Formula) -> Score:
    if not np.all(np.isfinite(traj)):
        return _NON_FINITE
    cert = ep.certify(traj, formula)
    authors = certify_authors(traj, formula, ep.regions, ep.obstacles, ep.arena, strict=cert)
    return Score.of(cert, authors)


def evaluate(
    predictor: Predictor,
    data_root: str | os.PathLike[str],
    splits: Sequence[str] = EVAL_SPLITS,
    tsp: TspConfig | None = None,
    limit: int | None = None,
    progress: bool = True,
    *,
    batch_size: int = 8,
    seed: int = 0,
) -> EvalResult:
    """Score ``predictor`` on the episodes of ``splits`` under ``data_root``.

    ``limit`` keeps the first ``limit`` episode files (sorted by name) of each split. With
    ``tsp`` every prediction is also repaired, episode ``i`` of a split with a generator
    seeded by ``(seed, split, i)``, so results do not depend on batching. The corpus is read
    under a reader's lock (:func:`schemas.locks.folder_lock`): while a writer (a build, an
    export) holds it, the evaluation is refused with the writer's PID.
    """
    with folder_lock(data_root, "smsp eval", shared=True):
        return _evaluate(predictor, data_root, splits, tsp, limit, progress, batch_size, seed)


def _evaluate(
    predictor: Predictor,
    data_root: str | os.PathLike[str],
    splits: Sequence[str],
    tsp: TspConfig | None,
    limit: int | None,
    progress: bool,
    batch_size: int,
    seed: int,
) -> EvalResult:
    root = Path(data_root)
    if not root.is_dir():
        raise EvalError(f"corpus folder does not exist: {root}")
    if isinstance(splits, str):
        splits = [s for s in splits.split(",") if s]
    if not splits:
        raise EvalError("no splits to evaluate")
    for s in splits:
        try:
            split_spec(s)
        except ValueError as exc:
            raise EvalError(str(exc)) from None
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise EvalError(f"limit must be a positive integer, got {limit!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise EvalError(f"batch_size must be a positive integer, got {batch_size!r}")
    if tsp is not None and not isinstance(tsp, TspConfig):
        raise EvalError(f"tsp must be a TspConfig or None, got {type(tsp).__name__}")
    in_splits = {s: _episode_files(root, s) for s in dict.fromkeys(splits)}
    files = {s: paths[:limit] for s, paths in in_splits.items()}
    check_coverage = getattr(predictor, "check_coverage", None)
    if callable(check_coverage):  # a predictions file: refuse a missing episode before scoring
        check_coverage(files, [p.stem for paths in in_splits.values() for p in paths])
    result = EvalResult(
        predictor=predictor.name,
        checkpoint=getattr(predictor, "checkpoint", "") or "",
        data_root=str(root),
        splits=tuple(files),
        tsp_config=None if tsp is None else tsp.to_dict(),
        seed=seed,
    )
    bar = None
    if progress:
        bar = tqdm(total=sum(map(len, files.values())), desc="eval", unit="ep", file=sys.stderr)
    try:
        for split, paths in files.items():
            for start, chunk in _batches(paths, batch_size):
                result.scores.extend(_evaluate_batch(predictor, split, start, chunk, tsp, seed))
                if bar is not None:
                    bar.update(len(chunk))
    finally:
        if bar is not None:
            bar.close()
    return result


def _evaluate_batch(
    predictor: Predictor,
    split: str,
    start: int,
    paths: list[Path],
    tsp: TspConfig | None,
    seed: int,
) -> list[EpisodeScore]:
    episodes = []
    for p in paths:
        try:
            episodes.append(read_episode(p, stream=False))
        except CorruptEpisodeError as exc:
            raise EvalError(str(exc)) from None
    # Episodes of one batch must share a horizon; split the batch where it changes.
    out: list[EpisodeScore] = []
    i = 0
    while i < len(episodes):
        j = i + 1
        while j < len(episodes) and episodes[j].horizon == episodes[i].horizon:
            j += 1
        preds = np.asarray(predictor.predict(episodes[i:j], paths[i:j]), dtype=np.float64)
        want = (j - i, episodes[i].horizon + 1, 3)
        if preds.shape != want:
            raise EvalError(f"{predictor.name} returned shape {preds.shape}, expected {want}")
        for k, (ep, traj) in enumerate(zip(episodes[i:j], preds, strict=True)):
            out.append(_evaluate_one(ep, traj, split, start + i + k, tsp, seed))
        i = j
    return out


def _evaluate_one(
    ep: Episode, traj: np.ndarray, split: str, index: int, tsp: TspConfig | None, seed: int
) -> EpisodeScore:
    if np.all(np.isfinite(traj[0])) and not np.allclose(traj[0], ep.start_pose, atol=1e-6):
        raise EvalError(
            f"{ep.episode_id}: predicted pose 0 {traj[0].tolist()} is not the start pose "
            f"{list(ep.start_pose)}"
        )
    formula = stl.parse(ep.formula, horizon=ep.horizon, regions=None)
    predicted = _score(traj, ep, formula)
    if tsp is None:
        return EpisodeScore(ep.episode_id, split, ep.subset, predicted)
    if not np.all(np.isfinite(traj)):
        return EpisodeScore(ep.episode_id, split, ep.subset, predicted, _NON_FINITE)
    rng = np.random.default_rng([seed, split_index(split), index])
    fixed = repair(traj, TspTask.from_episode(ep), rng, tsp)
    return EpisodeScore(
        ep.episode_id,
        split,
        ep.subset,
        predicted,
        _score(fixed.trajectory, ep, formula),
        tsp_triggered=fixed.triggered,
        tsp_segments=len(fixed.repaired),
        tsp_mean_displacement=fixed.mean_displacement,
        tsp_max_displacement=fixed.max_displacement,
    )
