"""Planar geometry of the warehouse: arena, task regions, obstacles, signed distances.

Conventions: a signed distance is positive inside a shape and negative outside;
its magnitude is the Euclidean distance to the shape's boundary. Every function here is
vectorised over leading point dimensions: ``points`` has shape ``[..., 2]`` and the result
``[...]``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
Point = tuple[float, float]
Color = tuple[float, float, float, float]

#: Number of vertices used when a circle has to be written or drawn as a polygon.
CIRCLE_POLYGON_VERTICES = 64


class Shape(enum.IntEnum):
    """Shape of a task region (values match the ``Region.Shape`` enum of the protobuf schema)."""

    CIRCLE = 1
    RECT = 2
    POLYGON = 3


def _as_points(points: ArrayLike) -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.shape[-1:] != (2,):
        raise ValueError(f"points must have shape [..., 2], got {arr.shape}")
    return arr


def _as_vertices(vertices: ArrayLike) -> tuple[Point, ...]:
    arr = np.asarray(vertices, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 3:
        raise ValueError(f"a polygon needs at least 3 vertices of shape [N, 2], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("polygon vertices must be finite")
    return tuple((float(x), float(y)) for x, y in arr)


def point_segment_distance(points: ArrayLike, a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Distance of ``points [..., 2]`` to the segments ``a``–``b`` (broadcast together)."""
    p = _as_points(points)
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ab = b - a
    denom = np.einsum("...i,...i->...", ab, ab)
    ap = p - a
    s = np.einsum("...i,...i->...", ap, ab) / np.where(denom > 0.0, denom, 1.0)
    s = np.clip(s, 0.0, 1.0)
    closest = a + s[..., None] * ab
    return np.hypot(*np.moveaxis(p - closest, -1, 0))


