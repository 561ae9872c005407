"""Collision-free geometric legs for the expert planner: a clearance grid and OMPL.

The free space of a layout is the set of positions where the robot's footprint disc, grown by
a safety margin, touches no obstacle and stays inside the arena. :class:`ClearanceGrid`
samples the clearance on a regular grid once per layout, so that OMPL's state validity
checker is a table look-up; the look-up is made conservative with the grid's Lipschitz bound
(clearance changes by at most the distance moved). :class:`LegPlanner` plans one leg
(start → goal) with OMPL's RRT-Connect, shortens it with OMPL's path simplifier and checks
the result exactly with :func:`schemas.geometry.swept_check`.

OMPL draws its random numbers from a process-wide seed generator; every leg re-seeds it with
``ompl.util.RNG.setSeed`` before its planner is made, and planners stop on an exact solution
or an iteration count (never wall-clock time), so a leg depends only on its seed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from schemas.geometry import Arena, Obstacle, ObstacleField, swept_check

FloatArray = NDArray[np.float64]

#: Name recorded in certificates for paths planned here.
PLANNER_NAME = "ompl-rrtconnect"


@dataclass(frozen=True)
class ClearanceGrid:
    """Clearance (distance to the nearest obstacle or wall) sampled on a regular grid.

    ``values[i, j]`` is the clearance at ``(x_min + i·resolution, y_min + j·resolution)``,
    negative inside an obstacle or outside the arena and capped at ``cap`` far from both.
    """

    x_min: float  # world x of grid column 0
    y_min: float  # world y of grid row 0
    resolution: float  # grid spacing in metres
    cap: float  # clearances above this are stored as ``cap``
    values: FloatArray  # [nx, ny] clearance at the grid nodes

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.values.shape[0]), int(self.values.shape[1]))

    @property
    def slack(self) -> float:
        """Largest distance from any point of the grid's extent to its nearest node."""
        return self.resolution * math.sqrt(0.5)

    def nodes(self) -> FloatArray:
        """World coordinates of every node, ``[nx, ny, 2]``."""
        nx, ny = self.shape
        xs = self.x_min + self.resolution * np.arange(nx)
        ys = self.y_min + self.resolution * np.arange(ny)
        return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)

    def nearest_index(self, points: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """Indices ``(i, j)`` of the node nearest to each point (clipped to the grid)."""
        p = np.asarray(points, dtype=np.float64)
        nx, ny = self.shape
        i = np.clip(np.rint((p[..., 0] - self.x_min) / self.resolution), 0, nx - 1).astype(np.intp)
        j = np.clip(np.rint((p[..., 1] - self.y_min) / self.resolution), 0, ny - 1).astype(np.intp)
        return i, j

    def lower_bound(self, points: ArrayLike) -> FloatArray:
        """A guaranteed lower bound on the clearance at each point inside the grid's extent."""
        i, j = self.nearest_index(points)
        return self.values[i, j] - self.slack


def build_clearance_grid(
    arena: Arena,
    obstacles: Sequence[Obstacle],
    resolution: float = 0.05,
    cap: float = 2.0,
) -> ClearanceGrid:
    """Sample the clearance of a layout on a grid covering the arena.

    Each obstacle only updates the nodes of its bounding box grown by ``cap``, so the cost
    grows with the obstacles' area rather than with their count times the arena's.
    """
    if not resolution > 0 or not cap > 0:
        raise ValueError(f"resolution and cap must be positive, got {resolution}, {cap}")
    nx = int(math.floor((arena.x_max - arena.x_min) / resolution + 1e-9)) + 1
    ny = int(math.floor((arena.y_max - arena.y_min) / resolution + 1e-9)) + 1
    grid = ClearanceGrid(arena.x_min, arena.y_min, resolution, cap, np.zeros((nx, ny)))
    nodes = grid.nodes()
    values = np.minimum(arena.signed_distance(nodes), cap)
    for ob in obstacles:
        poly = ob.polygon
        lo = np.floor((poly.min(axis=0) - cap - (arena.x_min, arena.y_min)) / resolution)
        hi = np.ceil((poly.max(axis=0) + cap - (arena.x_min, arena.y_min)) / resolution)
        i0, j0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
        i1, j1 = min(int(hi[0]) + 1, nx), min(int(hi[1]) + 1, ny)
        if i0 >= i1 or j0 >= j1:
            continue
        window = nodes[i0:i1, j0:j1]
        clearance = -ob.signed_distance(window)
        np.minimum(values[i0:i1, j0:j1], clearance, out=values[i0:i1, j0:j1])
    return ClearanceGrid(arena.x_min, arena.y_min, resolution, cap, values)


@dataclass(frozen=True)
class Leg:
    """A collision-free polyline from a start point to a goal point."""

    waypoints: FloatArray  # [K, 2], first = start, last = goal
    length: float  # metres along the polyline
    min_clearance: float  # exact swept clearance of the footprint disc (metres beyond radius)

    def reversed(self) -> Leg:
        """The same leg driven the other way."""
        return Leg(self.waypoints[::-1].copy(), self.length, self.min_clearance)


@dataclass
class LegStats:
    """Counters accumulated by a :class:`LegPlanner`."""

    legs: int = 0  # legs requested
    failures: int = 0  # legs with no valid path
    attempts: int = 0  # OMPL planner runs
    iterations: int = 0  # planner iterations over all runs
    validity_checks: int = 0  # state validity checks over all runs


def _ompl_seed(seed: int) -> int:
    """OMPL seeds are positive 32-bit integers."""
    return int(seed) % 0x7FFFFFFE + 1


class LegPlanner:
    """Plans collision-free legs in one layout's free space with OMPL.

    A state is valid when the grid's clearance lower bound exceeds the robot radius plus
    ``margin`` plus half of OMPL's motion-checking step (the largest gap between the states
    checked along a motion), so every straight motion OMPL accepts keeps at least ``margin``
    of exact clearance. Results are still checked exactly before they are returned.
    """

    def __init__(
        self,
        arena: Arena,
        obstacles: ObstacleField | Sequence[Obstacle],
        grid: ClearanceGrid,
        robot_radius: float,
        margin: float,
        *,
        max_iterations: int = 20000,
        attempts: int = 2,
    ) -> None:
        from ompl import base as ob  # OMPL is the [gen] extra; `datagen --help` imports this module
        from ompl import util as ou

        if robot_radius <= 0 or margin < 0:
            raise ValueError(
                f"robot radius must be > 0 and margin >= 0, got {robot_radius}, {margin}"
            )
        if max_iterations < 1 or attempts < 1:
            raise ValueError("max_iterations and attempts must be at least 1")
        self.arena = arena
        self.field = obstacles if isinstance(obstacles, ObstacleField) else ObstacleField(obstacles)
        self.grid = grid
        self.robot_radius = float(robot_radius)
        self.margin = float(margin)
        self.max_iterations = int(max_iterations)
        self.attempts = int(attempts)
        self.stats = LegStats()
        self._ou = ou
        self._ob = ob
        # OMPL logs every planner run at its default level; keep warnings and errors only.
        if ou.getLogLevel().value < ou.LOG_WARN.value:
            ou.setLogLevel(ou.LOG_WARN)

        step = grid.resolution
        self.threshold = self.robot_radius + self.margin + grid.slack + 0.5 * step
        self._free = grid.values >= self.threshold
        free, x0, y0, inv = self._free, grid.x_min, grid.y_min, 1.0 / grid.resolution
        nx, ny = grid.shape
        stats = self.stats

        def is_valid(state: object) -> bool:
            stats.validity_checks += 1
            i = int((state[0] - x0) * inv + 0.5)  # type: ignore[index]
            j = int((state[1] - y0) * inv + 0.5)  # type: ignore[index]
            return 0 <= i < nx and 0 <= j < ny and bool(free[i, j])

        space = ob.RealVectorStateSpace(2)
        bounds = ob.RealVectorBounds(2)
        bounds.setLow(0, arena.x_min)
        bounds.setHigh(0, arena.x_max)
        bounds.setLow(1, arena.y_min)
        bounds.setHigh(1, arena.y_max)
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)
        si.setStateValidityChecker(is_valid)
        si.setStateValidityCheckingResolution(step / space.getMaximumExtent())
        si.setup()
        self._space = space
        self._si = si
        self._is_valid = is_valid

    def is_free(self, point: ArrayLike) -> bool:
        """Whether the planner accepts ``point`` as a state (footprint clear with margin)."""
        p = np.asarray(point, dtype=np.float64)
        i, j = self.grid.nearest_index(p[:2])
        inside = (
            self.arena.x_min <= p[0] <= self.arena.x_max
            and self.arena.y_min <= p[1] <= self.arena.y_max
        )
        return bool(inside and self._free[int(i), int(j)])

    def _seed(self, seed: int) -> None:
        ou = self._ou
        level = ou.getLogLevel()
        # Re-seeding after earlier planners ran logs an error although the generator is reset
        # deterministically; silence it for this call only.
        ou.setLogLevel(ou.LOG_NONE)
        try:
            ou.RNG.setSeed(_ompl_seed(seed))
        finally:
            ou.setLogLevel(level)

    def _solve_once(self, start: FloatArray, goal: FloatArray) -> FloatArray | None:
        from ompl import geometric as og  # OMPL is the [gen] extra, as above

        ob, si = self._ob, self._si
        s = si.allocState()
        g = si.allocState()
        s[0], s[1] = float(start[0]), float(start[1])
        g[0], g[1] = float(goal[0]), float(goal[1])
        pdef = ob.ProblemDefinition(si)
        pdef.setStartAndGoalStates(s, g, 1e-9)
        planner = og.RRTConnect(si)
        planner.setProblemDefinition(pdef)
        planner.setup()
        count = [0]
        cap = self.max_iterations

        def out_of_iterations() -> bool:
            count[0] += 1
            return count[0] > cap

        ptc = ob.plannerOrTerminationCondition(
            ob.exactSolnPlannerTerminationCondition(pdef),
            ob.PlannerTerminationCondition(out_of_iterations),
        )
        planner.solve(ptc)
        self.stats.attempts += 1
        self.stats.iterations += count[0]
        if not pdef.hasExactSolution():
            return None
        path = pdef.getSolutionPath()
        og.PathSimplifier(si).simplifyMax(path)
        n = path.getStateCount()
        pts = np.array([[path.getState(k)[0], path.getState(k)[1]] for k in range(n)])
        pts[0], pts[-1] = start, goal
        return _drop_duplicates(pts)

    def plan(self, start: ArrayLike, goal: ArrayLike, seed: int) -> Leg | None:
        """The shortest of ``attempts`` simplified OMPL paths from ``start`` to ``goal``.

        None when the start or goal is not free, or no attempt finds a path whose exact swept
        clearance is positive.
        """
        a = np.asarray(start, dtype=np.float64)[:2]
        b = np.asarray(goal, dtype=np.float64)[:2]
        self.stats.legs += 1
        if np.array_equal(a, b):
            return Leg(np.stack([a, b]), 0.0, float("inf"))
        if not (self.is_free(a) and self.is_free(b)):
            self.stats.failures += 1
            return None
        self._seed(seed)
        best: Leg | None = None
        for _ in range(self.attempts):
            pts = self._solve_once(a, b)
            if pts is None:
                continue
            check = swept_check(pts, self.field, self.arena, self.robot_radius)
            if not check.collision_free:
                continue
            length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
            if best is None or length < best.length:
                best = Leg(pts, length, check.min_clearance)
        if best is None:
            self.stats.failures += 1
        return best


def _drop_duplicates(pts: FloatArray) -> FloatArray:
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > 1e-9
    keep[-1] = True
    out = pts[keep]
    return out if len(out) >= 2 else np.stack([pts[0], pts[-1]])
