"""TSP, triggered segment repair: the paper's STL-aware RRT-guided local replanner (Algorithm 1).

:func:`repair` walks ``t = 1..T`` over a predicted trajectory ``Ŷ`` (pose 0 = start) and
triggers a short-horizon replanning of the poses ``t..e`` (``e = min(t+H, T)``) when

- ``CK(Ỹ, t)``: the footprint disc swept along the step ``t−1 → t`` touches an obstacle or a
  wall, or the step exceeds ``d_max``, or the turn exceeds ``δ_max`` (the exact checks of
  :func:`schemas.certify.certify`, step by step); or
- the *local robustness* ``ρ_loc(t)`` is not positive. It is defined on the current trajectory
  from the exact robustness of the formula's subformulas: a node is *critical* when its own
  robustness is ``≤ 0`` and so is every node above it (for a violated ``and`` only its
  violated operands are critical; for a violated ``or`` every operand is). A critical
  ``F[a,b] χ`` blames the times ``a..b`` (any of them could satisfy it), a critical
  ``G[a,b] χ`` blames the times ``τ ∈ [a,b]`` with ``ρ(χ, τ) ≤ 0``, a critical atom outside
  any temporal operator blames ``t = 0``. Then
  ``ρ_loc(t) = min{ρ(ψ) : ψ critical and blaming a time in [t, e]}`` (``+∞`` if none), so
  ``ρ_loc(t) ≤ 0`` iff the window ``[t, e]`` contains a time that a violated part of the
  formula depends on.

A repair grows a tree of positions from ``ỹ_{t−1}``: node depth ``k`` is the pose at time
``t−1+k``. With probability ``β`` a target is drawn around a nominal anchor ``p̂_τ`` and
extends a node of the matching depth, otherwise it is drawn uniformly from a box around the
window and extends the nearest node; every edge is at most ``d_max`` long and its swept disc
is clear of obstacles and walls. Branches of depth ``e−t+1`` that connect feasibly to the
fixed pose ``ỹ_{e+1}`` (when ``e < T``) are scored by Eq. (14),

    J = Σ_τ λ1‖p_τ − p̂_τ‖² + λ2 κ_τ² − λ3 ρ̃_φ(spliced trajectory),

with ``κ_τ = ‖p_{τ+1} − 2p_τ + p_{τ−1}‖`` and ``ρ̃`` the smooth robustness of
:mod:`models.stl_torch`. The nominal segment itself is a candidate too. Headings are not part
of the tree: the repaired poses track the nominal headings, projected so that every turn,
including the one into ``ỹ_{e+1}``, stays within ``δ_max``. The chosen branch is optionally
smoothed by a discrete smoothing spline (kept only when it stays feasible, collision-free
and does not raise ``J``) and spliced back.

A splice is kept only when it reduces the violations (fewer ``CK`` steps, or as many and a
higher exact robustness while the formula is violated) and never breaks a check that held;
a trajectory whose certificate is already a success is returned unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from models import stl_torch
from schemas import stl
from schemas.certify import LIMIT_TOLERANCE
from schemas.errors import ConfigError
from schemas.geometry import Arena, ObstacleField, Region, swept_check, wrap_angle

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TspConfig:
    """Parameters of the triggered segment repair (paper Algorithm 1 and Eq. (14))."""

    H: int = 8  # horizon: a repair replaces the poses t..t+H
    beta: float = 0.5  # goal bias: probability of sampling near a nominal anchor (paper: 0.5)
    M: int = 64  # tree expansion samples per repair (each continued along the anchors)
    lambda1: float = 1.0  # weight of tracking the nominal positions, per m²
    lambda2: float = 0.5  # weight of the squared discrete curvature
    lambda3: float = 10.0  # weight of the smooth robustness of the spliced trajectory
    k: float = stl_torch.DEFAULT_K  # temperature of the smooth robustness in J
    smoothing: float = 1.0  # weight of the smoothing spline's curvature term; 0 turns it off
    max_repairs: int = 24  # most repair attempts (trees grown) per trajectory
    anchor_std: float = 0.6  # metres: spread of goal-biased samples around an anchor
    connect_std: float = 0.15  # metres: spread of the targets a new node is continued towards
    box_margin: float = 2.5  # metres: the uniform sampling box extends the window by this
    clearance_margin: float = 0.02  # metres of clearance beyond the robot radius on tree edges
    batch: int = 16  # samples expanded together in one vectorised round

    def __post_init__(self) -> None:
        for name in ("H", "M", "max_repairs", "batch"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f"TspConfig.{name} must be an integer >= 1, got {value!r}")
        if not 0.0 <= self.beta <= 1.0:
            raise ConfigError(f"TspConfig.beta must be in [0, 1], got {self.beta!r}")
        for name in ("lambda1", "lambda2", "lambda3", "smoothing", "clearance_margin"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ConfigError(f"TspConfig.{name} must be finite and >= 0, got {value!r}")
        for name in ("k", "anchor_std", "connect_std", "box_margin"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ConfigError(f"TspConfig.{name} must be finite and > 0, got {value!r}")

    def to_dict(self) -> dict[str, float | int]:
        """The configuration as JSON-able values."""
        return {f: getattr(self, f) for f in self.__dataclass_fields__}


@dataclass(frozen=True)
class TspTask:
    """The task geometry a repair needs: formula, regions, obstacles, arena and limits."""

    formula: stl.Formula  # the STL specification
    regions: Mapping[str, Region]  # task regions by name
    obstacles: ObstacleField  # obstacle footprints
    arena: Arena  # walled rectangle
    d_max: float  # largest step length, metres
    dpsi_max: float  # largest heading change per step, radians
    robot_radius: float  # footprint disc radius, metres

    def __post_init__(self) -> None:
        if not isinstance(self.formula, stl.Formula):
            raise TypeError(f"TspTask.formula must be a schemas.stl.Formula, got {self.formula!r}")
        object.__setattr__(self, "regions", stl.region_map(self.regions))
        missing = [r for r in self.formula.regions if r not in self.regions]
        if missing:
            raise ValueError(f"the formula names regions {missing} that the task does not have")
        if not isinstance(self.obstacles, ObstacleField):
            object.__setattr__(self, "obstacles", ObstacleField(self.obstacles))
        for name in ("d_max", "dpsi_max", "robot_radius"):
            value = float(getattr(self, name))
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"TspTask.{name} must be positive and finite, got {value!r}")
            object.__setattr__(self, name, value)

    @classmethod
    def from_episode(cls, episode: Any) -> TspTask:
        """The task of a :class:`schemas.episode.Episode` (or anything with the same fields)."""
        formula = episode.formula
        if isinstance(formula, str):
            formula = stl.parse(formula, horizon=int(episode.horizon), regions=None)
        return cls(
            formula=formula,
            regions=episode.regions,
            obstacles=ObstacleField(episode.obstacles),
            arena=episode.arena,
            d_max=episode.d_max,
            dpsi_max=episode.dpsi_max,
            robot_radius=episode.robot_radius,
        )


@dataclass(frozen=True)
class TspResult:
    """What a repair did to one trajectory."""

    trajectory: FloatArray = field(repr=False)  # [T+1, 3] repaired (or unchanged) poses
    triggered: int  # times the trigger fired (trees grown)
    repaired: tuple[tuple[int, int], ...]  # accepted segments (first, last pose), inclusive
    mean_displacement: float  # mean over poses of ‖p̃_t − p̂_t‖, metres
    max_displacement: float  # max over poses of ‖p̃_t − p̂_t‖, metres

    @property
    def changed(self) -> bool:
        """Whether any segment was replaced."""
        return bool(self.repaired)


# --------------------------------------------------------------------------------------------
# Violations of a trajectory


def _chi_over_time(chi: stl.Formula, signals: Mapping[str, FloatArray]) -> FloatArray:
    """Exact robustness of a temporal-free formula at every time step ``[T+1]``."""
    if isinstance(chi, stl.Atom):
        return signals[chi.region]
    parts = [_chi_over_time(c, signals) for c in chi.subformulas()]
    return np.minimum.reduce(parts) if isinstance(chi, stl.And) else np.maximum.reduce(parts)


def _blamed_times(formula: stl.Formula, signals: Mapping[str, FloatArray]) -> list[NDArray]:
    """Times blamed by the critical subformulas (see the module docstring), one array each."""
    out: list[NDArray] = []

    def visit(node: stl.Formula) -> None:
        if float(stl.robustness(node, signals)) > 0.0:
            return
        if isinstance(node, stl.Eventually):
            out.append(np.arange(node.a, node.b + 1))
        elif isinstance(node, stl.Always):
            inner = _chi_over_time(node.child, signals)[node.a : node.b + 1]
            out.append(node.a + np.flatnonzero(inner <= 0.0))
        elif isinstance(node, stl.Atom):
            out.append(np.zeros(1, dtype=np.int64))
        else:
            for child in node.subformulas():
                visit(child)

    visit(formula)
    return out


@dataclass(frozen=True)
class _State:
    """The per-step violations of one trajectory."""

    ck: NDArray[np.bool_]  # [T+1]: CK(Y, t); entry 0 is False
    rho: float  # exact robustness of the formula
    blamed: NDArray[np.bool_]  # [T+1]: times blamed by a violated part of the formula

    @property
    def n_ck(self) -> int:
        return int(self.ck.sum())

    @property
    def success(self) -> bool:
        return self.n_ck == 0 and self.rho > 0.0

    def improved_by(self, new: _State) -> bool:
        """Whether ``new`` has fewer violations and breaks nothing that held here."""
        if new.n_ck > self.n_ck or (self.rho > 0.0 and new.rho <= 0.0):
            return False
        return new.n_ck < self.n_ck or (self.rho <= 0.0 and new.rho > self.rho)


def _state(traj: FloatArray, task: TspTask) -> _State:
    steps = np.hypot(*np.diff(traj[:, :2], axis=0).T)
    turns = np.abs(wrap_angle(np.diff(traj[:, 2])))
    swept = swept_check(traj, task.obstacles, task.arena, task.robot_radius)
    ck = np.zeros(len(traj), dtype=bool)
    ck[1:] = (
        (swept.segment_clearance <= 0.0)
        | (steps > task.d_max + LIMIT_TOLERANCE)
        | (turns > task.dpsi_max + LIMIT_TOLERANCE)
    )
    signals = stl.predicate_signals(traj, task.regions)
    rho = float(stl.robustness(task.formula, signals))
    blamed = np.zeros(len(traj), dtype=bool)
    if rho <= 0.0:
        for times in _blamed_times(task.formula, signals):
            blamed[times] = True
    return _State(ck=ck, rho=rho, blamed=blamed)


# --------------------------------------------------------------------------------------------
# One repair


def _project_headings(
    desired: FloatArray, start: float, end: float | None, limit: float
) -> FloatArray | None:
    """Headings closest to ``desired`` step by step with every turn ``≤ limit``.

    ``start`` is the fixed heading before the first pose, ``end`` (if given) the fixed heading
    after the last. Greedy clamping inside the envelope from which ``end`` stays reachable is
    feasible whenever any solution is; ``None`` when none is.
    """
    n = len(desired)
    limit = limit * (1.0 - 1e-12)
    prev = float(start)
    end_u = None if end is None else prev + float(wrap_angle(end - prev))
    if end_u is not None and abs(end_u - prev) > (n + 1) * limit:
        return None
    out = np.empty(n)
    for i in range(n):
        target = prev + float(wrap_angle(desired[i] - prev))
        lo, hi = prev - limit, prev + limit
        if end_u is not None:
            remaining = (n - i) * limit
            lo, hi = max(lo, end_u - remaining), min(hi, end_u + remaining)
        prev = min(max(target, lo), hi)
        out[i] = prev
    return wrap_angle(out)


def _smoothing_spline(
    points: FloatArray, root: FloatArray, end: FloatArray | None, weight: float
) -> FloatArray:
    """Discrete smoothing spline of branches ``[L, n, 2]`` with fixed ends.

    Each branch ``b`` becomes ``argmin_x Σ‖x − b‖² + weight·Σ‖Δ²x‖²``, where the second
    differences run over the chain root, ``x``, end (when given).
    """
    n = points.shape[-2]
    total = n + 1 + (0 if end is None else 1)
    if total < 3:
        return points
    d2 = np.zeros((total - 2, total))
    idx = np.arange(total - 2)
    d2[idx, idx], d2[idx, idx + 1], d2[idx, idx + 2] = 1.0, -2.0, 1.0
    d_free = d2[:, 1 : 1 + n]
    fixed = np.concatenate([root[None]] + ([end[None]] if end is not None else []))
    d_fixed = np.concatenate([d2[:, :1], d2[:, 1 + n :]], axis=1)
    lhs = np.eye(n) + weight * d_free.T @ d_free
    gain = np.linalg.inv(lhs)
    offset = -weight * gain @ d_free.T @ (d_fixed @ fixed)
    return np.einsum("ij,ljk->lik", gain, points) + offset


class _Repairer:
    """Grows trees and scores branches for one trajectory (the task is fixed)."""

    def __init__(
        self, nominal: FloatArray, task: TspTask, rng: np.random.Generator, config: TspConfig
    ) -> None:
        self.nominal = nominal
        self.task = task
        self.rng = rng
        self.cfg = config
        self.step_cap = task.d_max * (1.0 - 1e-9)
        self.clear = task.robot_radius + config.clearance_margin
        self.region_names = tuple(sorted(task.regions))

    # edge checks -------------------------------------------------------------------------
    def _edges_ok(self, starts: FloatArray, ends: FloatArray) -> NDArray[np.bool_]:
        """Step length, swept obstacle clearance and wall clearance of edges ``[N, 2]``."""
        step_ok = np.hypot(*(ends - starts).T) <= self.step_cap
        wall_ok = self.task.arena.signed_distance(ends) > self.clear
        ok = step_ok & wall_ok
        if ok.any() and len(self.task.obstacles):
            idx = np.flatnonzero(ok)
            seg = self.task.obstacles.segment_clearance(starts[idx], ends[idx])
            ok[idx] = seg > self.clear
        return ok

    def _branch_ok(self, root: FloatArray, pts: FloatArray, end: FloatArray | None) -> bool:
        chain = np.concatenate([root[None], pts] + ([end[None]] if end is not None else []))
        return bool(self._edges_ok(chain[:-1], chain[1:]).all())

    # tree --------------------------------------------------------------------------------
    def _grow(self, root: FloatArray, anchors: FloatArray, end: FloatArray | None) -> FloatArray:
        """Branches ``[L, n, 2]`` of depth ``n = len(anchors)`` that reach ``end`` feasibly."""
        cfg, rng = self.cfg, self.rng
        n = len(anchors)
        cap = self.step_cap
        capacity = cfg.M * n + 1
        pos = np.empty((capacity, 2))
        depth = np.empty(capacity, dtype=np.int64)
        parent = np.empty(capacity, dtype=np.int64)
        pos[0], depth[0], parent[0] = root, 0, -1
        size = 1
        pts = np.concatenate([root[None], anchors] + ([end[None]] if end is not None else []))
        arena_lo = np.array([self.task.arena.x_min, self.task.arena.y_min])
        arena_hi = np.array([self.task.arena.x_max, self.task.arena.y_max])
        # A prediction may leave the arena altogether; the sampling box never does.
        pts = np.clip(pts, arena_lo, arena_hi)
        lo = np.maximum(pts.min(axis=0) - cfg.box_margin, arena_lo)
        hi = np.minimum(pts.max(axis=0) + cfg.box_margin, arena_hi)
        drawn = 0
        while drawn < cfg.M:
            b = min(cfg.batch, cfg.M - drawn)
            drawn += b
            biased = rng.random(b) < cfg.beta
            want = rng.integers(1, n + 1, size=b)  # depth a biased target asks for
            q = np.where(
                biased[:, None],
                anchors[want - 1] + rng.normal(0.0, cfg.anchor_std, size=(b, 2)),
                rng.uniform(lo, hi, size=(b, 2)),
            )
            d = depth[:size]
            max_open = min(int(d.max()), n - 1)
            # Biased targets extend a node one level above their anchor (or the deepest open
            # level when that one is still empty); uniform ones any node that can still grow.
            level = np.minimum(want - 1, max_open)
            allowed = np.where(biased[:, None], d[None, :] == level[:, None], d[None, :] < n)
            dist = np.hypot(
                q[:, None, 0] - pos[None, :size, 0], q[:, None, 1] - pos[None, :size, 1]
            )
            near = np.where(allowed, dist, np.inf).argmin(axis=1)
            delta = q - pos[near]
            length = np.hypot(*delta.T)
            scale = np.minimum(1.0, cap / np.maximum(length, 1e-12))
            new = pos[near] + delta * scale[:, None]
            new_depth = depth[near] + 1
            ok = self._edges_ok(pos[near], new)
            if end is not None:  # the fixed pose after the window must stay reachable
                ok &= np.hypot(*(end - new).T) <= (n + 1 - new_depth) * cap
            # Each new node is then continued greedily towards the following anchors
            # (RRT-Connect style) until an edge fails or the branch is complete.
            while True:
                keep = np.flatnonzero(ok)
                m = len(keep)
                pos[size : size + m] = new[keep]
                depth[size : size + m] = new_depth[keep]
                parent[size : size + m] = near[keep]
                near = np.arange(size, size + m)[new_depth[keep] < n]
                size += m
                if not len(near):
                    break
                q = anchors[depth[near]] + rng.normal(0.0, cfg.connect_std, size=(len(near), 2))
                delta = q - pos[near]
                length = np.hypot(*delta.T)
                new = pos[near] + delta * np.minimum(1.0, cap / np.maximum(length, 1e-12))[:, None]
                new_depth = depth[near] + 1
                ok = self._edges_ok(pos[near], new)
                if end is not None:
                    ok &= np.hypot(*(end - new).T) <= (n + 1 - new_depth) * cap
        leaves = np.flatnonzero(depth[:size] == n)
        if end is not None and len(leaves):
            leaves = leaves[self._edges_ok(pos[leaves], np.broadcast_to(end, (len(leaves), 2)))]
        branches = np.empty((len(leaves), n, 2))
        node = leaves
        for level in range(n - 1, -1, -1):
            branches[:, level] = pos[node]
            node = parent[node]
        return branches

    # cost --------------------------------------------------------------------------------
    def _cost(
        self,
        branches: FloatArray,
        current: FloatArray,
        first: int,
        root: FloatArray,
        end: FloatArray | None,
    ) -> FloatArray:
        """Eq. (14) for each branch ``[L, n, 2]`` replacing poses ``first..first+n−1``."""
        cfg = self.cfg
        n = branches.shape[1]
        anchors = self.nominal[first : first + n, :2]
        track = ((branches - anchors) ** 2).sum(axis=(1, 2))
        ends = [np.broadcast_to(root, (len(branches), 1, 2)), branches]
        if end is not None:
            ends.append(np.broadcast_to(end, (len(branches), 1, 2)))
        chain = np.concatenate(ends, axis=1)
        kappa2 = ((chain[:, 2:] - 2.0 * chain[:, 1:-1] + chain[:, :-2]) ** 2).sum(axis=(1, 2))
        spliced = np.broadcast_to(current[:, :2], (len(branches), *current[:, :2].shape)).copy()
        spliced[:, first : first + n] = branches
        sig = stl.predicate_signals(spliced, self.task.regions)
        with torch.no_grad():
            rho = stl_torch.robustness(
                self.task.formula, {r: torch.from_numpy(s) for r, s in sig.items()}, k=cfg.k
            ).numpy()
        return cfg.lambda1 * track + cfg.lambda2 * kappa2 - cfg.lambda3 * rho

    def attempt(self, current: FloatArray, first: int, last: int) -> FloatArray | None:
        """A repaired copy of ``current`` with poses ``first..last`` replanned, or None."""
        horizon = len(current) - 1
        root = current[first - 1, :2]
        end = current[last + 1, :2] if last < horizon else None
        anchors = self.nominal[first : last + 1, :2]
        branches = self._grow(root, anchors, end)
        nominal_seg = current[first : last + 1, :2]
        if self._branch_ok(root, nominal_seg, end):
            branches = np.concatenate([nominal_seg[None], branches])
        if not len(branches):
            return None
        if self.cfg.smoothing > 0.0:  # smoothed branches compete too, where they are feasible
            smooth = _smoothing_spline(branches, root, end, self.cfg.smoothing)
            chains = [np.broadcast_to(root, (len(smooth), 1, 2)), smooth]
            if end is not None:
                chains.append(np.broadcast_to(end, (len(smooth), 1, 2)))
            chain = np.concatenate(chains, axis=1)
            ok = self._edges_ok(chain[:, :-1].reshape(-1, 2), chain[:, 1:].reshape(-1, 2))
            ok = ok.reshape(len(smooth), -1).all(axis=1)
            branches = np.concatenate([branches, smooth[ok]])
        cost = self._cost(branches, current, first, root, end)
        chosen = branches[int(cost.argmin())]
        end_yaw = float(current[last + 1, 2]) if last < horizon else None
        yaw = _project_headings(
            self.nominal[first : last + 1, 2],
            float(current[first - 1, 2]),
            end_yaw,
            self.task.dpsi_max,
        )
        if yaw is None:
            return None
        out = current.copy()
        out[first : last + 1, :2] = chosen
        out[first : last + 1, 2] = yaw
        return out


# --------------------------------------------------------------------------------------------
# Public entry point


def _as_task(task: TspTask | Any) -> TspTask:
    if isinstance(task, TspTask):
        return task
    needed = ("formula", "regions", "obstacles", "arena", "d_max", "dpsi_max", "robot_radius")
    missing = [n for n in needed if not hasattr(task, n)]
    if missing:
        raise TypeError(
            f"repair needs a TspTask or an episode; {type(task).__name__} lacks {missing}"
        )
    return TspTask.from_episode(task)


def repair(
    trajectory: ArrayLike,
    task: TspTask | Any,
    rng: np.random.Generator,
    config: TspConfig | None = None,
) -> TspResult:
    """Repair a predicted trajectory ``[T+1, 3]`` (pose 0 = start) with TSP.

    ``task`` is a :class:`TspTask` or an episode (:class:`schemas.episode.Episode`). Every
    random choice comes from ``rng``. A trajectory that already succeeds is returned as is.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    cfg = TspConfig() if config is None else config
    if not isinstance(cfg, TspConfig):
        raise TypeError(f"config must be a TspConfig, got {type(cfg).__name__}")
    tsk = _as_task(task)
    nominal = np.array(trajectory, dtype=np.float64)
    if nominal.ndim != 2 or nominal.shape[1] != 3 or len(nominal) < 2:
        raise ValueError(f"trajectory must have shape [T+1, 3] with T >= 1, got {nominal.shape}")
    if not np.all(np.isfinite(nominal)):
        raise ValueError("trajectory contains non-finite values")
    horizon = len(nominal) - 1
    if tsk.formula.horizon > horizon:
        raise ValueError(
            f"formula looks at t={tsk.formula.horizon} but the trajectory has {len(nominal)} poses"
        )
    current = nominal.copy()
    state = _state(current, tsk)
    triggered = 0
    repaired: list[tuple[int, int]] = []
    if not state.success:
        repairer = _Repairer(nominal, tsk, rng, cfg)
        # Algorithm 1 is one sweep over t; further sweeps retry what is left with fresh
        # samples until the budget of max_repairs trees is spent.
        while triggered < cfg.max_repairs and not state.success:
            t = 1
            while t <= horizon and triggered < cfg.max_repairs and not state.success:
                last = min(t + cfg.H, horizon)
                if state.ck[t] or state.blamed[t : last + 1].any():
                    triggered += 1
                    candidate = repairer.attempt(current, t, last)
                    if candidate is not None:
                        new_state = _state(candidate, tsk)
                        if state.improved_by(new_state):
                            current, state = candidate, new_state
                            repaired.append((t, last))
                t += 1
    disp = np.hypot(*(current[:, :2] - nominal[:, :2]).T)
    return TspResult(
        trajectory=current,
        triggered=triggered,
        repaired=tuple(repaired),
        mean_displacement=float(disp.mean()),
        max_displacement=float(disp.max()),
    )


__all__: Sequence[str] = ("TspConfig", "TspResult", "TspTask", "repair")
