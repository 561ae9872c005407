import numpy as np
import pytest

from schemas.certify import (
    AUTHORS_ARENA_INSET,
    AUTHORS_MAX_STEP,
    AUTHORS_MAX_TURN,
    certify,
    certify_authors,
    step_limits,
    waypoints_clear,
)
from schemas.geometry import Arena, Obstacle, ObstacleField, Region

REGIONS = [Region.rect("B", (5.0, 0.0), (2.0, 2.0)), Region.circle("A", (-5.0, 0.0), 1.0)]
RACK = Obstacle.box("rack", (0.0, 3.0), (2.0, 2.0), 2.0)  # x in [-1, 1], y in [2, 4]
LIMITS = dict(d_max=1.5, dpsi_max=0.6, robot_radius=0.3)
ARENA = Arena()


def straight(x0: float, x1: float, y: float = 0.0, n: int = 81) -> np.ndarray:
    xs = np.linspace(x0, x1, n)
    return np.column_stack([xs, np.full(n, y), np.zeros(n)])


def test_passing_trajectory():
    traj = straight(0.0, 5.0)  # ends at the centre of B
    cert = certify(traj, "F[70,80](agent in B)", REGIONS, [RACK], Arena(), **LIMITS)
    assert cert.success and cert.expert_ok()
    assert cert.robustness == pytest.approx(1.0)
    assert cert.max_step == pytest.approx(5.0 / 80)


def test_outside_zone_for_whole_window_fails_exactly():
    # 5 cm left of B's edge (x = 4) during the whole window: exact ρ = −0.05.
    traj = straight(3.95, 3.95)
    traj[:11, 0] = np.linspace(0.0, 3.95, 11)
    cert = certify(traj, "F[10,40](agent in B)", REGIONS, [RACK], Arena(), **LIMITS)
    assert cert.robustness == pytest.approx(-0.05)
    assert not cert.stl_ok and not cert.success
    assert cert.collision_free and cert.feasible


def test_clipping_a_rack_corner_between_waypoints_fails():
    # One 1.34 m step cuts the rack's corner (1, 2); both of its waypoints are 0.5 m clear.
    traj = np.zeros((81, 3))
    traj[:41, :2] = (1.5, 2.45)
    traj[41:, :2] = (0.55, 1.5)
    assert np.hypot(*(traj[41, :2] - traj[40, :2])) < 1.5
    assert min(RACK.signed_distance(traj[[40, 41], :2])) < -0.49
    cert = certify(traj, "F[0,80](agent in A)", REGIONS, [RACK], Arena(), **LIMITS)
    assert cert.feasible
    assert not cert.collision_free and not cert.success
    # The segment passes 3.5 cm outside the corner: the disc overlaps the rack by 26.5 cm.
    assert cert.min_clearance == pytest.approx(0.05 / np.sqrt(2) - 0.3)


def test_exceeding_the_step_limit_is_infeasible():
    traj = straight(0.0, 5.0)
    traj[50:, 0] += 1.6  # one 1.66 m step
    cert = certify(traj, "F[0,80](agent in B)", REGIONS, [RACK], Arena(), **LIMITS)
    assert cert.stl_ok and cert.collision_free
    assert not cert.feasible and not cert.success
    assert cert.max_step == pytest.approx(1.6 + 5.0 / 80)


def test_turn_limit_uses_wrapped_angles():
    traj = straight(0.0, 1.0)
    traj[:, 2] = np.where(np.arange(81) % 2 == 0, 3.1, -3.1)  # 0.083 rad across ±π
    assert step_limits(traj)[1] == pytest.approx(2 * np.pi - 6.2)
    traj[40:, 2] = 0.7
    traj[:40, 2] = 0.0
    assert not certify(traj, "F[0,80](agent in B)", REGIONS, [], Arena(), **LIMITS).feasible


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="shape"):
        certify(np.zeros((81, 2)), "F[0,1](agent in B)", REGIONS, [], Arena(), **LIMITS)
    with pytest.raises(ValueError, match="looks at t=80"):
        certify(np.zeros((10, 3)), "F[0,80](agent in B)", REGIONS, [], Arena(), **LIMITS)


# -- the authors' test-script criteria (success_authors) ---------------------------------------


def both(traj: np.ndarray, formula: str, obstacles=(RACK,), arena: Arena = ARENA):
    strict = certify(traj, formula, REGIONS, list(obstacles), arena, **LIMITS)
    authors = certify_authors(traj, formula, REGIONS, list(obstacles), arena)
    assert authors.robustness == strict.robustness and authors.stl_ok == strict.stl_ok
    return strict, authors


def legs(*points: tuple[float, float], n: int = 81) -> np.ndarray:
    """Poses along straight legs through ``points`` in 0.25 m steps, then a dwell; yaw 0."""
    xy = [np.asarray(points[0], dtype=float)]
    for a, b in zip(points[:-1], points[1:], strict=True):
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        k = max(1, int(np.ceil(np.hypot(*(b - a)) / 0.25)))
        xy += [a + (b - a) * i / k for i in range(1, k + 1)]
    assert len(xy) <= n
    xy += [xy[-1]] * (n - len(xy))
    return np.column_stack([np.array(xy), np.zeros(n)])


def test_the_authors_tolerances_are_the_scripts():
    assert (AUTHORS_MAX_STEP, AUTHORS_MAX_TURN, AUTHORS_ARENA_INSET) == (1.65, 0.75, 0.5)


