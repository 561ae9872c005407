"""Certificates of trajectories: the exact checks behind expert certification and success.

One function, :func:`certify`, scores a trajectory against a task with the exact STL monitor
(:mod:`schemas.stl`) and the swept footprint check (:mod:`schemas.geometry`). The corpus stores
only experts whose certificate passes with a robustness margin; a predicted
trajectory succeeds iff its certificate has ``stl_ok``, ``collision_free`` and ``feasible``
(the paper's success, made exact).

:func:`certify_authors` applies the looser criteria of the S-MSP authors' released test
script, so that figures can be read against the paper's: the same exact robustness, but
obstacles and arena walls tested at the waypoints only (the robot as a point, the arena shrunk
by :data:`AUTHORS_ARENA_INSET`), and fixed step and turn tolerances instead of the task's.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from schemas import stl
from schemas.geometry import (
    Arena,
    Obstacle,
    ObstacleField,
    Region,
    swept_check,
    wrap_angle,
)

#: Smallest exact robustness with which an expert trajectory is stored.
MIN_EXPERT_ROBUSTNESS = 0.1
#: Slack on the kinematic limits that absorbs float rounding of stored poses.
LIMIT_TOLERANCE = 1e-9

# The authors' released test script (``baseline/test.py`` of the S-MSP code) accepts a step of
# up to 1.65 m and a heading change of up to 0.75 rad whatever the task's limits (ours are
# 1.5 m and 0.6 rad by default), and bounds the arena at ±9.5 m for a 20 m arena: 0.5 m inside
# the walls. These are fixed tolerances of that script, not task parameters.
#: Largest step length the authors' criteria accept, metres.
AUTHORS_MAX_STEP = 1.65
#: Largest heading change per step the authors' criteria accept, radians.
AUTHORS_MAX_TURN = 0.75
#: How far inside the arena walls the authors' criteria keep the waypoints, metres.
AUTHORS_ARENA_INSET = 0.5


@dataclass(frozen=True)
class Certificate:
    """What the exact monitors say about one trajectory (the ``/expert/certificate`` message)."""

    robustness: float  # exact STL robustness ρ(φ, x, 0)
    min_clearance: float  # min over segments of distance to obstacles/walls minus robot radius
    max_step: float  # largest ‖p_t − p_{t−1}‖ in metres
    max_turn: float  # largest |wrap(ψ_t − ψ_{t−1})| in radians
    stl_ok: bool  # robustness > 0
    collision_free: bool  # the swept footprint disc never touches an obstacle, stays in the arena
    feasible: bool  # every step within d_max and every turn within dpsi_max
    planner: str = ""  # name of the planner that produced the trajectory ("" if none)
    plan_time_s: float = 0.0  # planning wall time in seconds (informative, not part of the check)

    @property
    def success(self) -> bool:
        """The strict success criterion: all three checks hold."""
        return self.stl_ok and self.collision_free and self.feasible

    def expert_ok(self, min_robustness: float = MIN_EXPERT_ROBUSTNESS) -> bool:
        """Whether an expert with this certificate may be stored (with a robustness margin)."""
        return self.success and self.robustness >= min_robustness


def step_limits(trajectory: ArrayLike) -> tuple[float, float]:
    """``(max_step, max_turn)`` of a pose sequence ``[T+1, 3]``."""
    traj = np.asarray(trajectory, dtype=np.float64)
    if len(traj) < 2:
        return 0.0, 0.0
    steps = np.hypot(*np.diff(traj[:, :2], axis=0).T)
    turns = np.abs(wrap_angle(np.diff(traj[:, 2])))
    return float(steps.max()), float(turns.max())


def _checked_trajectory(trajectory: ArrayLike) -> np.ndarray:
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != 3 or len(traj) < 1:
        raise ValueError(f"trajectory must have shape [T+1, 3], got {traj.shape}")
    if not np.all(np.isfinite(traj)):
        raise ValueError("trajectory contains non-finite values")
    return traj


def _check_horizon(phi: object, traj: np.ndarray) -> None:
    horizon = phi.horizon  # type: ignore[attr-defined]
    if horizon >= len(traj):
        raise ValueError(f"formula looks at t={horizon} but the trajectory has {len(traj)} poses")


def _robustness(
    traj: np.ndarray, formula: object, regions: Mapping[str, Region] | Iterable[Region]
) -> float:
    """Exact robustness of ``formula`` (a Formula or its text) over a checked trajectory."""
    phi = stl.parse(formula, regions=None) if isinstance(formula, str) else formula
    _check_horizon(phi, traj)
    return float(stl.robustness(phi, stl.predicate_signals(traj, regions)))


def certify(
    trajectory: ArrayLike,
    formula: object,
    regions: Mapping[str, Region] | Iterable[Region],
    obstacles: ObstacleField | Sequence[Obstacle],
    arena: Arena,
    *,
    d_max: float,
    dpsi_max: float,
    robot_radius: float,
    planner: str = "",
    plan_time_s: float = 0.0,
) -> Certificate:
    """Check a pose sequence ``[T+1, 3]`` (pose 0 = start) against a task.

    ``formula`` is a :class:`schemas.stl.Formula` or its text.
    """
    traj = _checked_trajectory(trajectory)
    rho = _robustness(traj, formula, regions)
    swept = swept_check(traj, obstacles, arena, robot_radius)
    max_step, max_turn = step_limits(traj)
    feasible = max_step <= d_max + LIMIT_TOLERANCE and max_turn <= dpsi_max + LIMIT_TOLERANCE
    return Certificate(
        robustness=rho,
        min_clearance=swept.min_clearance,
        max_step=max_step,
        max_turn=max_turn,
        stl_ok=rho > 0.0,
        collision_free=swept.collision_free,
        feasible=feasible,
        planner=planner,
        plan_time_s=float(plan_time_s),
    )


@dataclass(frozen=True)
class AuthorsCertificate:
    """What the authors' test-script criteria say about one trajectory (``success_authors``).

    Obstacles and walls are tested at the waypoints only: a straight segment between two
    clear waypoints may cut through a rack, and the footprint radius is ignored.
    """

    robustness: float  # exact STL robustness ρ(φ, x, 0), as in Certificate
    min_wall_margin: float  # min over waypoints of the distance inside the inset arena (< 0: out)
    max_step: float  # largest ‖p_t − p_{t−1}‖ in metres
    max_turn: float  # largest |wrap(ψ_t − ψ_{t−1})| in radians
    stl_ok: bool  # robustness > 0
    collision_free: bool  # no waypoint in (or on) an obstacle polygon, all in the inset arena
    feasible: bool  # every step ≤ AUTHORS_MAX_STEP and every turn ≤ AUTHORS_MAX_TURN

    @property
    def success(self) -> bool:
        """The authors' success criterion: all three checks hold."""
        return self.stl_ok and self.collision_free and self.feasible


