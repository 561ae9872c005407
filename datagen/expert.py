"""The certified expert planner: STL-aware scheduling on top of OMPL legs.

:func:`plan_expert` turns a task (formula, start pose, limits) in a layout into a trajectory of
``T+1`` poses, or a rejection with a reason:

1. *Alternatives.* The formula's top-level and/or over temporal terms is expanded into its
   disjunctive normal form, and so is each term's Boolean χ; an alternative is a set of
   requirements "F[a,b] in zones S" / "G[a,b] in zones S" (S a conjunction of zones). Each
   alternative implies the formula, so satisfying any one with a margin is enough.
2. *Targets.* Each zone set gets one target point: the free point deepest inside all its zones
   (F's robustness is the depth of the deepest visit, G's the shallowest pose of the dwell).
3. *Schedules.* For every order of an alternative's visits the earliest feasible times are
   computed from the exact step counts of the OMPL legs between targets (a leg is driven at
   ``speed_fraction · d_max`` per step, turning in place by at most ``turn_fraction · δ_max``
   per step: :mod:`datagen.motion`); F visits happen at ``max(a, arrival)``, G visits dwell
   through ``[a, b]``. The schedule kept is the one with the largest minimum slack before a
   deadline.
4. *Trajectory.* The chosen schedule is time-parameterised at dt = 1 s, certified with
   :func:`schemas.certify.certify` and accepted only if ``certificate.expert_ok()``.

*Clearance.* Legs keep ``preferred_clearance`` beyond the robot radius wherever the free
space allows it: OMPL plans in the free space of that clearance, with a cone around start and
target points that sit closer to obstacles (a zone may lie next to a rack), so only the
approach to such a point keeps less. Where that space does not connect a leg's ends (a grid
connectivity check, no OMPL run), the lower ``clearance_fallbacks`` are tried, then the
clearance margin alone. A task that misses a deadline or the certificate with these legs is
planned again with margin-only legs and, if they succeed, with the lower levels first, so
the preferred clearance never costs an accepted task. The certificate is the same for all.

Geometric legs between zone targets depend only on the layout and are cached per layout;
legs from the start pose are seeded from the task's seed, so a trajectory depends only on
(layout, task, seed, config).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
import time
import zlib
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from datagen.motion import LegMotion, drive, leg_motion, travel_steps
from datagen.roadmap import (
    PLANNER_NAME,
    ClearanceGrid,
    Leg,
    LegPlanner,
    LegStats,
    build_clearance_grid,
)
from datagen.templates import TaskSpec
from schemas import stl
from schemas.certify import MIN_EXPERT_ROBUSTNESS, Certificate, certify
from schemas.errors import ConfigError
from schemas.geometry import ObstacleField, Region, wrap_angle

FloatArray = NDArray[np.float64]

#: Name recorded in the certificates of expert trajectories.
EXPERT_PLANNER = f"{PLANNER_NAME}+stl-schedule"
_START = "start"
# Clearance (m) a leg must gain per metre travelled from a start or target point that sits
# closer to obstacles than the preferred clearance: 0.5 lets it leave a rack face at 30° or
# more instead of first stepping sideways, which would cost turning steps.
_ESCAPE_SLOPE = 0.5


@dataclass(frozen=True)
class ExpertConfig:
    """Tuning of the expert planner (the defaults build the published corpus)."""

    grid_resolution: float = 0.05  # clearance grid spacing (m)
    clearance_margin: float = 0.05  # clearance kept beyond the robot radius on planned paths (m)
    target_margin: float = 0.15  # extra clearance of zone target points beyond paths' (m)
    speed_fraction: float = 0.8  # steps are at most this fraction of d_max
    turn_fraction: float = 0.8  # heading changes are at most this fraction of dpsi_max
    min_depth: float = 0.2  # target points lie at least this deep inside their zones (m)
    max_iterations: int = 20_000  # RRT-Connect iterations per attempt before giving up
    attempts: int = 2  # OMPL attempts per leg; the shortest path is kept
    max_alternatives: int = 64  # DNF alternatives considered per formula
    max_orders: int = 5040  # visit orders tried per alternative (7! covers 7 visits)
    max_candidates: int = 3  # best schedules time-parameterised and certified before giving up
    min_robustness: float = MIN_EXPERT_ROBUSTNESS  # certificate threshold for acceptance
    # Clearance beyond the robot radius that legs keep in transit wherever the free space
    # allows it (m); legs leave and reach start and target points closer to obstacles than
    # this along a cone. At most clearance_margin: legs are planned as with the margin alone.
    preferred_clearance: float = 0.4
    # Lower preferred clearances tried in turn, largest first, where the preferred one leaves
    # no path (m); after them a leg keeps only clearance_margin.
    clearance_fallbacks: tuple[float, ...] = (0.25, 0.15)

    @property
    def clearance_levels(self) -> tuple[float, ...]:
        """The preferred clearances legs are planned with, largest first (may be empty)."""
        levels = (self.preferred_clearance,) + tuple(
            c for c in self.clearance_fallbacks if c < self.preferred_clearance
        )
        return tuple(c for c in levels if c > self.clearance_margin)

    def __post_init__(self) -> None:
        if not self.grid_resolution > 0:
            raise ConfigError(f"grid_resolution must be positive, got {self.grid_resolution}")
        if self.clearance_margin < 0 or self.target_margin < 0:
            raise ConfigError("clearance margins must be non-negative")
        if not (0 < self.speed_fraction <= 1 and 0 < self.turn_fraction <= 1):
            raise ConfigError("speed_fraction and turn_fraction must be in (0, 1]")
        if self.min_depth <= 0:
            raise ConfigError(f"min_depth must be positive, got {self.min_depth}")
        if (
            min(
                self.max_iterations,
                self.attempts,
                self.max_alternatives,
                self.max_orders,
                self.max_candidates,
            )
            < 1
        ):
            raise ConfigError(
                "iteration, attempt, alternative, order and candidate caps must be >= 1"
            )
        if self.min_robustness <= 0:
            raise ConfigError(f"min_robustness must be positive, got {self.min_robustness}")
        if not self.preferred_clearance >= 0:
            raise ConfigError(
                f"preferred_clearance must be non-negative, got {self.preferred_clearance}"
            )
        fallbacks = tuple(float(c) for c in self.clearance_fallbacks)
        object.__setattr__(self, "clearance_fallbacks", fallbacks)  # a list would not hash
        if any(not c >= 0 for c in fallbacks) or any(
            a <= b for a, b in itertools.pairwise(fallbacks)
        ):
            raise ConfigError(
                f"clearance_fallbacks must be non-negative and decreasing, got {fallbacks}"
            )


@dataclass(frozen=True)
class Requirement:
    """One temporal requirement of an alternative: be in all of ``zones`` per ``op``."""

    op: str  # "F" (some step of [a, b]), "G" (every step of [a, b]) or "now" (t = 0)
    a: int  # window start
    b: int  # window end (inclusive)
    zones: frozenset[str]  # conjunction of zones

    @property
    def label(self) -> str:
        return " and ".join(sorted(self.zones))

    def __str__(self) -> str:
        return f"{self.op}[{self.a},{self.b}] in {self.label}"


@dataclass(frozen=True)
class Target:
    """The point a zone set is visited at."""

    label: str  # "A", or "A and B" for a conjunction
    point: tuple[float, float]  # world position
    depth: float  # min over the zones of the signed distance at the point


@dataclass(frozen=True)
class Visit:
    """One scheduled visit of the chosen schedule."""

    requirement: Requirement  # what the visit satisfies
    arrive: int  # step at which the robot is (or already was) at the target
    leave: int  # last step spent at the target for this visit


@dataclass(frozen=True)
class ExpertResult:
    """The outcome of :func:`plan_expert`."""

    trajectory: FloatArray | None  # [T+1, 3] poses (x, y, yaw) when accepted, else None
    certificate: Certificate | None  # certificate of the last trajectory built, if any
    accepted: bool  # certified with robustness >= min_robustness
    reason: str  # "" when accepted, else "<category>: <explanation>"
    plan_time_s: float  # wall time of this call (informative)
    counters: Mapping[str, int] = field(default_factory=dict)  # work done, for reports
    schedule: tuple[Visit, ...] = ()  # visits of the accepted schedule

    @property
    def category(self) -> str:
        """The rejection category (``unreachable``, ``g-conflict``, ...), "" when accepted."""
        return self.reason.split(":", 1)[0] if self.reason else ""


class _Infeasible(Exception):
    def __init__(self, reason: str, score: float) -> None:
        super().__init__(reason)
        self.reason = reason
        self.score = score  # higher = closer to feasible; used to pick the reason reported


# Scores of structural failures: below any (negative) slack of an order that merely runs late.
_SCORE_PLANNER = -1e6
_SCORE_STRUCTURE = -1e5


def _dnf_chi(f: stl.Formula) -> list[frozenset[str]]:
    """χ as a disjunction of zone conjunctions."""
    if isinstance(f, stl.Atom):
        return [frozenset({f.region})]
    if isinstance(f, stl.Or):
        return list(dict.fromkeys(c for child in f.children for c in _dnf_chi(child)))
    if isinstance(f, stl.And):
        out: list[frozenset[str]] = [frozenset()]
        for child in f.children:
            out = [a | b for a in out for b in _dnf_chi(child)]
        return list(dict.fromkeys(out))
    raise TypeError(f"not a temporal-free formula: {f}")


def alternatives(f: stl.Formula, limit: int = 64) -> list[tuple[Requirement, ...]]:
    """The formula's DNF over requirements; each alternative implies the formula.

    ``G[a,b](A or B)`` is strengthened to "G in A, or G in B" (dwelling in one zone).
    Raises ``ValueError`` when the expansion exceeds ``limit`` alternatives.
    """

    def expand(node: stl.Formula) -> list[tuple[Requirement, ...]]:
        if isinstance(node, stl.Temporal):
            op = "F" if isinstance(node, stl.Eventually) else "G"
            return [(Requirement(op, node.a, node.b, c),) for c in _dnf_chi(node.child)]
        if node.is_temporal_free:
            return [(Requirement("now", 0, 0, c),) for c in _dnf_chi(node)]
        if isinstance(node, stl.Or):
            out = [alt for child in node.children for alt in expand(child)]
        elif isinstance(node, stl.And):
            out = [()]
            for child in node.children:
                out = [a + b for a in out for b in expand(child)]
                if len(out) > limit:
                    break
        else:
            raise TypeError(f"not a formula of the fragment: {node}")
        if len(out) > limit:
            raise ValueError(f"formula {f} expands into more than {limit} alternatives")
        return [tuple(dict.fromkeys(alt)) for alt in out]

    alts = list(dict.fromkeys(expand(f)))
    if len(alts) > limit:
        raise ValueError(f"formula {f} expands into more than {limit} alternatives")
    return alts


def connected(mask: NDArray[np.bool_], a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Whether nodes ``a`` and ``b`` of a boolean grid lie in one 8-connected component.

    Runs of true nodes along each row are joined with the overlapping runs of the next row
    (union-find), so the cost grows with the number of runs, not of nodes.
    """
    if not (mask[a] and mask[b]):
        return False
    nx, ny = mask.shape
    padded = np.zeros((nx, ny + 2), dtype=np.int8)
    padded[:, 1:-1] = mask
    edges = np.diff(padded, axis=1)
    rows, starts = np.nonzero(edges == 1)  # run [start, end) of row ``rows``
    _, ends = np.nonzero(edges == -1)
    first = np.searchsorted(rows, np.arange(nx + 1))
    parent = list(range(len(rows)))

    def find(u: int) -> int:
        while parent[u] != u:
            parent[u] = parent[parent[u]]
            u = parent[u]
        return u

    lo, hi = starts.tolist(), ends.tolist()
    for i in range(nx - 1):
        u, u_end, v, v_end = int(first[i]), int(first[i + 1]), int(first[i + 1]), int(first[i + 2])
        while u < u_end and v < v_end:
            # 8-connected: runs touch when they overlap or meet diagonally.
            if lo[u] <= hi[v] and lo[v] <= hi[u]:
                ru, rv = find(u), find(v)
                if ru != rv:
                    parent[ru] = rv
            if hi[u] < hi[v]:
                u += 1
            else:
                v += 1

    def run_of(node: tuple[int, int]) -> int:
        i, j = node
        k = int(first[i]) + int(np.searchsorted(starts[first[i] : first[i + 1]], j, "right")) - 1
        return find(k)

    return run_of(a) == run_of(b)


