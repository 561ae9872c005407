"""TSP (triggered segment repair) on perturbed expert trajectories in hand-made warehouses.

The layouts are three rack rows with a cross aisle; the expert drives along one aisle, turns
in place, crosses to the other aisle and dwells in zone A. ``make_case`` and ``perturb`` are
also used by ``benchmarks/bench_tsp.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.tsp import TspConfig, TspTask, repair
from schemas import stl
from schemas.certify import Certificate, certify
from schemas.geometry import Arena, Obstacle, ObstacleField, Region, wrap_angle

ARENA = Arena()
HORIZON = 80
D_MAX, DPSI_MAX, RADIUS = 1.5, 0.6, 0.3
AISLES = (2.5, -2.5)


def racks(gap: float) -> list[Obstacle]:
    """Three rack rows across the arena, split by a cross aisle of width ``gap`` at x = 0."""
    obs = []
    for y in (-5.0, 0.0, 5.0):
        for side in (-1, 1):
            x0, x1 = gap / 2, 8.0
            obs.append(Obstacle.box("rack", (side * (x0 + x1) / 2, y), (x1 - x0, 1.0), 2.0))
    return obs


def expert_path(rng: np.random.Generator) -> np.ndarray:
    """Aisle, turn in place, cross aisle, turn, other aisle, then dwell: ``[T+1, 3]``."""
    ya, yb = AISLES if rng.random() < 0.5 else AISLES[::-1]
    x0 = rng.uniform(-8.5, -5.0) * (1 if rng.random() < 0.5 else -1)
    x1 = -np.sign(x0) * rng.uniform(4.0, 8.5)
    v = rng.uniform(0.5, 1.0)
    legs = [(x0, ya), (0.0, ya), (0.0, yb), (x1, yb)]
    poses = [(x0, ya, math.atan2(0.0, -x0))]
    for (ax, ay), (bx, by) in zip(legs[:-1], legs[1:], strict=True):
        heading = math.atan2(by - ay, bx - ax)
        x, y, yaw = poses[-1]
        while abs(wrap_angle(heading - yaw)) > 1e-9:
            yaw = float(wrap_angle(yaw + float(np.clip(wrap_angle(heading - yaw), -0.5, 0.5))))
            poses.append((x, y, yaw))
        n = max(1, math.ceil(math.hypot(bx - ax, by - ay) / v))
        for i in range(1, n + 1):
            poses.append((ax + (bx - ax) * i / n, ay + (by - ay) * i / n, heading))
    poses += [poses[-1]] * (HORIZON + 1 - len(poses))
    return np.array(poses[: HORIZON + 1])


def make_case(rng: np.random.Generator) -> dict:
    """A layout, an expert trajectory and a formula it satisfies."""
    traj = expert_path(rng)
    end = traj[-1, :2]
    t_end = int(np.argmax(np.hypot(*(traj[:, :2] - end).T) < 0.05))
    t_b = int(rng.integers(2, max(3, t_end // 3)))
    regions = [
        Region.circle("A", tuple(end), 0.8),
        Region.rect("B", tuple(traj[t_b, :2]), (1.2, 1.2)),
        Region.circle("C", (-9.0, -8.5), 0.5),
        Region.rect("D", (9.0, 8.5), (1.0, 1.0)),
    ]
    arrive = min(t_end + 2, 75)
    text = (
        f"F[{arrive},80](agent in A)",
        f"G[{arrive},80](agent in A)",
        f"F[0,{t_b + 2}](agent in B) and F[{arrive},80](agent in A)",
    )[int(rng.integers(3))]
    return {
        "trajectory": traj,
        "task": TspTask(
            stl.parse(text), regions, ObstacleField(racks(rng.uniform(2.0, 3.0))), ARENA,
            D_MAX, DPSI_MAX, RADIUS,
        ),
    }  # fmt: skip


def cert(traj: np.ndarray, task: TspTask) -> Certificate:
    return certify(
        traj, task.formula, task.regions, task.obstacles, task.arena,
        d_max=task.d_max, dpsi_max=task.dpsi_max, robot_radius=task.robot_radius,
    )  # fmt: skip


def perturb(rng: np.random.Generator, traj: np.ndarray) -> np.ndarray:
    """Noise on one segment: a bump into the racks, heading spikes, or position jitter."""
    out = traj.copy()
    moving = np.flatnonzero(np.hypot(*np.diff(traj[:, :2], axis=0).T) > 0.1) + 1
    s = int(rng.choice(moving[(moving > 2) & (moving < HORIZON - 8)]))
    kind = int(rng.integers(3))
    if kind == 0:
        n = int(rng.integers(2, 6))
        profile = np.sin(np.linspace(0.0, np.pi, n + 2))[1:-1]
        d = traj[s + 1, :2] - traj[s - 1, :2]
        normal = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-9)
        bump = rng.uniform(1.8, 2.4) * rng.choice([-1.0, 1.0])
        out[s : s + n, :2] += bump * profile[:, None] * normal
    elif kind == 1:
        for i in rng.choice(np.arange(s, s + 6), size=2, replace=False):
            out[i, 2] = wrap_angle(out[i, 2] + rng.choice([-1.0, 1.0]) * rng.uniform(0.8, 2.0))
    else:
        n = int(rng.integers(4, 8))
        out[s : s + n, :2] += rng.normal(0.0, 0.6, size=(n, 2))
        out[s : s + n, 2] = wrap_angle(out[s : s + n, 2] + rng.normal(0.0, 0.4, size=n))
    return out


def perturbed_cases(seed: int, count: int) -> list[tuple[dict, np.ndarray]]:
    """``count`` (case, perturbed expert) pairs whose perturbation breaks the certificate."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        case = make_case(rng)
        bad = perturb(rng, case["trajectory"])
        if not cert(bad, case["task"]).success:
            out.append((case, bad))
    return out