def test_disc_grazing_a_rack_between_clear_waypoints_passes_only_the_authors_criteria():
    # Along y = 1.8, 0.2 m below the rack (y >= 2): the point robot is clear, the 0.3 m disc not.
    traj = legs((-3.0, 1.8), (3.0, 1.8), (5.0, 0.0))
    strict, authors = both(traj, "F[60,80](agent in B)")
    assert strict.stl_ok and strict.feasible and not strict.collision_free
    assert strict.min_clearance == pytest.approx(0.2 - 0.3)
    assert not strict.success
    assert authors.collision_free and authors.feasible and authors.success


def test_segment_cutting_a_rack_corner_passes_only_the_authors_criteria():
    # (1.2, 2.3) and (0.7, 1.8) lie outside the rack; the 0.71 m step between them crosses it.
    traj = np.zeros((81, 3))
    traj[:41, :2] = (1.2, 2.3)
    traj[41:, :2] = legs((0.7, 1.8), (5.0, 0.0), n=40)[:, :2]
    assert ObstacleField([RACK]).clearance(traj[:, :2]).min() > 0.0
    strict, authors = both(traj, "F[70,80](agent in B)")
    assert strict.stl_ok and strict.feasible
    assert not strict.collision_free and strict.min_clearance == pytest.approx(-0.3)
    assert authors.success


def test_a_waypoint_inside_a_rack_fails_both():
    traj = legs((-3.0, 1.8), (0.0, 2.5), (0.0, 1.5), (5.0, 0.0))
    strict, authors = both(traj, "F[60,80](agent in B)")
    assert not strict.collision_free and not authors.collision_free
    assert authors.stl_ok and authors.feasible and not authors.success
    # A waypoint exactly on the rack's edge collides too (closed polygons).
    assert not waypoints_clear([(0.0, 2.0)], [RACK], Arena())[0]
    assert waypoints_clear([(0.0, 1.99)], [RACK], Arena())[0]


def step_to_b(step: float) -> np.ndarray:
    """Creeps from x = 0 to 5 − step, jumps ``step`` m into the centre of B, dwells."""
    traj = np.zeros((81, 3))
    traj[:50, 0] = np.linspace(0.0, 5.0 - step, 50)
    traj[50:, 0] = 5.0
    return traj


def test_a_1_6_m_step_passes_the_authors_criteria_but_not_d_max():
    strict, authors = both(step_to_b(1.6), "F[60,80](agent in B)", obstacles=())
    assert authors.max_step == pytest.approx(1.6)
    assert strict.stl_ok and strict.collision_free and not strict.feasible
    assert authors.feasible and authors.success
    strict, authors = both(step_to_b(1.65), "F[60,80](agent in B)", obstacles=())
    assert authors.success and not strict.success
    strict, authors = both(step_to_b(1.7), "F[60,80](agent in B)", obstacles=())
    assert not authors.feasible and not authors.success and not strict.feasible


def test_turns_between_0_6_and_0_75_rad_pass_only_the_authors_criteria():
    traj = straight(0.0, 5.0)
    traj[40:, 2] = 0.7
    strict, authors = both(traj, "F[70,80](agent in B)", obstacles=())
    assert not strict.feasible and authors.feasible and authors.success
    assert authors.max_turn == pytest.approx(0.7)
    traj[40:, 2] = 0.8
    assert not certify_authors(traj, "F[70,80](agent in B)", REGIONS, [], Arena()).feasible
    # Wrapped: 3.1 to −3.1 is a turn of 0.083 rad.
    traj[:, 2] = np.where(np.arange(81) % 2 == 0, 3.1, -3.1)
    assert certify_authors(traj, "F[70,80](agent in B)", REGIONS, [], Arena()).feasible


def test_waypoints_must_stay_half_a_metre_inside_the_walls():
    # 9.6 m east: 0.4 m from the wall clears the 0.3 m disc, but not the ±9.5 m arena.
    out = legs((5.0, 0.0), (9.6, 0.0))
    strict, authors = both(out, "F[0,10](agent in B)")
    assert strict.success and strict.collision_free
    assert not authors.collision_free and not authors.success
    assert authors.min_wall_margin == pytest.approx(-0.1)
    strict, authors = both(legs((5.0, 0.0), (9.5, 0.0)), "F[0,10](agent in B)")
    assert authors.success and authors.min_wall_margin == pytest.approx(0.0)
    # The inset is relative to the walls of any arena, not fixed at ±9.5 m.
    wide = Arena(x_min=-10.0, x_max=30.0, y_min=-10.0, y_max=10.0)
    assert waypoints_clear([(29.4, 0.0), (-9.5, 9.5)], [], wide)[0]
    assert not waypoints_clear([(29.6, 0.0)], [], wide)[0]
    assert not waypoints_clear([(0.0, -9.6)], [], wide)[0]


def test_robustness_is_shared_and_decides_both():
    traj = straight(3.95, 3.95)
    traj[:11, 0] = np.linspace(0.0, 3.95, 11)
    strict, authors = both(traj, "F[10,40](agent in B)")
    assert authors.robustness == pytest.approx(-0.05)
    assert authors.collision_free and authors.feasible and not authors.success


def test_authors_check_refuses_bad_input():
    with pytest.raises(ValueError, match="shape"):
        certify_authors(np.zeros((81, 2)), "F[0,1](agent in B)", REGIONS, [], Arena())
    with pytest.raises(ValueError, match="non-finite"):
        certify_authors(np.full((81, 3), np.nan), "F[0,1](agent in B)", REGIONS, [], Arena())
    with pytest.raises(ValueError, match="looks at t=80"):
        certify_authors(np.zeros((10, 3)), "F[0,80](agent in B)", REGIONS, [], Arena())
    with pytest.raises(ValueError, match="inset"):
        waypoints_clear([(0.0, 0.0)], [], Arena(), inset=10.0)
