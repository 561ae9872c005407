"""Trajectory predictors the evaluator scores: a trained model, the expert, standing still,
and retrieval of the nearest training expert.

A predictor maps a batch of episodes to trajectories ``[B, T+1, 3]`` with pose 0 = start;
:func:`models.evaluate.evaluate` scores whatever it returns with the exact certificate.
The expert is the ceiling (it must score 100%), standing still the trivial floor, and
:class:`RetrievalPredictor` the floor that any learned model must beat: it looks at no image
and learns nothing, it replays the expert of the most similar training episode.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from loaders.collate import collate_episodes
from loaders.dataset import EpisodeDataset
from models.checkpoint import load_model
from models.config import reads_images
from models.smsp import RETRIEVED_KEY, batch_to
from schemas import stl
from schemas.episode import CorruptEpisodeError, Episode, read_episode
from schemas.episode_names import is_episode_path
from schemas.errors import ConfigError, WarehouseSTLError
from schemas.geometry import wrap_angle
from schemas.manifest import MANIFEST_NAME, ManifestError, load_manifest, resolve_inside

FloatArray = NDArray[np.float64]


class PredictorError(WarehouseSTLError, ValueError):
    """A predictor that cannot be built or run (missing checkpoint, unknown name, ...)."""


def split_episode_files(root: str | os.PathLike[str], split: str) -> list[Path]:
    """The episode files of ``split`` sorted by name (empty when there are none): the order
    every evaluation scores them in.

    A corpus with a ``manifest.json`` has the episodes it lists, each an episode name of the
    split (:mod:`schemas.episode_names`) inside the corpus, and nothing else: unlisted copies
    and files reached through a linked folder are not scored. A folder without a manifest
    (episodes gathered by hand) has the files of ``root/split`` with episode names.
    """
    base = Path(root)
    if (base / MANIFEST_NAME).is_file():
        try:
            manifest = load_manifest(base)
            listed = [e.path for e in manifest.files if e.split == split]
            return [resolve_inside(base, rel) for rel in sorted(listed) if is_episode_path(rel)]
        except ManifestError as exc:
            raise PredictorError(f"{base}: {exc}") from None
    folder = base / split
    if not folder.is_dir() or folder.is_symlink():
        return []
    return sorted(p for p in folder.glob("*.mcap") if is_episode_path(f"{split}/{p.name}"))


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

    The model is loaded with ``models.checkpoint.load_model(path, device)``; episodes are turned
    into the model's input batch by :class:`loaders.EpisodeDataset` (at the model's image
    size, decoding no view for a model that reads none) and
    :func:`loaders.collate.collate_episodes`.
    """

    def __init__(
        self, checkpoint: str | os.PathLike[str], device: str = "cpu", name: str | None = None
    ) -> None:
        path = Path(checkpoint)
        if not path.is_file():
            raise PredictorError(f"no checkpoint at {path}")
        self.checkpoint = str(path)
        self.device = device
        try:
            self.model: Any = load_model(path, device)
        except Exception as exc:
            raise PredictorError(f"cannot load {path}: {exc}") from exc
        self.image_size = tuple(self.model.cfg.image_size)  # (H, W) the model was trained at
        self.name = name or ("S-MSP" if self.model.use_moe else "Baseline")
        self._datasets: dict[tuple[str, str], tuple[Any, dict[str, int]]] = {}
        self._indexes: dict[str, RetrievalPredictor] = {}

    def _retrieval(self, root: Path) -> RetrievalPredictor:
        """The retrieval index over ``root``'s train split (retrieval-residual models)."""
        if str(root) not in self._indexes:
            self._indexes[str(root)] = RetrievalPredictor(root, "train")
        return self._indexes[str(root)]

    def _dataset_index(self, path: Path) -> tuple[Any, int]:
        path = path.resolve()
        key = (str(path.parent.parent), path.parent.name)
        if key not in self._datasets:
            images = reads_images(self.model.cfg)
            ds = EpisodeDataset(key[0], key[1], image_size=self.image_size, images=images)
            index = {str(Path(f.path).resolve()): i for i, f in enumerate(ds.files)}
            self._datasets[key] = (ds, index)
        ds, index = self._datasets[key]
        if str(path) not in index:
            raise PredictorError(f"{path} is not listed in its corpus split {key[1]!r}")
        return ds, index[str(path)]

    def predict(self, episodes: Sequence[Episode], paths: Sequence[Path]) -> FloatArray:
        """The model's free-running rollout, with the start pose prepended."""
        if len(paths) != len(episodes):
            raise PredictorError("the model predictor needs the file path of every episode")
        items = []
        for p in paths:
            ds, i = self._dataset_index(Path(p))
            items.append(ds.load(i))
        batch = batch_to(collate_episodes(items), self.device)
        if self.model.cfg.retrieval_residual:
            root = Path(paths[0]).resolve().parent.parent
            split = Path(paths[0]).resolve().parent.name
            found = self._retrieval(root).retrieved_paths(batch, leave_out=split == "train")
            batch[RETRIEVED_KEY] = torch.from_numpy(found.astype(np.float32)).to(self.device)
        with torch.no_grad():
            out = self.model.generate(batch)
        poses = out.trajectory.detach().to("cpu", torch.float64).numpy()
        starts = np.array([ep.start_pose for ep in episodes], dtype=np.float64)
        return np.concatenate([starts[:, None, :], poses], axis=1)


