"""The certified expert planner: schedules, rejections, kinematics, determinism."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from datagen.expert import (
    ExpertConfig,
    ExpertPlanner,
    ExpertResult,
    alternatives,
    connected,
    plan_expert,
)
from datagen.roadmap import LegPlanner, build_clearance_grid
from datagen.templates import TaskSpec, make_task, sample_task
from schemas import stl
from schemas.certify import certify
from schemas.geometry import Arena, Obstacle, ObstacleField, Region, swept_check, wrap_angle

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class HandLayout:
    arena: Arena
    obstacles: tuple[Obstacle, ...]
    regions: tuple[Region, ...]


def hand_layout() -> HandLayout:
    """Three rack rows across a 20 m arena, one zone in each aisle."""
    return HandLayout(
        Arena(),
        tuple(Obstacle.box("rack", (0.0, y), (14.0, 1.2), 2.0) for y in (-5.0, 0.0, 5.0)),
        (
            Region.circle("A", (-6, -7.5), 0.9),
            Region.rect("B", (6, -2.5), (1.6, 1.6)),
            Region.circle("C", (-2, 2.5), 0.9),
            Region.rect("D", (5, 7.5), (2.0, 1.4)),
        ),
    )


LAYOUT = hand_layout()
START = (-8.5, 8.5, 0.3)  # north-west corner, far from A


def task(text: str, start: tuple[float, float, float] = START) -> TaskSpec:
    return make_task(text, start)


def recertify(res: ExpertResult, t: TaskSpec, layout: HandLayout = LAYOUT) -> float:
    """Certify the returned trajectory from scratch; the robustness."""
    assert res.trajectory is not None
    cert = certify(
        res.trajectory,
        t.canonical,
        layout.regions,
        layout.obstacles,
        layout.arena,
        d_max=t.d_max,
        dpsi_max=t.dpsi_max,
        robot_radius=t.robot_radius,
    )
    assert cert.expert_ok(), cert
    return cert.robustness


FEASIBLE = [
    "F[10,60](agent in A)",
    "G[40,45](agent in B)",
    "F[5,70](agent in A) and G[30,36](agent in C)",
    "F[5,70](agent in A) and F[5,70](agent in B) and F[5,70](agent in D)",
    "G[10,15](agent in A) or F[20,40](agent in D)",
    "F[10,40](agent in A or agent in D)",
    "G[30,34](agent in C and agent in C)",
    "(F[18,40](agent in C) or G[25,28](agent in B)) and F[14,40](agent in B)"
    " and F[45,77](agent in A)",
]


@pytest.mark.parametrize("text", FEASIBLE)
def test_feasible_hand_tasks_are_accepted_and_recertify(text: str) -> None:
    t = task(text)
    res = plan_expert(LAYOUT, t, seed=3)
    assert res.accepted, res.reason
    assert res.reason == "" and res.category == ""
    assert res.trajectory is not None and res.trajectory.shape == (81, 3)
    np.testing.assert_array_equal(res.trajectory[0], np.array(t.start_pose))
    rho = recertify(res, t)
    assert rho >= 0.2  # the γ margin, not only the 0.1 threshold
    assert res.certificate is not None and res.certificate.robustness == pytest.approx(rho)
    assert res.certificate.planner.startswith("ompl")


def test_kinematics_respect_the_planning_fractions() -> None:
    t = task("F[5,70](agent in A) and F[5,70](agent in B) and F[5,70](agent in D)")
    res = plan_expert(LAYOUT, t, seed=1)
    traj = res.trajectory
    assert traj is not None
    steps = np.hypot(*np.diff(traj[:, :2], axis=0).T)
    turns = np.abs(wrap_angle(np.diff(traj[:, 2])))
    assert steps.max() <= 0.8 * t.d_max + 1e-9
    assert turns.max() <= 0.8 * t.dpsi_max + 1e-9
    assert np.all(np.abs(traj[:, 2]) <= np.pi)
    # yaw follows the motion direction whenever the robot moves
    moving = steps > 1e-6
    heading = np.arctan2(*np.diff(traj[:, :2], axis=0)[:, ::-1].T)
    assert np.allclose(wrap_angle(heading[moving] - traj[1:, 2][moving]), 0.0, atol=1e-9)
    swept = swept_check(traj, LAYOUT.obstacles, LAYOUT.arena, t.robot_radius)
    assert swept.min_clearance >= 0.05 - 1e-9  # the planner's clearance margin


def test_g_dwell_and_f_visit_follow_the_schedule() -> None:
    t = task("F[5,70](agent in A) and G[30,36](agent in C)")
    res = plan_expert(LAYOUT, t, seed=2)
    traj = res.trajectory
    assert traj is not None
    mu = stl.predicate_signals(traj, LAYOUT.regions)
    assert np.all(mu["C"][30:37] >= 0.2)  # inside C, with margin, through the whole window
    assert mu["A"][5:71].max() >= 0.2
    visits = {str(v.requirement): v for v in res.schedule}
    g = visits["G[30,36] in C"]
    assert g.arrive <= 30 and g.leave == 36
    f = visits["F[5,70] in A"]
    assert 5 <= max(f.arrive, 5) <= 70


def test_zone_that_cannot_be_reached_in_time_is_rejected() -> None:
    res = plan_expert(LAYOUT, task("F[0,2](agent in A)"), seed=0)
    assert not res.accepted and res.trajectory is None
    assert res.category == "unreachable"
    assert "zone A not reachable before t=2" in res.reason


def test_overlapping_g_windows_in_disjoint_zones_are_rejected() -> None:
    res = plan_expert(LAYOUT, task("G[30,36](agent in A) and G[33,40](agent in C)"), seed=0)
    assert not res.accepted
    assert res.category == "g-conflict", res.reason
    assert "[30,36] in A" in res.reason and "[33,40] in C" in res.reason


def test_g_of_a_conjunction_of_disjoint_zones_is_rejected() -> None:
    res = plan_expert(LAYOUT, task("G[30,35](agent in A and agent in C)"), seed=0)
    assert not res.accepted
    assert res.category == "disjoint", res.reason
    assert "A and C" in res.reason


def test_disjunction_falls_back_to_the_feasible_alternative() -> None:
    # Reaching A by t=2 is impossible; the G alternative in D is not.
    res = plan_expert(LAYOUT, task("F[0,2](agent in A) or G[40,44](agent in D)"), seed=0)
    assert res.accepted, res.reason
    assert [str(v.requirement) for v in res.schedule] == ["G[40,44] in D"]


def test_start_inside_an_obstacle_is_rejected() -> None:
    res = plan_expert(LAYOUT, task("F[10,60](agent in A)", start=(0.0, 0.0, 0.0)), seed=0)
    assert not res.accepted and res.category == "start"


def test_bad_input_raises() -> None:
    with pytest.raises(ValueError, match="start pose"):
        plan_expert(LAYOUT, make_task("F[10,60](agent in A)"), seed=0)
    two_zones = HandLayout(LAYOUT.arena, LAYOUT.obstacles, LAYOUT.regions[:2])
    with pytest.raises(ValueError, match="zone C"):
        plan_expert(two_zones, task("F[10,60](agent in C)"), seed=0)
    with pytest.raises(ValueError, match="speed_fraction"):
        ExpertConfig(speed_fraction=1.5)


def test_alternatives_expand_top_level_and_chi() -> None:
    f = stl.parse("(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)")
    alts = [sorted(map(str, a)) for a in alternatives(f)]
    assert sorted(alts) == [["F[14,28] in B", "F[18,28] in C"], ["F[14,28] in B", "G[19,22] in B"]]
    g = alternatives(stl.parse("G[1,4](agent in A or agent in B and agent in C)"))
    assert sorted(str(a[0]) for a in g) == ["G[1,4] in A", "G[1,4] in B and C"]
    with pytest.raises(ValueError, match="more than"):
        big = " and ".join(f"(F[1,{k}](agent in A) or F[1,{k}](agent in B))" for k in range(2, 9))
        alternatives(stl.parse(big), limit=64)


def test_same_seed_same_trajectory_in_process_and_fresh_planner() -> None:
    t = task("(F[18,40](agent in C) or G[25,28](agent in B)) and F[14,40](agent in B)")
    a = plan_expert(LAYOUT, t, seed=11)
    b = plan_expert(LAYOUT, t, seed=11)
    c = ExpertPlanner(LAYOUT).plan(t, seed=11)
    assert a.trajectory is not None
    assert a.trajectory.tobytes() == b.trajectory.tobytes() == c.trajectory.tobytes()


SCRIPT = textwrap.dedent(
    """
    import hashlib, sys
    sys.path.insert(0, {tests!r})
    from test_expert import LAYOUT, task
    from datagen.expert import plan_expert
    res = plan_expert(LAYOUT, task({text!r}), seed={seed})
    print(hashlib.sha256(res.trajectory.tobytes()).hexdigest())
    """
)


def test_same_seed_same_trajectory_across_processes() -> None:
    text = "F[5,70](agent in A) and G[30,36](agent in C)"
    here = plan_expert(LAYOUT, task(text), seed=5)
    assert here.trajectory is not None
    code = SCRIPT.format(tests=str(Path(__file__).parent), text=text, seed=5)
    env = {**os.environ, "PYTHONHASHSEED": "123"}
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
        check=True,
    )
    digest = out.stdout.strip().splitlines()[-1]
    assert digest == hashlib.sha256(here.trajectory.tobytes()).hexdigest()


def test_clearance_grid_is_a_lower_bound_and_legs_are_swept_clear() -> None:
    field = ObstacleField(LAYOUT.obstacles)
    grid = build_clearance_grid(LAYOUT.arena, LAYOUT.obstacles, 0.05, cap=2.0)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (5000, 2))
    exact = np.minimum(field.clearance(pts), LAYOUT.arena.signed_distance(pts))
    assert np.all(grid.lower_bound(pts) <= np.minimum(exact, 2.0) + 1e-12)
    legs = LegPlanner(LAYOUT.arena, field, grid, 0.3, 0.05)
    leg = legs.plan((-8.5, -8.5), (8.0, 7.5), seed=4)
    assert leg is not None
    np.testing.assert_array_equal(leg.waypoints[[0, -1]], [[-8.5, -8.5], [8.0, 7.5]])
    swept = swept_check(leg.waypoints, field, LAYOUT.arena, 0.3)
    assert swept.collision_free and swept.min_clearance >= 0.05 - 1e-9
    again = LegPlanner(LAYOUT.arena, field, grid, 0.3, 0.05).plan((-8.5, -8.5), (8.0, 7.5), 4)
    assert again is not None and np.array_equal(again.waypoints, leg.waypoints)
    assert legs.plan((0.0, 0.0), (8.0, 7.5), seed=4) is None  # start inside a rack


def test_sampled_tasks_on_generated_layouts_are_mostly_accepted() -> None:
    layouts_mod = pytest.importorskip("datagen.layouts")
    layout = layouts_mod.generate_layout("id", 0)
    rng = np.random.default_rng(0)
    accepted = 0
    n = 0
    for pool in ("train", "heldout"):
        for subset in stl.SUBSETS:
            t = sample_task(pool, subset, rng, layout)
            res = plan_expert(layout, t, seed=n)
            n += 1
            if res.accepted:
                accepted += 1
                recertify(res, t, layout)
            else:
                assert res.reason.split(":")[0] in {"unreachable", "g-conflict", "planner"}
    assert accepted >= 0.7 * n


def transit_clearance(
    res: ExpertResult, t: TaskSpec, layout: HandLayout, gap: float = 1.0
) -> float:
    """Min swept clearance over segments with both ends ``gap`` from the start and targets."""
    assert res.trajectory is not None and t.start_pose is not None
    traj = res.trajectory
    planner = ExpertPlanner(layout)
    ends = [t.start_pose[:2]] + [planner.target(v.requirement.zones).point for v in res.schedule]
    far = np.min([np.hypot(*(traj[:, :2] - np.asarray(p)).T) for p in ends], axis=0)
    seg = swept_check(traj, layout.obstacles, layout.arena, t.robot_radius).segment_clearance
    transit = seg[np.minimum(far[:-1], far[1:]) > gap]
    assert len(transit) > 0
    return float(transit.min())


def test_legs_keep_the_preferred_clearance_in_transit_in_wide_aisles() -> None:
    t = task("F[5,70](agent in A) and F[5,70](agent in B) and F[5,70](agent in D)")
    res = plan_expert(LAYOUT, t, seed=1)
    assert res.accepted, res.reason
    recertify(res, t)
    assert res.counters["legs_below_preferred"] == 0
    assert transit_clearance(res, t, LAYOUT) >= ExpertConfig().preferred_clearance
    # Without a preferred clearance the same legs cut the rack corners.
    hugging = plan_expert(LAYOUT, t, seed=1, config=ExpertConfig(preferred_clearance=0.0))
    assert hugging.accepted
    assert transit_clearance(hugging, t, LAYOUT) < 0.25


def rack_side_zone_layout() -> HandLayout:
    """The hand layout with zone B against the middle rack (its free points 0.3 m clear)."""
    zones = tuple(
        Region.rect("B", (6, 1.2), (1.6, 0.9)) if r.name == "B" else r for r in LAYOUT.regions
    )
    return HandLayout(LAYOUT.arena, LAYOUT.obstacles, zones)


def test_zone_next_to_a_rack_is_visited_with_less_clearance_and_certified() -> None:
    layout = rack_side_zone_layout()
    t = task("G[40,45](agent in B) and F[5,30](agent in C)")
    res = plan_expert(layout, t, seed=2)
    assert res.accepted, res.reason
    assert recertify(res, t, layout) >= 0.2
    assert res.trajectory is not None
    whole = swept_check(res.trajectory, layout.obstacles, layout.arena, t.robot_radius)
    target = ExpertConfig().preferred_clearance
    assert 0.05 <= whole.min_clearance < target  # the dwell in B, next to the rack
    assert transit_clearance(res, t, layout) >= target


def test_a_narrow_gap_falls_back_to_a_lower_clearance() -> None:
    # A rack wall across the arena with one 1.2 m gap: 0.3 m beyond the radius at its middle.
    layout = HandLayout(
        Arena(),
        (
            Obstacle.box("rack", (-5.3, 0.0), (9.4, 0.6), 2.0),
            Obstacle.box("rack", (5.3, 0.0), (9.4, 0.6), 2.0),
        ),
        (
            Region.circle("A", (-5, -5), 0.9),
            Region.circle("B", (5, -5), 0.9),
            Region.circle("C", (-5, 5), 0.9),
            Region.circle("D", (5, 5), 0.9),
        ),
    )
    t = task("F[5,70](agent in A) and F[5,75](agent in D)", start=(-8.0, -8.0, 0.0))
    res = plan_expert(layout, t, seed=0)
    assert res.accepted, res.reason
    recertify(res, t, layout)
    assert res.counters["legs_below_preferred"] >= 1
    assert 0.15 <= transit_clearance(res, t, layout) < 0.3


def test_preferred_clearance_config_is_validated() -> None:
    assert ExpertConfig().clearance_levels == (0.4, 0.25, 0.15)
    assert ExpertConfig(preferred_clearance=0.3).clearance_levels == (0.3, 0.25, 0.15)
    assert ExpertConfig(preferred_clearance=0.0).clearance_levels == ()
    assert ExpertConfig(clearance_fallbacks=[0.2]).clearance_fallbacks == (0.2,)
    with pytest.raises(ValueError, match="preferred_clearance"):
        ExpertConfig(preferred_clearance=-0.1)
    with pytest.raises(ValueError, match="decreasing"):
        ExpertConfig(clearance_fallbacks=(0.15, 0.25))


def test_connected_joins_runs_across_rows_and_diagonals() -> None:
    mask = np.zeros((6, 6), dtype=bool)
    mask[0, :] = mask[5, :] = True  # two bands
    assert not connected(mask, (0, 0), (5, 5))
    mask[1, 2] = mask[2, 3] = mask[3, 4] = mask[4, 5] = True  # a diagonal staircase
    assert connected(mask, (0, 0), (5, 0))
    assert not connected(mask, (0, 0), (3, 0))  # a blocked node
