"""Certificates of trajectories: the exact checks behind expert certification and success.

One function, :func:`certify`, scores a trajectory against a task with the exact STL monitor
(:mod:`schemas.stl`) and the swept footprint check (:mod:`schemas.geometry`). The corpus stores
only experts whose certificate passes with a robustness margin (DESIGN §5); a predicted
trajectory succeeds iff its certificate has ``stl_ok``, ``collision_free`` and ``feasible``
(DESIGN §6).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from schemas.geometry import Arena, Obstacle, ObstacleField, Region, swept_check, wrap_angle

#: Smallest exact robustness with which an expert trajectory is stored (DESIGN §5).
MIN_EXPERT_ROBUSTNESS = 0.1
#: Slack on the kinematic limits that absorbs float rounding of stored poses.
LIMIT_TOLERANCE = 1e-9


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
        """The paper's success criterion (DESIGN §6)."""
        return self.stl_ok and self.collision_free and self.feasible

    def expert_ok(self, min_robustness: float = MIN_EXPERT_ROBUSTNESS) -> bool:
        """Whether an expert with this certificate may be stored (DESIGN §5)."""
        return self.success and self.robustness >= min_robustness


def step_limits(trajectory: ArrayLike) -> tuple[float, float]:
    """``(max_step, max_turn)`` of a pose sequence ``[T+1, 3]``."""
    traj = np.asarray(trajectory, dtype=np.float64)
    if len(traj) < 2:
        return 0.0, 0.0
    steps = np.hypot(*np.diff(traj[:, :2], axis=0).T)
    turns = np.abs(wrap_angle(np.diff(traj[:, 2])))
    return float(steps.max()), float(turns.max())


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
    from schemas import stl

    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != 3 or len(traj) < 1:
        raise ValueError(f"trajectory must have shape [T+1, 3], got {traj.shape}")
    if not np.all(np.isfinite(traj)):
        raise ValueError("trajectory contains non-finite values")
    phi = stl.parse(formula, regions=None) if isinstance(formula, str) else formula
    if phi.horizon >= len(traj):  # type: ignore[attr-defined]
        raise ValueError(
            f"formula looks at t={phi.horizon} but the trajectory has {len(traj)} poses"  # type: ignore[attr-defined]
        )
    signals = stl.predicate_signals(traj, regions)
    rho = float(stl.robustness(phi, signals))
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