# -- retrieval -------------------------------------------------------------------------------


def _skeleton_text(f: stl.Formula, names: Mapping[str, str]) -> str:
    if isinstance(f, stl.Atom):
        return f"{stl.AGENT} in {names.get(f.region, f.region)}"
    if isinstance(f, stl.Temporal):
        return f"{f.op}({_skeleton_text(f.child, names)})"
    if isinstance(f, (stl.And, stl.Or)):
        parts = []
        for child in f.children:
            text = _skeleton_text(child, names)
            parts.append(
                f"({text})" if isinstance(f, stl.And) and isinstance(child, stl.Or) else text
            )
        return f" {f.op} ".join(sorted(parts))
    raise TypeError(f"not a formula: {f!r}")


def formula_skeleton(formula: str | stl.Formula, regions: bool = True) -> str:
    """The formula with every time bound removed, operands sorted: ``F(agent in B) and G(...)``.

    Args:
        formula: an STL formula or its text.
        regions: keep the region names (``True``) or replace them by ``R1``, ``R2``, ... so
            that formulas equal up to a renaming of regions share one skeleton (the smallest
            text over all renamings, so the result does not depend on which names were used).
    """
    f = stl.parse(formula, regions=None) if isinstance(formula, str) else formula
    if regions:
        return _skeleton_text(f, {})
    used = f.regions
    labels = [f"R{i + 1}" for i in range(len(used))]
    return min(
        _skeleton_text(f, dict(zip(used, perm, strict=True)))
        for perm in itertools.permutations(labels)
    )


@dataclass(frozen=True)
class RetrievalWeights:
    """Weights of the retrieval cost of a training episode for an evaluated one.

    ``cost = start_xy·‖Δp₀‖² + start_yaw·wrap(Δψ₀)² + Σ_z w_z·‖Δc_z‖² + skeleton·m`` over the
    start position p₀ (m), start heading ψ₀ (rad) and the centre c_z (m) of each zone z, with
    w_z = ``formula_zone`` for the zones the evaluated formula names and ``other_zone`` for
    the rest; m counts the skeleton levels that differ (0: the same :func:`formula_skeleton`
    with region names, 1: the same only up to a renaming of regions, 2: neither). With
    ``skeleton=inf`` the skeleton decides first and the distance only among equals.
    """

    start_xy: float = 1.0  # per m²: the start position decides the first legs
    start_yaw: float = 1.0  # per rad²: 1 rad weighs like 1 m of start offset
    formula_zone: float = 1.0  # per m², zones the evaluated formula names
    other_zone: float = 0.25  # per m², the other zones (they only tell the layout apart)
    skeleton: float = 16.0  # per differing skeleton level: like 4 m of start offset

    def __post_init__(self) -> None:
        for name in ("start_xy", "start_yaw", "formula_zone", "other_zone", "skeleton"):
            value = getattr(self, name)
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not (number and value >= 0 and (math.isfinite(value) or name == "skeleton")):
                raise ConfigError(f"retrieval weight {name} must be >= 0, got {value!r}")


