import numpy as np
import pytest

from schemas.certify import certify, step_limits
from schemas.geometry import Arena, Obstacle, Region

REGIONS = [Region.rect("B", (5.0, 0.0), (2.0, 2.0)), Region.circle("A", (-5.0, 0.0), 1.0)]
RACK = Obstacle.box("rack", (0.0, 3.0), (2.0, 2.0), 2.0)  # x in [-1, 1], y in [2, 4]
LIMITS = dict(d_max=1.5, dpsi_max=0.6, robot_radius=0.3)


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
