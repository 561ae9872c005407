"""Triangle meshes of floor polygons: the faces an episode's scene and the Rerun views draw.

A footprint (obstacle, zone, arena) is a simple polygon ``[N, 2]`` in either orientation,
convex or not. :func:`triangulate` splits it into triangles; :func:`prism` extrudes it from
the floor into walls and a cap, :func:`flat` lays it at one height, :func:`outline` gives its
boundary. Results are plain arrays and index triples, for any drawing library.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
Triangle = tuple[int, int, int]


def triangulate(polygon: FloatArray) -> list[Triangle]:
    """Ear-clipping triangulation of a simple polygon (either orientation).

    Args:
        polygon: ``[N, 2]`` vertices, ``N >= 3``.

    Returns:
        Index triples into ``polygon``, each counter-clockwise seen from above; a convex
        polygon gives a fan from its first vertex (in its counter-clockwise order).
    """
    pts = polygon
    n = len(pts)
    area = 0.5 * float(
        np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    )
    idx = list(range(n)) if area >= 0 else list(range(n))[::-1]

    def cross(o: int, a: int, b: int) -> float:
        return float(
            (pts[a, 0] - pts[o, 0]) * (pts[b, 1] - pts[o, 1])
            - (pts[a, 1] - pts[o, 1]) * (pts[b, 0] - pts[o, 0])
        )

    def inside(p: int, a: int, b: int, c: int) -> bool:
        return cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0

    tris: list[Triangle] = []
    if all(cross(idx[k - 1], idx[k], idx[(k + 1) % n]) >= 0 for k in range(n)):
        return [(idx[0], idx[k], idx[k + 1]) for k in range(1, n - 1)]  # convex: a fan
    guard = 0
    while len(idx) > 3 and guard < 2 * n * n:
        guard += 1
        m = len(idx)
        for k in range(m):
            a, b, c = idx[k - 1], idx[k], idx[(k + 1) % m]
            if cross(a, b, c) <= 0:
                continue
            if any(inside(p, a, b, c) for p in idx if p not in (a, b, c)):
                continue
            tris.append((a, b, c))
            del idx[k]
            break
        else:  # degenerate polygon: fall back to a fan over what is left
            break
    tris.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
    return tris


def prism(
    polygon: ArrayLike, height: float, *, bottom: bool = False
) -> tuple[FloatArray, list[Triangle]]:
    """A footprint extruded from the floor (``z = 0``) to ``height``.

    Args:
        polygon: ``[N, 2]`` footprint.
        height: Height of the top cap.
        bottom: Also close the bottom (facing down).

    Returns:
        ``[2N, 3]`` vertices (the floor ring, then the top ring) and the triangles: two per
        wall, in the footprint's vertex order, then the top cap (:func:`triangulate`), then
        the bottom cap when asked for.
    """
    poly = np.asarray(polygon, dtype=np.float64)
    n = len(poly)
    vertices = np.empty((2 * n, 3))
    vertices[:n, :2] = poly
    vertices[:n, 2] = 0.0
    vertices[n:, :2] = poly
    vertices[n:, 2] = height
    tris: list[Triangle] = []
    for i in range(n):
        j = (i + 1) % n
        tris += [(i, j, n + j), (i, n + j, n + i)]
    cap = triangulate(poly)
    tris += [(n + a, n + b, n + c) for a, b, c in cap]
    if bottom:
        tris += [(a, c, b) for a, b, c in cap]
    return vertices, tris


def flat(polygon: ArrayLike, z: float) -> tuple[FloatArray, list[Triangle]]:
    """A footprint laid flat at height ``z``, facing up: ``[N, 3]`` vertices and triangles."""
    poly = np.asarray(polygon, dtype=np.float64)
    return outline(poly, z), triangulate(poly)


def outline(polygon: ArrayLike, z: float, *, closed: bool = False) -> FloatArray:
    """The boundary of a footprint at height ``z``: ``[N, 3]`` points (``[N + 1, 3]``, back to
    the first, when ``closed``)."""
    poly = np.asarray(polygon, dtype=np.float64)
    if closed:
        poly = np.vstack([poly, poly[:1]])
    points = np.empty((len(poly), 3))
    points[:, :2] = poly
    points[:, 2] = z
    return points