#: Penalty, in m², of a zone that one of the two episodes lacks.
_MISSING_ZONE_PENALTY = 400.0


@dataclass(frozen=True)
class RetrievalQuery:
    """What retrieval reads of an episode (an :class:`schemas.episode.Episode` or a batch
    item): its id, formula text, start pose, zones and horizon."""

    episode_id: str
    formula: str
    start_pose: Sequence[float]
    regions: Sequence[Any]
    horizon: int


@dataclass(frozen=True)
class Retrieved:
    """The training episode retrieved for one evaluated episode."""

    episode_id: str  # the training episode whose expert is replayed
    skeleton: str  # what its formula shares: "regions" (skeleton), "structure" or "none"
    distance: float  # sqrt of the cost without the skeleton term (see RetrievalWeights)


class RetrievalPredictor:
    """The expert of the nearest training episode, replayed from the evaluated start pose.

    The index holds every episode of ``<data_root>/<split>`` (start pose, zone centres,
    formula skeletons, expert trajectory), read once with
    :func:`schemas.episode.read_episode` without the stream. For an evaluated episode the
    training episode of the same horizon with the lowest :class:`RetrievalWeights` cost is
    retrieved (ties: the first by file name): near in start pose and zone positions, and
    preferably with the same formula skeleton (:func:`formula_skeleton`, bounds removed) with
    region names, else up to a renaming of regions. A candidate of another skeleton wins only
    when it is nearer by more than the skeleton penalty, and it is the fallback when no
    skeleton matches. (A strict filter, ``skeleton=inf``, scored lower on the ``cpu`` corpus
    preset: a same-skeleton expert is often from another layout and crosses its racks.)

    Its expert stays in the world frame, where the layout's zones and racks are, and is made
    to start at the evaluated start pose by :func:`relocate`: the start offset fades out over
    the first steps, after which the poses are the retrieved expert's own. Those first steps
    are where the prediction may leave the limits or touch a rack; nothing repairs them. A
    training episode retrieved for itself returns its own expert exactly.
    """

    name = "Retrieval"

    def __init__(
        self,
        data_root: str | os.PathLike[str],
        split: str = "train",
        weights: RetrievalWeights | None = None,
    ) -> None:
        folder = Path(data_root) / split
        files = split_episode_files(data_root, split)
        if not files:
            raise PredictorError(f"the retrieval predictor needs episode files in {folder}")
        self.checkpoint = str(folder)  # what it retrieves from
        self.weights = weights or RetrievalWeights()
        ids, starts, trajectories, centres, by_regions, by_structure = [], [], [], [], [], []
        for path in files:
            try:
                ep = read_episode(path, stream=False)
            except CorruptEpisodeError as exc:
                raise PredictorError(str(exc)) from None
            ids.append(ep.episode_id)
            starts.append(ep.start_pose)
            trajectories.append(np.asarray(ep.trajectory, dtype=np.float64))
            centres.append({r.name: r.center for r in ep.regions})
            phi = stl.parse(ep.formula, regions=None)
            by_regions.append(formula_skeleton(phi, regions=True))
            by_structure.append(formula_skeleton(phi, regions=False))
        self.episode_ids: tuple[str, ...] = tuple(ids)
        self._ids = np.array(ids)
        self._starts = np.array(starts, dtype=np.float64)
        self._trajectories = trajectories
        self._horizons = np.array([len(t) - 1 for t in trajectories])
        self.zones: tuple[str, ...] = tuple(sorted({z for c in centres for z in c}))
        self._centres = np.full((len(ids), len(self.zones), 2), np.nan)
        for i, c in enumerate(centres):
            for j, z in enumerate(self.zones):
                if z in c:
                    self._centres[i, j] = c[z]
        self._keys = {"regions": np.array(by_regions), "structure": np.array(by_structure)}
        self._picked: dict[tuple[Any, ...], int] = {}

    def __len__(self) -> int:
        return len(self.episode_ids)

    def retrieve(self, episode: Episode) -> Retrieved:
        """The training episode whose expert :meth:`predict` replays for ``episode``."""
        return self._retrieve(episode)[0]

    def _retrieve(
        self, ep: Episode | RetrievalQuery, leave_out: bool = False
    ) -> tuple[Retrieved, int]:
        same_horizon = self._horizons == ep.horizon
        if leave_out:
            same_horizon &= self._ids != ep.episode_id
        if not same_horizon.any():
            raise PredictorError(
                f"no training episode has the horizon {ep.horizon} of {ep.episode_id}"
            )
        phi = stl.parse(ep.formula, regions=None)
        idx = np.flatnonzero(same_horizon)
        differ = np.zeros(len(idx), dtype=np.int64)  # skeleton levels that differ, 0..2
        for level in ("regions", "structure"):
            key = formula_skeleton(phi, regions=level == "regions")
            differ += self._keys[level][idx] != key
        d2 = self._distance2(ep, phi.regions, idx)
        penalty = self.weights.skeleton
        if math.isinf(penalty):
            order = np.lexsort((d2, differ))  # stable: ties go to the first file
            k = int(order[0])
        else:
            k = int(np.argmin(d2 + penalty * differ))  # first minimum: the first file
        i = int(idx[k])
        match = ("regions", "structure", "none")[int(differ[k])]
        return Retrieved(self.episode_ids[i], match, float(np.sqrt(d2[k]))), i

    def _distance2(
        self, ep: Episode | RetrievalQuery, used: Sequence[str], idx: np.ndarray
    ) -> np.ndarray:
        w = self.weights
        start = np.asarray(ep.start_pose, dtype=np.float64)
        starts = self._starts[idx]
        d2 = w.start_xy * np.sum((starts[:, :2] - start[:2]) ** 2, axis=1)
        d2 = d2 + w.start_yaw * wrap_angle(starts[:, 2] - start[2]) ** 2
        query = {r.name: r.center for r in ep.regions}
        for z in sorted(set(self.zones) | set(query)):
            weight = w.formula_zone if z in used else w.other_zone
            if weight == 0.0:
                continue
            if z in query and z in self.zones:
                diff = self._centres[idx, self.zones.index(z)] - np.asarray(query[z])
                gap = np.sum(diff**2, axis=1)
                gap = np.where(np.isnan(gap), _MISSING_ZONE_PENALTY, gap)
            else:
                gap = np.full(len(idx), _MISSING_ZONE_PENALTY)
            d2 = d2 + weight * gap
        return d2

    def retrieved_path(self, query: RetrievalQuery, leave_out: bool = False) -> FloatArray:
        """The retrieved expert moved to the query's start pose, ``[T+1, 3]``.

        Args:
            query: the episode to plan for.
            leave_out: never retrieve the query's own episode (a training episode asking
                for its neighbour, as the retrieval-residual planner trains).
        """
        # A trainer asks for the same episodes every epoch: the choice is kept per query.
        key = (
            query.episode_id,
            query.formula,
            tuple(query.start_pose),
            tuple((r.name, tuple(r.center)) for r in query.regions),
            query.horizon,
            leave_out,
        )
        i = self._picked.get(key)
        if i is None:
            i = self._picked[key] = self._retrieve(query, leave_out)[1]
        return relocate(self._trajectories[i], query.start_pose)

    def retrieved_paths(self, batch: Mapping[str, Any], leave_out: bool = False) -> FloatArray:
        """:meth:`retrieved_path` of every item of a collated batch, poses t = 1..T only:
        ``[B, T, 3]``."""
        starts = np.asarray(batch["start_pose"].detach().cpu(), dtype=np.float64)
        horizon = int(batch["horizon"])
        return np.stack(
            [
                self.retrieved_path(
                    RetrievalQuery(
                        batch["episode_id"][i],
                        text,
                        starts[i].tolist(),
                        batch["regions"][i],
                        horizon,
                    ),
                    leave_out,
                )[1:]
                for i, text in enumerate(batch["formula"])
            ]
        )

    def predict(self, episodes: Sequence[Episode], paths: Sequence[Path]) -> FloatArray:
        """The retrieved experts, moved to each episode's start pose, ``[B, T+1, 3]``."""
        _same_horizon(episodes)
        out = []
        for ep in episodes:
            _, i = self._retrieve(ep)
            out.append(relocate(self._trajectories[i], ep.start_pose))
        return np.stack(out)


