"""Footprint meshes: triangulations of concave polygons in either orientation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas import mesh
from schemas.geometry import polygon_signed_distance

L_SHAPE = np.array([(0, 0), (3, 0), (3, 1), (1, 1), (1, 3), (0, 3)], dtype=np.float64)


def _area(pts: np.ndarray) -> float:
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _star(rng: np.random.Generator, n: int) -> np.ndarray:
    ang = np.sort(rng.uniform(0.0, 2.0 * math.pi, n))
    rad = rng.uniform(0.3, 2.0, n)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)


def _check_cover(poly: np.ndarray, tris: list[tuple[int, int, int]]) -> None:
    assert len(tris) == len(poly) - 2
    areas = [_area(poly[list(t)]) for t in tris]
    assert all(a >= -1e-12 for a in areas)  # counter-clockwise from above
    assert sum(areas) == pytest.approx(abs(_area(poly)), rel=1e-9)
    centroids = np.array([poly[list(t)].mean(axis=0) for t in tris])
    assert np.all(polygon_signed_distance(centroids, poly) > 0)  # no triangle outside


@pytest.mark.parametrize("seed", range(20))
def test_concave_polygons_of_both_orientations_are_covered(seed: int) -> None:
    rng = np.random.default_rng(seed)
    poly = _star(rng, int(rng.integers(4, 14)))
    _check_cover(poly, mesh.triangulate(poly))
    _check_cover(poly[::-1].copy(), mesh.triangulate(poly[::-1].copy()))


def test_a_convex_polygon_is_a_fan() -> None:
    square = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], dtype=np.float64)
    assert mesh.triangulate(square) == [(0, 1, 2), (0, 2, 3)]
    assert mesh.triangulate(square[::-1].copy()) == [(3, 2, 1), (3, 1, 0)]


def test_prism_walls_top_and_bottom() -> None:
    n = len(L_SHAPE)
    verts, tris = mesh.prism(L_SHAPE, 2.0)
    assert verts.shape == (2 * n, 3)
    assert np.array_equal(verts[:n, :2], L_SHAPE) and np.all(verts[:n, 2] == 0.0)
    assert np.array_equal(verts[n:, :2], L_SHAPE) and np.all(verts[n:, 2] == 2.0)
    assert len(tris) == 2 * n + (n - 2)
    top = [(a - n, b - n, c - n) for a, b, c in tris[2 * n :]]
    assert top == mesh.triangulate(L_SHAPE)
    _, closed = mesh.prism(L_SHAPE, 2.0, bottom=True)
    assert closed[: len(tris)] == tris
    assert closed[len(tris) :] == [(a, c, b) for a, b, c in top]  # facing down


def test_flat_and_outline() -> None:
    verts, tris = mesh.flat(L_SHAPE, 0.5)
    assert np.array_equal(verts[:, :2], L_SHAPE) and np.all(verts[:, 2] == 0.5)
    assert tris == mesh.triangulate(L_SHAPE)
    loop = mesh.outline(L_SHAPE, 0.1, closed=True)
    assert loop.shape == (len(L_SHAPE) + 1, 3) and np.array_equal(loop[0], loop[-1])
    assert np.array_equal(mesh.outline(L_SHAPE, 0.1), loop[:-1])
