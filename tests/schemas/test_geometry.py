import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.geometry import (
    Arena,
    Obstacle,
    ObstacleField,
    Region,
    Shape,
    oriented_box,
    point_segment_distance,
    polygon_signed_distance,
    swept_check,
    wrap_angle,
)

coord = st.floats(-12, 12, allow_nan=False)


def test_rect_predicate_matches_design_formula():
    r = Region.rect("B", (1.0, 2.0), (2.0, 4.0))  # x in [0, 2], y in [0, 4]
    pts = np.array([[1.0, 2.0], [0.5, 3.9], [3.0, 2.0], [-1.0, -1.0], [3.0, 5.0]])
    x, y = pts[:, 0], pts[:, 1]
    inside = np.minimum.reduce([x - 0, 2 - x, y - 0, 4 - y])
    outside = -np.hypot(
        np.maximum.reduce([0 - x, 0 * x, x - 2]), np.maximum.reduce([0 - y, 0 * y, y - 4])
    )
    expected = np.where(inside >= 0, inside, outside)
    np.testing.assert_allclose(r.signed_distance(pts), expected)
    np.testing.assert_allclose(
        r.signed_distance(pts), [1.0, 0.1, -1.0, -math.sqrt(2), -math.sqrt(2)]
    )


def test_circle_predicate():
    c = Region.circle("A", (0.0, 0.0), 1.5)
    np.testing.assert_allclose(c.signed_distance([[0, 0], [1.5, 0], [0, 3]]), [1.5, 0.0, -1.5])


@settings(max_examples=200, deadline=None)
@given(coord, coord)
def test_polygon_region_agrees_with_rect(x, y):
    rect = Region.rect("D", (0.5, -1.0), (3.0, 1.2))
    poly = Region.polygon("P", rect.as_polygon())
    assert poly.shape is Shape.POLYGON
    assert poly.signed_distance([x, y]) == pytest.approx(rect.signed_distance([x, y]), abs=1e-9)


def test_polygon_signed_distance_concave():
    # An L shape: the notch at (1.5, 1.5) is outside.
    verts = [(0, 0), (3, 0), (3, 1), (1, 1), (1, 3), (0, 3)]
    sd = polygon_signed_distance([[0.5, 0.5], [2.0, 2.0], [0.5, 2.5]], verts)
    np.testing.assert_allclose(sd, [0.5, -1.0, 0.5])


def test_batched_shapes_are_preserved():
    c = Region.circle("A", (0.0, 0.0), 1.0)
    pts = np.zeros((4, 81, 2))
    assert c.signed_distance(pts).shape == (4, 81)
    field = ObstacleField([Obstacle.box("rack", (3, 3), (1, 1), 2.0)])
    assert field.clearance(pts).shape == (4, 81)


def test_region_validation():
    with pytest.raises(ValueError, match="radius"):
        Region.circle("A", (0, 0), 0.0)
    with pytest.raises(ValueError, match="identifier"):
        Region.circle("not a name", (0, 0), 1.0)
    with pytest.raises(ValueError, match="3 vertices"):
        Region.polygon("P", [(0, 0), (1, 1)])
    with pytest.raises(ValueError, match="min < max"):
        Arena(1, 0, 0, 1)
    with pytest.raises(ValueError, match="height"):
        Obstacle.box("rack", (0, 0), (1, 1), 0.0)


def test_oriented_box_is_rotated_rectangle():
    corners = np.array(oriented_box((1.0, 1.0), (2.0, 1.0), math.pi / 2))
    np.testing.assert_allclose(sorted(corners[:, 0]), [0.5, 0.5, 1.5, 1.5], atol=1e-12)
    np.testing.assert_allclose(sorted(corners[:, 1]), [0.0, 0.0, 2.0, 2.0], atol=1e-12)


def test_obstacle_clearance_sign():
    field = ObstacleField([Obstacle.box("rack", (0, 0), (2, 2), 2.0)])
    np.testing.assert_allclose(field.clearance([[0, 0], [3, 0], [0.5, 0]]), [-1.0, 2.0, -0.5])


def test_swept_check_catches_a_step_that_jumps_a_thin_wall():
    wall = Obstacle.box("wall", (0.0, 0.0), (0.37, 4.0), 1.0)
    arena = Arena()
    # Both waypoints are well clear of the wall; only the segment between them crosses it.
    jump = np.array([[-0.825, 0.0, 0.0], [0.825, 0.0, 0.0]])
    assert np.hypot(*(jump[1, :2] - jump[0, :2])) == pytest.approx(1.65)
    assert ObstacleField([wall]).clearance(jump[:, :2]).min() > 0.3
    result = swept_check(jump, [wall], arena, 0.3)
    assert not result.collision_free
    assert result.min_clearance == pytest.approx(-0.3)


def test_swept_check_catches_a_clipped_corner_between_waypoints():
    rack = Obstacle.box("rack", (0.0, 0.0), (2.0, 2.0), 2.0)
    # Passes diagonally by the corner (1, 1): waypoints are 0.9 m away, the segment only 0.21 m.
    path = np.array([[1.9, 0.4], [0.4, 1.9]])
    d_mid = math.hypot(1.15 - 1.0, 1.15 - 1.0)
    assert ObstacleField([rack]).clearance(path).min() > 0.8
    result = swept_check(path, [rack], Arena(), 0.3)
    assert result.min_clearance == pytest.approx(d_mid - 0.3)
    assert not result.collision_free


def test_swept_check_free_path_and_arena_wall():
    rack = Obstacle.box("rack", (0.0, 0.0), (2.0, 2.0), 2.0)
    free = swept_check([[-3, -3], [3, -3], [3, 3]], [rack], Arena(), 0.3)
    assert free.collision_free
    assert free.min_clearance == pytest.approx(2.0 - 0.3)
    near_wall = swept_check([[9.5, 0.0], [9.8, 0.0]], [rack], Arena(), 0.3)
    assert not near_wall.collision_free
    assert near_wall.min_clearance == pytest.approx(0.2 - 0.3)


@settings(max_examples=150, deadline=None)
@given(coord, coord, coord, coord)
def test_segment_clearance_bounds_dense_sampling(x0, y0, x1, y1):
    obstacles = [
        Obstacle.box("rack", (0, 0), (4, 1), 2.0, yaw=0.3),
        Obstacle.box("pallet", (5, 5), (1.2, 1.2), 0.2),
    ]
    field = ObstacleField(obstacles)
    exact = field.segment_clearance([[x0, y0]], [[x1, y1]])[0]
    s = np.linspace(0, 1, 2001)[:, None]
    samples = np.array([x0, y0]) + s * (np.array([x1, y1]) - np.array([x0, y0]))
    sampled = np.maximum(field.clearance(samples), 0).min()
    step = math.hypot(x1 - x0, y1 - y0) / 2000
    assert exact <= sampled + 1e-9
    assert exact >= sampled - step - 1e-9


def test_point_segment_distance_degenerate_segment():
    assert point_segment_distance([3.0, 4.0], [0.0, 0.0], [0.0, 0.0]) == pytest.approx(5.0)


def test_wrap_angle_range():
    a = wrap_angle(np.linspace(-10, 10, 1001))
    assert np.all(a > -math.pi) and np.all(a <= math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