def waypoints_clear(
    trajectory: ArrayLike,
    obstacles: ObstacleField | Sequence[Obstacle],
    arena: Arena,
    inset: float = AUTHORS_ARENA_INSET,
) -> tuple[bool, float]:
    """Whether every waypoint of ``[K, 2+]`` lies outside every obstacle polygon and inside
    the arena shrunk by ``inset`` on each side; with the smallest margin to the inset walls.

    Waypoints are points (no footprint radius). Shapes are closed: a waypoint on an
    obstacle's boundary collides, one on an inset wall is inside.
    """
    pts = np.asarray(trajectory, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] < 1 or pts.shape[1] < 2:
        raise ValueError(f"waypoints must have shape [K, 2] or [K, 3], got {pts.shape}")
    if not 0.0 <= inset < min(arena.size) / 2.0:
        raise ValueError(f"arena inset must be in [0, {min(arena.size) / 2.0}), got {inset}")
    xy = pts[:, :2]
    field_ = obstacles if isinstance(obstacles, ObstacleField) else ObstacleField(obstacles)
    hit = bool(np.any(field_.clearance(xy) <= 0.0))
    margin = float(arena.signed_distance(xy).min()) - inset
    return (not hit) and margin >= 0.0, margin


def certify_authors(
    trajectory: ArrayLike,
    formula: object,
    regions: Mapping[str, Region] | Iterable[Region],
    obstacles: ObstacleField | Sequence[Obstacle],
    arena: Arena,
    *,
    strict: Certificate | None = None,
) -> AuthorsCertificate:
    """Check a pose sequence ``[T+1, 3]`` with the authors' test-script criteria.

    Success iff the exact robustness is positive, every waypoint (a point, no radius) lies
    outside every obstacle polygon and at least :data:`AUTHORS_ARENA_INSET` inside the arena
    walls, every step is at most :data:`AUTHORS_MAX_STEP` and every heading change at most
    :data:`AUTHORS_MAX_TURN`. ``formula`` is a :class:`schemas.stl.Formula` or its text.
    ``strict``, the :func:`certify` certificate of the same trajectory and task, lends its
    robustness and step limits instead of computing them again.
    """
    traj = _checked_trajectory(trajectory)
    if strict is None:
        rho = _robustness(traj, formula, regions)
        max_step, max_turn = step_limits(traj)
    else:
        rho, max_step, max_turn = strict.robustness, strict.max_step, strict.max_turn
    clear, margin = waypoints_clear(traj, obstacles, arena)
    return AuthorsCertificate(
        robustness=rho,
        min_wall_margin=margin,
        max_step=max_step,
        max_turn=max_turn,
        stl_ok=rho > 0.0,
        collision_free=clear,
        feasible=max_step <= AUTHORS_MAX_STEP + LIMIT_TOLERANCE
        and max_turn <= AUTHORS_MAX_TURN + LIMIT_TOLERANCE,
    )