def _points_in_polygon(p: FloatArray, verts: FloatArray) -> NDArray[np.bool_]:
    """Even-odd test of ``p [..., 2]`` against one polygon ``verts [N, 2]``."""
    x = p[..., 0][..., None]
    y = p[..., 1][..., None]
    x0, y0 = verts[:, 0], verts[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return np.logical_xor.reduce(crosses & (x < x_at), axis=-1)


def polygon_signed_distance(points: ArrayLike, vertices: ArrayLike) -> FloatArray:
    """Signed distance of ``points [..., 2]`` to a simple polygon, positive inside."""
    p = _as_points(points)
    verts = np.asarray(vertices, dtype=np.float64)
    a = verts
    b = np.roll(verts, -1, axis=0)
    dist = point_segment_distance(p[..., None, :], a, b).min(axis=-1)
    inside = _points_in_polygon(p, verts)
    return np.where(inside, dist, -dist)


def oriented_box(center: Point, size: Point, yaw: float = 0.0) -> tuple[Point, ...]:
    """The four corners (counter-clockwise) of a ``size`` (length, width) box rotated by ``yaw``."""
    cx, cy = center
    hx, hy = size[0] / 2.0, size[1] / 2.0
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
    return tuple((cx + c * x - s * y, cy + s * x + c * y) for x, y in corners)


@dataclass(frozen=True)
class Arena:
    """The walled rectangle the robot lives in (metres, world frame)."""

    x_min: float = -10.0  # west wall
    x_max: float = 10.0  # east wall
    y_min: float = -10.0  # south wall
    y_max: float = 10.0  # north wall

    def __post_init__(self) -> None:
        if not (self.x_min < self.x_max and self.y_min < self.y_max):
            raise ValueError(f"arena bounds must satisfy min < max, got {self}")

    @property
    def size(self) -> Point:
        return (self.x_max - self.x_min, self.y_max - self.y_min)

    def signed_distance(self, points: ArrayLike) -> FloatArray:
        """Distance to the nearest wall, positive inside the arena."""
        return _rect_signed_distance(
            _as_points(points), self.x_min, self.y_min, self.x_max, self.y_max
        )


def _rect_signed_distance(p: FloatArray, x0: float, y0: float, x1: float, y1: float) -> FloatArray:
    x, y = p[..., 0], p[..., 1]
    inside = np.minimum.reduce([x - x0, x1 - x, y - y0, y1 - y])
    dx = np.maximum.reduce([x0 - x, np.zeros_like(x), x - x1])
    dy = np.maximum.reduce([y0 - y, np.zeros_like(y), y - y1])
    return np.where(inside >= 0.0, inside, -np.hypot(dx, dy))


@dataclass(frozen=True)
class Region:
    """A named task region (zone) on the floor.

    Build one with :meth:`circle`, :meth:`rect` or :meth:`polygon`. Rectangles are
    axis-aligned, as the STL predicate of the format is.
    """

    name: str  # region id used in formulas, e.g. "A"
    shape: Shape  # circle, axis-aligned rectangle or simple polygon
    center: Point  # centre (circle, rectangle) or vertex centroid (polygon)
    radius: float = 0.0  # circles only
    size: Point = (0.0, 0.0)  # rectangles only: extent along x and y
    vertices: tuple[Point, ...] = ()  # polygons only
    color: Color = (1.0, 1.0, 1.0, 1.0)  # floor marking colour, RGBA in 0..1

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ValueError(f"region name must be an identifier, got {self.name!r}")
        if self.shape is Shape.CIRCLE and not self.radius > 0:
            raise ValueError(f"region {self.name}: circle radius must be positive")
        if self.shape is Shape.RECT and not (self.size[0] > 0 and self.size[1] > 0):
            raise ValueError(f"region {self.name}: rectangle size must be positive")
        if self.shape is Shape.POLYGON and len(self.vertices) < 3:
            raise ValueError(f"region {self.name}: polygon needs at least 3 vertices")
        if any(not 0.0 <= c <= 1.0 for c in self.color) or len(self.color) != 4:
            raise ValueError(f"region {self.name}: color must be 4 values in 0..1")

    @classmethod
    def circle(cls, name: str, center: Point, radius: float, color: Color = (1, 1, 1, 1)) -> Region:
        return cls(
            name,
            Shape.CIRCLE,
            (float(center[0]), float(center[1])),
            radius=float(radius),
            color=tuple(float(c) for c in color),
        )  # type: ignore[arg-type]

    @classmethod
    def rect(cls, name: str, center: Point, size: Point, color: Color = (1, 1, 1, 1)) -> Region:
        return cls(
            name,
            Shape.RECT,
            (float(center[0]), float(center[1])),
            size=(float(size[0]), float(size[1])),
            color=tuple(float(c) for c in color),
        )  # type: ignore[arg-type]

    @classmethod
    def polygon(cls, name: str, vertices: ArrayLike, color: Color = (1, 1, 1, 1)) -> Region:
        verts = _as_vertices(vertices)
        centroid = tuple(float(v) for v in np.mean(np.asarray(verts), axis=0))
        return cls(
            name,
            Shape.POLYGON,
            centroid,
            vertices=verts,  # type: ignore[arg-type]
            color=tuple(float(c) for c in color),
        )  # type: ignore[arg-type]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(x_min, y_min, x_max, y_max)`` of the region."""
        v = self.as_polygon()
        return (
            float(v[:, 0].min()),
            float(v[:, 1].min()),
            float(v[:, 0].max()),
            float(v[:, 1].max()),
        )

    def signed_distance(self, points: ArrayLike) -> FloatArray:
        """The predicate function μ of ``agent in <name>``: positive inside."""
        p = _as_points(points)
        if self.shape is Shape.CIRCLE:
            return self.radius - np.hypot(p[..., 0] - self.center[0], p[..., 1] - self.center[1])
        if self.shape is Shape.RECT:
            hx, hy = self.size[0] / 2.0, self.size[1] / 2.0
            cx, cy = self.center
            return _rect_signed_distance(p, cx - hx, cy - hy, cx + hx, cy + hy)
        return polygon_signed_distance(p, self.vertices)

    def as_polygon(self, n: int = CIRCLE_POLYGON_VERTICES) -> FloatArray:
        """Vertices ``[N, 2]`` (counter-clockwise); a circle as a regular ``n``-gon."""
        if self.shape is Shape.CIRCLE:
            ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
            return np.stack(
                [
                    self.center[0] + self.radius * np.cos(ang),
                    self.center[1] + self.radius * np.sin(ang),
                ],
                axis=-1,
            )
        if self.shape is Shape.RECT:
            return np.asarray(oriented_box(self.center, self.size), dtype=np.float64)
        return np.asarray(self.vertices, dtype=np.float64)


@dataclass(frozen=True)
class Obstacle:
    """A rack, shelf, pallet or wall: a 2-D footprint polygon extruded to ``height``."""

    kind: str  # "rack", "shelf", "pallet", "wall", ...
    vertices: tuple[Point, ...]  # footprint, counter-clockwise, metres
    height: float  # metres above the floor

    def __post_init__(self) -> None:
        object.__setattr__(self, "vertices", _as_vertices(self.vertices))
        if not self.height > 0:
            raise ValueError(f"obstacle height must be positive, got {self.height}")

    @classmethod
    def box(
        cls, kind: str, center: Point, size: Point, height: float, yaw: float = 0.0
    ) -> Obstacle:
        return cls(kind, oriented_box(center, size, yaw), float(height))

    @property
    def polygon(self) -> FloatArray:
        return np.asarray(self.vertices, dtype=np.float64)

    def signed_distance(self, points: ArrayLike) -> FloatArray:
        """Positive inside the footprint, negative (minus the clearance) outside."""
        return polygon_signed_distance(points, self.vertices)


def _segments_intersect(
    p1: FloatArray, p2: FloatArray, q1: FloatArray, q2: FloatArray
) -> NDArray[np.bool_]:
    """Whether segments p1–p2 and q1–q2 intersect (touching counts), broadcast together."""

    def orient(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
        return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
            c[..., 0] - a[..., 0]
        )

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    proper = (
        ((d1 > 0) != (d2 > 0))
        & ((d3 > 0) != (d4 > 0))
        & (d1 != 0)
        & (d2 != 0)
        & (d3 != 0)
        & (d4 != 0)
    )
    return proper


class ObstacleField:
    """All obstacles of a layout stacked for fast vectorised distance queries."""

    def __init__(self, obstacles: Iterable[Obstacle]) -> None:
        self.obstacles: tuple[Obstacle, ...] = tuple(obstacles)
        starts, ends = [], []
        for ob in self.obstacles:
            v = ob.polygon
            starts.append(v)
            ends.append(np.roll(v, -1, axis=0))
        self._a = np.concatenate(starts) if starts else np.zeros((0, 2))
        self._b = np.concatenate(ends) if ends else np.zeros((0, 2))

    def __len__(self) -> int:
        return len(self.obstacles)

    def clearance(self, points: ArrayLike) -> FloatArray:
        """Signed distance to the nearest obstacle: positive in free space, negative inside one."""
        p = _as_points(points)
        if not self.obstacles:
            return np.full(p.shape[:-1], np.inf)
        dist = point_segment_distance(p[..., None, :], self._a, self._b).min(axis=-1)
        inside = np.zeros(p.shape[:-1], dtype=bool)
        for ob in self.obstacles:
            inside |= _points_in_polygon(p, ob.polygon)
        return np.where(inside, -dist, dist)

    def segment_clearance(self, starts: ArrayLike, ends: ArrayLike) -> FloatArray:
        """Distance from each segment ``starts[i]``–``ends[i]`` to the nearest obstacle.

        Zero when a segment touches, crosses or lies inside an obstacle, so a disc of radius
        ``r`` swept along the segment is collision-free iff the result is greater than ``r``.
        """
        s = _as_points(starts)
        e = _as_points(ends)
        if not self.obstacles:
            return np.full(s.shape[:-1], np.inf)
        s3, e3 = s[..., None, :], e[..., None, :]
        d = np.minimum.reduce(
            [
                point_segment_distance(s3, self._a, self._b),
                point_segment_distance(e3, self._a, self._b),
                point_segment_distance(self._a, s3, e3),
                point_segment_distance(self._b, s3, e3),
            ]
        ).min(axis=-1)
        crossing = _segments_intersect(s3, e3, self._a, self._b).any(axis=-1)
        inside = np.zeros(s.shape[:-1], dtype=bool)
        for ob in self.obstacles:
            inside |= _points_in_polygon(s, ob.polygon)
        return np.where(crossing | inside, 0.0, d)


@dataclass(frozen=True)
class SweptCheck:
    """The result of sweeping the robot's footprint disc along a polyline."""

    min_clearance: float  # min over segments of (distance to obstacles or walls) − radius
    collision_free: bool  # the disc never touches an obstacle and stays inside the arena
    segment_clearance: FloatArray = field(repr=False)  # per segment, same convention


def swept_check(
    waypoints: ArrayLike,
    obstacles: ObstacleField | Sequence[Obstacle],
    arena: Arena,
    radius: float,
) -> SweptCheck:
    """Sweep a disc of ``radius`` along straight segments between ``waypoints [K, 2+]``.

    A waypoint array of poses ``[K, 3]`` is accepted (yaw is ignored). The arena is convex,
    so the swept disc stays inside iff every waypoint is at least ``radius`` from the walls.
    """
    pts = np.asarray(waypoints, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] < 1 or pts.shape[1] < 2:
        raise ValueError(f"waypoints must have shape [K, 2] or [K, 3], got {pts.shape}")
    xy = pts[:, :2]
    field_ = obstacles if isinstance(obstacles, ObstacleField) else ObstacleField(obstacles)
    starts, ends = (xy[:-1], xy[1:]) if len(xy) > 1 else (xy, xy)
    seg = field_.segment_clearance(starts, ends)
    wall = arena.signed_distance(xy)
    wall_seg = np.minimum(wall[:-1], wall[1:]) if len(xy) > 1 else wall
    clearance = np.minimum(seg, wall_seg) - radius
    min_c = float(clearance.min())
    return SweptCheck(
        min_clearance=min_c, collision_free=bool(min_c > 0.0), segment_clearance=clearance
    )


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Wrap angles to (−π, π]."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.remainder(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(wrapped == -np.pi, np.pi, wrapped)