def _fingerprint(layout: Any) -> str:
    text = repr((layout.arena, tuple(layout.obstacles), tuple(layout.regions)))
    return hashlib.sha256(text.encode()).hexdigest()


def _derived_seed(*parts: object) -> int:
    digest = hashlib.sha256("|".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:4], "little")


def _level_seeds(seed: int, n: int) -> tuple[int, ...]:
    """Seeds of the ``n`` clearance levels of a leg whose margin-only seed is ``seed``."""
    return tuple(int(x) for x in np.random.SeedSequence([seed, 1]).generate_state(n))


def _add_stats(total: LegStats, part: LegStats) -> None:
    for f in dataclasses.fields(LegStats):
        setattr(total, f.name, getattr(total, f.name) + getattr(part, f.name))


@dataclass
class _StartLegs:
    """The legs from the start pose planned for one task from one clearance level on."""

    first: int  # index of the first clearance level legs try (len(levels): margin only)
    legs: dict[str, Leg | None] = field(default_factory=dict)  # by target label


# Rejections that legs keeping only the clearance margin can turn into an acceptance.
_RETRY = ("unreachable", "certificate")


class ExpertPlanner:
    """The expert planner of one layout, holding its clearance grid, targets and legs."""

    def __init__(
        self, layout: Any, robot_radius: float = 0.3, config: ExpertConfig | None = None
    ) -> None:
        self.layout = layout
        self.config = config or ExpertConfig()
        self.robot_radius = float(robot_radius)
        self.fingerprint = _fingerprint(layout)
        self.regions: dict[str, Region] = stl.region_map(layout.regions)
        self.field = ObstacleField(layout.obstacles)
        cfg = self.config
        self.grid: ClearanceGrid = build_clearance_grid(
            layout.arena,
            self.field.obstacles,
            cfg.grid_resolution,
            cap=max(
                2.0,
                robot_radius
                + max(cfg.clearance_margin + cfg.target_margin, cfg.preferred_clearance)
                + 0.5,
            ),
        )
        self.legs = LegPlanner(
            layout.arena,
            self.field,
            self.grid,
            robot_radius,
            cfg.clearance_margin,
            max_iterations=cfg.max_iterations,
            attempts=cfg.attempts,
        )
        self.level_stats = LegStats()  # OMPL work of the legs planned with a preferred clearance
        self._targets: dict[frozenset[str], Target | str] = {}
        self._target_legs: dict[tuple[bool, str, str], tuple[Leg | None, int]] = {}

    # -- targets ---------------------------------------------------------------------------

    def target(self, zones: frozenset[str]) -> Target:
        """The target point of a zone conjunction; raises :class:`_Infeasible` if none."""
        if zones not in self._targets:
            self._targets[zones] = self._find_target(zones)
        found = self._targets[zones]
        if isinstance(found, str):
            raise _Infeasible(found, _SCORE_STRUCTURE)
        return found

    def _find_target(self, zones: frozenset[str]) -> Target | str:
        label = " and ".join(sorted(zones))
        missing = sorted(zones - set(self.regions))
        if missing:
            raise ValueError(
                f"the formula uses zone {missing[0]}, the layout has {sorted(self.regions)}"
            )
        regions = [self.regions[z] for z in sorted(zones)]
        boxes = np.array([r.bounds for r in regions])
        x0, y0 = boxes[:, 0].max(), boxes[:, 1].max()
        x1, y1 = boxes[:, 2].min(), boxes[:, 3].min()
        disjoint = f"disjoint: zones {label} do not overlap, no point is in all of them"
        if x0 >= x1 or y0 >= y1:
            return disjoint
        g = self.grid
        (i0, i1), (j0, j1) = g.nearest_index(np.array([[x0, y0], [x1, y1]]))
        nodes = g.nodes()[i0 : i1 + 1, j0 : j1 + 1]
        depth = np.min([r.signed_distance(nodes) for r in regions], axis=0)
        if depth.max() <= 0:
            return disjoint
        free = g.values[i0 : i1 + 1, j0 : j1 + 1] >= self.legs.threshold + self.config.target_margin
        score = np.where(free, depth, -np.inf)
        k = int(np.argmax(score))
        i, j = np.unravel_index(k, score.shape)
        if not score[i, j] >= self.config.min_depth:
            return (
                f"shallow: no free point lies {self.config.min_depth:g} m inside zone "
                f"{label} with the robot's clearance"
            )
        p = nodes[i, j]
        return Target(label, (float(p[0]), float(p[1])), float(depth[i, j]))

    # -- legs ------------------------------------------------------------------------------

    def target_leg(self, a: Target, b: Target, first: int = 0) -> Leg | None:
        """The cached leg between two targets (planned once per layout, in either direction).

        The leg keeps the config's clearance levels from ``first`` on where it can
        (:meth:`leg`); ``first = len(config.clearance_levels)`` keeps the margin only.
        """
        if a.label == b.label:
            return Leg(np.array([a.point, a.point]), 0.0, math.inf)
        key = (a.label, b.label) if a.label < b.label else (b.label, a.label)
        cache_key = (first, *key)
        if cache_key not in self._target_legs:
            lo, hi = (a, b) if a.label < b.label else (b, a)
            seed = _derived_seed(self.fingerprint, self.robot_radius, *key)
            self._target_legs[cache_key] = self.leg(lo.point, hi.point, seed, first)
        leg = self._target_legs[cache_key][0]
        if leg is None or a.label == key[0]:
            return leg
        return leg.reversed()

    def leg(self, a: ArrayLike, b: ArrayLike, seed: int, first: int = 0) -> tuple[Leg | None, int]:
        """A leg from ``a`` to ``b`` and the index of the clearance level it keeps.

        The config's clearance levels from index ``first`` on are tried in turn, largest
        first; the first with a path wins. A level is skipped without running OMPL when its
        free space does not connect ``a`` and ``b``. Past the levels the leg keeps only the
        clearance margin (index ``len(levels)``) and is planned with ``seed``, as without a
        preferred clearance; the levels use seeds derived from it.
        """
        levels = self.config.clearance_levels
        pa = np.asarray(a, dtype=np.float64)[:2]
        pb = np.asarray(b, dtype=np.float64)[:2]
        if self.legs.is_free(pa) and self.legs.is_free(pb) and not np.array_equal(pa, pb):
            level_seeds = _level_seeds(seed, len(levels))
            for k in range(first, len(levels)):
                level, level_seed = levels[k], level_seeds[k]
                grid = self._level_grid(pa, pb, level)
                i, j = grid.nearest_index(np.stack([pa, pb]))
                free = grid.values >= self.legs.threshold
                if not connected(free, (int(i[0]), int(j[0])), (int(i[1]), int(j[1]))):
                    continue
                planner = LegPlanner(
                    self.layout.arena,
                    self.field,
                    grid,
                    self.robot_radius,
                    self.config.clearance_margin,
                    max_iterations=self.config.max_iterations,
                    attempts=self.config.attempts,
                )
                found = planner.plan(pa, pb, level_seed)
                _add_stats(self.level_stats, planner.stats)
                if found is not None:
                    return found, k
        return self.legs.plan(pa, pb, seed), len(levels)

    def _level_grid(self, a: FloatArray, b: FloatArray, level: float) -> ClearanceGrid:
        """The clearance grid less what a leg from ``a`` to ``b`` must keep beyond the margin.

        A node is free for the leg when its clearance reaches the margin's threshold plus
        ``level − clearance_margin``; around an end point closer to obstacles than that, the
        requirement starts at the point's own clearance and grows by ``_ESCAPE_SLOPE`` per
        metre. Nodes free here are free with the margin, so OMPL's paths keep the margin.
        """
        g = self.grid
        base = self.legs.threshold
        top = base + level - self.config.clearance_margin
        need = np.full(g.shape, top)
        nx, ny = g.shape
        for p in (a, b):
            i, j = g.nearest_index(p)
            own = float(g.values[i, j])
            if own >= top:
                continue
            reach = (top - own) / _ESCAPE_SLOPE
            n = int(math.ceil(reach / g.resolution)) + 1
            i0, i1 = max(int(i) - n, 0), min(int(i) + n + 1, nx)
            j0, j1 = max(int(j) - n, 0), min(int(j) + n + 1, ny)
            xs = g.resolution * (np.arange(i0, i1) - int(i))
            ys = g.resolution * (np.arange(j0, j1) - int(j))
            cone = own + _ESCAPE_SLOPE * np.hypot(xs[:, None], ys[None, :])
            np.minimum(need[i0:i1, j0:j1], cone, out=need[i0:i1, j0:j1])
        np.maximum(need, base, out=need)
        return dataclasses.replace(g, values=g.values - (need - base))

    def _counted_target_leg(
        self, a: Target, b: Target, first: int, counters: dict[str, int]
    ) -> Leg | None:
        key = (first, *sorted((a.label, b.label)))
        fresh = a.label != b.label and key not in self._target_legs
        leg = self.target_leg(a, b, first)
        if fresh:
            counters["legs_below_preferred"] += int(self._target_legs[key][1] > 0)
        return leg

    # -- scheduling ------------------------------------------------------------------------

    def plan(self, task: TaskSpec, seed: int) -> ExpertResult:
        """Plan, time-parameterise and certify an expert trajectory for ``task``."""
        t0 = time.perf_counter()
        if task.start_pose is None:
            raise ValueError(
                "the task has no start pose; draw one with sample_start_pose(layout, rng)"
            )
        if abs(task.robot_radius - self.robot_radius) > 1e-12:
            raise ValueError(
                f"task robot radius {task.robot_radius} differs from the planner's "
                f"{self.robot_radius}"
            )
        unknown = sorted(set(task.formula.regions) - set(self.regions))
        if unknown:
            raise ValueError(
                f"the formula uses zone {unknown[0]}, the layout has {sorted(self.regions)}"
            )
        before = LegStats()
        _add_stats(before, self.legs.stats)
        _add_stats(before, self.level_stats)
        counters: dict[str, int] = dict.fromkeys(
            ("alternatives", "orders", "candidates", "legs_below_preferred", "clearance_retries"),
            0,
        )
        n = len(self.config.clearance_levels)
        result = self._plan(task, int(seed), counters, 0)
        if n and not result[2] and result[3].split(":", 1)[0] in _RETRY:
            # Legs with clearance can be longer and miss a deadline (or the certificate). If
            # margin-only legs (the plan without a preferred clearance) make it, the lower
            # levels are tried in turn before settling for them.
            margin_only = self._plan(task, int(seed), counters, n)
            counters["clearance_retries"] += 1
            result = margin_only
            for first in range(1, n) if margin_only[2] else ():
                counters["clearance_retries"] += 1
                lower = self._plan(task, int(seed), counters, first)
                if lower[2]:
                    result = lower
                    break
        after = LegStats()
        _add_stats(after, self.legs.stats)
        _add_stats(after, self.level_stats)
        counters["legs"] = after.legs - before.legs
        counters["ompl_runs"] = after.attempts - before.attempts
        counters["validity_checks"] = after.validity_checks - before.validity_checks
        elapsed = time.perf_counter() - t0
        cert = result[1]
        if cert is not None:
            cert = dataclasses.replace(cert, plan_time_s=elapsed)
        return ExpertResult(result[0], cert, result[2], result[3], elapsed, counters, result[4])

    def _plan(
        self, task: TaskSpec, seed: int, counters: dict[str, int], first: int
    ) -> tuple[FloatArray | None, Certificate | None, bool, str, tuple[Visit, ...]]:
        start = np.asarray(task.start_pose, dtype=np.float64)
        if not self.legs.is_free(start[:2]):
            return None, None, False, "start: the start pose is not in free space", ()
        alts = alternatives(task.formula, self.config.max_alternatives)
        counters["alternatives"] = len(alts)
        start_legs = _StartLegs(first)
        candidates: list[tuple[float, float, int, list[Visit]]] = []
        best_failure: _Infeasible | None = None
        for k, alt in enumerate(alts):
            try:
                slack, length, visits = self._schedule(alt, task, seed, start, start_legs, counters)
            except _Infeasible as exc:
                if best_failure is None or exc.score > best_failure.score:
                    best_failure = exc
                continue
            candidates.append((-slack, length, k, visits))
        if not candidates:
            assert best_failure is not None
            return None, None, False, best_failure.reason, ()
        candidates.sort(key=lambda c: (c[0], c[1], c[2]))
        last: tuple[FloatArray | None, Certificate | None] = (None, None)
        for _, _, _, visits in candidates[: self.config.max_candidates]:
            counters["candidates"] += 1
            traj = self._trajectory(visits, task, start, start_legs)
            cert = certify(
                traj,
                task.formula,
                self.regions,
                self.field,
                self.layout.arena,
                d_max=task.d_max,
                dpsi_max=task.dpsi_max,
                robot_radius=task.robot_radius,
                planner=EXPERT_PLANNER,
            )
            last = (traj, cert)
            if cert.expert_ok(self.config.min_robustness):
                return traj, cert, True, "", tuple(visits)
        traj, cert = last
        assert cert is not None
        if not cert.success:
            what = (
                "collides"
                if not cert.collision_free
                else "breaks the limits"
                if not cert.feasible
                else "misses the formula"
            )
            return None, cert, False, f"certificate: the trajectory {what}", ()
        return (
            None,
            cert,
            False,
            (f"certificate: robustness {cert.robustness:.3f} < {self.config.min_robustness:g}"),
            (),
        )

    def _start_leg(
        self,
        target: Target,
        start: FloatArray,
        seed: int,
        cache: _StartLegs,
        counters: dict[str, int],
    ) -> Leg | None:
        if target.label not in cache.legs:
            entropy = [seed, zlib.crc32(target.label.encode())]
            leg_seed = int(np.random.SeedSequence(entropy).generate_state(1)[0])
            leg, level = self.leg(start[:2], target.point, leg_seed, cache.first)
            counters["legs_below_preferred"] += int(level > 0)
            cache.legs[target.label] = leg
        return cache.legs[target.label]

    def _schedule(
        self,
        alt: Sequence[Requirement],
        task: TaskSpec,
        seed: int,
        start: FloatArray,
        start_legs: _StartLegs,
        counters: dict[str, int],
    ) -> tuple[float, float, list[Visit]]:
        """(min slack, travel length, visits) of the best order of one alternative."""
        reqs = [r for r in alt if r.op != "now"]
        for r in alt:
            if r.op == "now":
                depth = min(float(self.regions[z].signed_distance(start[:2])) for z in r.zones)
                if depth < self.config.min_robustness:
                    raise _Infeasible(
                        f"start: the start pose is not inside zone {r.label}", _SCORE_STRUCTURE
                    )
        targets = {r: self.target(r.zones) for r in reqs}
        gs = [r for r in reqs if r.op == "G"]
        for g1, g2 in itertools.combinations(gs, 2):
            if g1.zones != g2.zones and max(g1.a, g2.a) <= min(g1.b, g2.b):
                try:
                    self.target(g1.zones | g2.zones)
                except _Infeasible:
                    raise _Infeasible(
                        f"g-conflict: G windows [{g1.a},{g1.b}] in {g1.label} and "
                        f"[{g2.a},{g2.b}] in {g2.label} overlap in disjoint zones",
                        _SCORE_STRUCTURE,
                    ) from None
        if not reqs:
            return float(task.horizon), 0.0, []

        motions: dict[tuple[str, str], LegMotion] = {}

        def motion(src: Target | None, dst: Target) -> LegMotion:
            key = (src.label if src else _START, dst.label)
            if key not in motions:
                leg = (
                    self._start_leg(dst, start, seed, start_legs, counters)
                    if src is None
                    else self._counted_target_leg(src, dst, start_legs.first, counters)
                )
                if leg is None:
                    where = "the start" if src is None else f"zone {src.label}"
                    raise _Infeasible(
                        f"planner: no path found from {where} to zone {dst.label}", _SCORE_PLANNER
                    )
                motions[key] = leg_motion(leg, self.config.speed_fraction * task.d_max)
            return motions[key]

        best: tuple[float, float, list[Visit]] | None = None
        worst_fail: _Infeasible | None = None
        orders = itertools.islice(itertools.permutations(reqs), self.config.max_orders)
        for order in orders:
            counters["orders"] += 1
            try:
                slack, length, visits = self._evaluate(
                    order, targets, motion, task, float(start[2])
                )
            except _Infeasible as exc:
                if exc.score <= _SCORE_PLANNER:
                    raise
                if worst_fail is None or exc.score > worst_fail.score:
                    worst_fail = exc
                continue
            if best is None or (slack, -length) > (best[0], -best[1]):
                best = (slack, length, visits)
        if best is None:
            assert worst_fail is not None
            raise worst_fail
        return best

    def _evaluate(
        self,
        order: Sequence[Requirement],
        targets: Mapping[Requirement, Target],
        motion: Any,
        task: TaskSpec,
        yaw: float,
    ) -> tuple[float, float, list[Visit]]:
        """Earliest times of one visit order; raises :class:`_Infeasible` if a deadline fails."""
        here: Target | None = None
        t_now, dwell_from = 0, 0
        slack = math.inf
        length = 0.0
        visits: list[Visit] = []
        for req in order:
            tgt = targets[req]
            if here is not None and here.label == tgt.label:
                arrive = dwell_from
            else:
                m = motion(here, tgt)
                steps, yaw = travel_steps(m, yaw, self.config.turn_fraction * task.dpsi_max)
                length += float(np.hypot(*np.diff(m.points, axis=0).T).sum())
                arrive = t_now + steps
                dwell_from = arrive
                here = tgt
            deadline = req.b if req.op == "F" else req.a
            if arrive > deadline:
                what = "the G window" if req.op == "G" else "the F window's end"
                raise _Infeasible(
                    f"unreachable: zone {tgt.label} not reachable before t={deadline} "
                    f"({what}; earliest arrival t={arrive})",
                    float(deadline - arrive),
                )
            slack = min(slack, float(deadline - arrive))
            leave = max(req.a, arrive) if req.op == "F" else req.b
            t_now = max(t_now, leave)
            visits.append(Visit(req, arrive, t_now))
        return slack, length, visits

    def _trajectory(
        self,
        visits: Sequence[Visit],
        task: TaskSpec,
        start: FloatArray,
        start_legs: _StartLegs,
    ) -> FloatArray:
        poses: list[FloatArray] = [start.copy()]
        here: Target | None = None
        for visit in visits:
            tgt = self.target(visit.requirement.zones)
            if here is None or here.label != tgt.label:
                leg = (
                    start_legs.legs[tgt.label]
                    if here is None
                    else self.target_leg(here, tgt, start_legs.first)
                )
                assert leg is not None
                motion = leg_motion(leg, self.config.speed_fraction * task.d_max)
                turn_step = self.config.turn_fraction * task.dpsi_max
                poses.extend(drive(motion, poses[-1], turn_step))
                here = tgt
            while len(poses) <= visit.leave:
                poses.append(poses[-1].copy())
        while len(poses) <= task.horizon:
            poses.append(poses[-1].copy())
        traj = np.array(poses[: task.horizon + 1])
        traj[:, 2] = wrap_angle(traj[:, 2])
        return traj


_CACHE: OrderedDict[tuple[str, float, ExpertConfig], ExpertPlanner] = OrderedDict()
_CACHE_SIZE = 4


def planner_for(
    layout: Any, robot_radius: float = 0.3, config: ExpertConfig | None = None
) -> ExpertPlanner:
    """The (cached) :class:`ExpertPlanner` of a layout; a few recent layouts are kept."""
    config = config or ExpertConfig()
    key = (_fingerprint(layout), float(robot_radius), config)
    planner = _CACHE.get(key)
    if planner is None:
        planner = ExpertPlanner(layout, robot_radius, config)
        _CACHE[key] = planner
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return planner


def plan_expert(
    layout: Any, task: TaskSpec, seed: int, config: ExpertConfig | None = None
) -> ExpertResult:
    """Plan a certified expert trajectory for ``task`` in ``layout``.

    ``layout`` has ``arena``, ``obstacles`` and ``regions``. Infeasible tasks come back with
    ``accepted=False`` and a reason; bad input (no start pose, unknown zones) raises
    ``ValueError``. The same (layout, task, seed, config) always gives the same trajectory.
    """
    return planner_for(layout, task.robot_radius, config).plan(task, seed)