#: Largest position change per step that :func:`relocate` adds while fading a start offset out.
RELOCATE_STEP = 0.25
#: Largest heading change per step that :func:`relocate` adds, radians.
RELOCATE_TURN = 0.1


def relocate(trajectory: ArrayLike, start_pose: Sequence[float]) -> FloatArray:
    """``trajectory [T+1, 3]`` made to start at ``start_pose``, in the same world frame.

    The offset from the trajectory's pose 0 to ``start_pose`` (position and wrapped heading)
    is added in full at t = 0 and faded out linearly, reaching zero at step K, the fewest
    steps that add at most :data:`RELOCATE_STEP` metres and :data:`RELOCATE_TURN` radians per
    step; from step K on the poses are the trajectory's own. A trajectory that already
    starts at ``start_pose`` is returned unchanged, bit for bit.
    """
    traj = np.array(trajectory, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != 3 or len(traj) < 1:
        raise ValueError(f"trajectory must have shape [T+1, 3], got {traj.shape}")
    start = np.asarray(start_pose, dtype=np.float64)
    offset = start[:2] - traj[0, :2]
    dpsi = float(wrap_angle(start[2] - traj[0, 2]))
    k = max(
        1,
        math.ceil(float(np.hypot(*offset)) / RELOCATE_STEP),
        math.ceil(abs(dpsi) / RELOCATE_TURN),
    )
    fade = 1.0 - np.arange(min(k, len(traj))) / k  # 1 at t = 0, > 0 before step k
    n = len(fade)
    traj[:n, :2] += fade[:, None] * offset
    if dpsi != 0.0:
        traj[:n, 2] = wrap_angle(traj[:n, 2] + fade * dpsi)
    traj[0] = start
    return traj


PREDICTORS: tuple[str, ...] = ("model", "expert", "stand-still", "retrieval")


def make_predictor(
    kind: str,
    checkpoint: str | os.PathLike[str] | None = None,
    device: str = "cpu",
    data_root: str | os.PathLike[str] | None = None,
) -> Predictor:
    """A predictor by name: ``"model"`` (needs ``checkpoint``), ``"expert"``, ``"stand-still"``,
    ``"retrieval"`` (needs ``data_root``, the corpus whose ``train`` split it retrieves from)."""
    if kind == "expert":
        return ExpertPredictor()
    if kind == "stand-still":
        return StandStillPredictor()
    if kind == "model":
        if checkpoint is None:
            raise PredictorError("the model predictor needs --checkpoint")
        return ModelPredictor(checkpoint, device)
    if kind == "retrieval":
        if data_root is None:
            raise PredictorError("the retrieval predictor needs the corpus folder (data_root)")
        return RetrievalPredictor(data_root)
    raise PredictorError(f"unknown predictor {kind!r} (expected one of {', '.join(PREDICTORS)})")