def _violations(c: Certificate) -> tuple[bool, bool, bool]:
    return (c.stl_ok, c.collision_free, c.feasible)


def test_hand_made_experts_are_certified():
    rng = np.random.default_rng(1)
    for _ in range(20):
        case = make_case(rng)
        assert cert(case["trajectory"], case["task"]).expert_ok()


def test_repairs_most_perturbed_experts_and_never_breaks_a_check():
    cases = perturbed_cases(seed=7, count=50)
    repaired = 0
    for i, (case, bad) in enumerate(cases):
        before = cert(bad, case["task"])
        result = repair(bad, case["task"], np.random.default_rng(i))
        after = cert(result.trajectory, case["task"])
        repaired += after.success
        # A check that held before still holds, and pose 0 never moves.
        for was, now in zip(_violations(before), _violations(after), strict=True):
            assert now or not was
        np.testing.assert_array_equal(result.trajectory[0], bad[0])
        assert result.triggered >= 1
        if after.success:
            assert result.repaired and result.max_displacement >= result.mean_displacement
    assert repaired / len(cases) >= 0.7, f"repaired {repaired}/{len(cases)}"


def test_a_success_is_returned_unchanged():
    rng = np.random.default_rng(3)
    checked = 0
    for i in range(40):
        case = make_case(rng)
        traj = case["trajectory"].copy()
        if i % 2:  # small jitter that keeps the certificate (checked below)
            traj[1:, :2] += rng.normal(0.0, 0.05, size=(HORIZON, 2))
        if not cert(traj, case["task"]).success:
            continue
        checked += 1
        result = repair(traj, case["task"], np.random.default_rng(i))
        np.testing.assert_array_equal(result.trajectory, traj)
        assert (result.triggered, result.repaired, result.max_displacement) == (0, (), 0.0)
        assert cert(result.trajectory, case["task"]).success
    assert checked >= 30


def test_same_seed_same_repair_and_rng_is_used():
    case, bad = perturbed_cases(seed=11, count=1)[0]
    a = repair(bad, case["task"], np.random.default_rng(5))
    b = repair(bad, case["task"], np.random.default_rng(5))
    assert a.trajectory.tobytes() == b.trajectory.tobytes()
    assert a.repaired == b.repaired


def test_a_prediction_far_outside_the_arena_is_handled():
    # An untrained model can predict poses tens of metres away; TSP must still run.
    case, _ = perturbed_cases(seed=3, count=1)[0]
    far = case["trajectory"].copy()
    far[1:, 0] = 40.0
    result = repair(far, case["task"], np.random.default_rng(0), TspConfig(max_repairs=2))
    assert result.trajectory.shape == far.shape
    assert np.all(np.isfinite(result.trajectory))
    assert result.triggered >= 1


def test_heading_spike_is_fixed_without_moving_positions():
    rng = np.random.default_rng(2)
    case = make_case(rng)
    traj = case["trajectory"].copy()
    moving = np.flatnonzero(np.hypot(*np.diff(traj[:, :2], axis=0).T) > 0.1)[3] + 1
    traj[moving, 2] = wrap_angle(traj[moving, 2] + 1.5)
    assert not cert(traj, case["task"]).feasible
    result = repair(traj, case["task"], np.random.default_rng(0))
    after = cert(result.trajectory, case["task"])
    assert after.success
    assert result.max_displacement == 0.0  # only headings changed


def test_stl_window_violation_is_repaired_by_entering_the_zone():
    # The robot passes 0.4 m beside zone B during F[8,14]; nothing else is wrong.
    task = TspTask(
        stl.parse("F[8,14](agent in B)"),
        [Region.rect("B", (0.0, -1.0), (1.0, 1.0))],
        ObstacleField([Obstacle.box("rack", (0.0, 5.0), (6.0, 1.0), 2.0)]),
        ARENA,
        D_MAX,
        DPSI_MAX,
        RADIUS,
    )
    xs = np.clip(-4.0 + 0.4 * np.arange(HORIZON + 1), -8.0, 8.0)
    traj = np.stack([xs, np.full_like(xs, -0.1), np.zeros_like(xs)], axis=1)
    before = cert(traj, task)
    assert before.collision_free and before.feasible and not before.stl_ok
    result = repair(traj, task, np.random.default_rng(0))
    after = cert(result.trajectory, task)
    assert after.success and after.robustness > 0.0


def test_bad_input_raises_clear_errors():
    case, bad = perturbed_cases(seed=13, count=1)[0]
    with pytest.raises(TypeError, match="Generator"):
        repair(bad, case["task"], np.random.RandomState(0))  # noqa: NPY002
    with pytest.raises(ValueError, match=r"\[T\+1, 3\]"):
        repair(bad[:, :2], case["task"], np.random.default_rng(0))
    nan = bad.copy()
    nan[5, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        repair(nan, case["task"], np.random.default_rng(0))
    with pytest.raises(ValueError, match="formula looks at"):
        repair(bad[:40], case["task"], np.random.default_rng(0))
    with pytest.raises(TypeError, match="lacks"):
        repair(bad, object(), np.random.default_rng(0))


@pytest.mark.parametrize(
    "kwargs",
    [{"H": 0}, {"beta": 1.5}, {"M": 0}, {"lambda1": -1.0}, {"k": 0.0}, {"max_repairs": 0}],
)
def test_config_validation(kwargs):
    with pytest.raises(ValueError, match="TspConfig"):
        TspConfig(**kwargs)
