"""Procedural warehouse layouts: racks, pallets, the four task zones and the camera rig.

A layout is pure geometry plus appearance parameters; nothing here renders. Four families
are generated from per-family ranges:

- ``id``: three parallel rack rows along x, zones in the aisles between rows;
- ``ood1``: the same racks, zones in slots ``id`` never uses (perimeter corridors, row ends);
- ``ood2``: rack rows rotated 90° (along y), optionally with racks along the north/south walls;
- ``ood3``: a grid of short shelving islands (obstacle kind ``shelf``), floor, rack colours and
  lighting drawn from ranges disjoint from ``id``'s.

Arena walls are not stored as obstacles: the arena rectangle bounds the drivable space and the
swept check enforces it. Every accepted layout has its zones fully drivable (≥ robot radius
from obstacles and walls), non-overlapping, all free space connected for the robot's footprint,
and every drivable floor cell seen unoccluded by at least one camera.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from datagen.render import CameraModel, CameraRigConfig, make_camera_rig
from schemas.geometry import Arena, Obstacle, Region, Shape

FAMILIES: tuple[str, ...] = ("id", "ood1", "ood2", "ood3")
ZONE_NAMES: tuple[str, ...] = ("A", "B", "C", "D")
WHITE: tuple[float, float, float, float] = (0.95, 0.95, 0.95, 1.0)
GREEN: tuple[float, float, float, float] = (0.10, 0.72, 0.22, 1.0)
#: Racks at least this long are "rows"; shelving islands are shorter.
LONG_RACK_M = 5.0

RGB = tuple[float, float, float]
Range = tuple[float, float]


class LayoutError(RuntimeError):
    """No valid layout could be drawn within the attempt budget."""


def _check_range(name: str, r: Range, lo: float = 0.0) -> None:
    if len(r) != 2 or not (lo <= r[0] <= r[1]) or not all(map(math.isfinite, r)):
        raise ValueError(f"{name} must be a (min, max) range with {lo} <= min <= max, got {r}")


@dataclass(frozen=True)
class LayoutConfig:
    """Generator parameters shared by all families (family-specific ranges are named so)."""

    arena_size: tuple[float, float] = (20.0, 20.0)  # arena extent (x, y) in metres, centred at 0
    robot_radius: float = 0.3  # footprint disc radius for clearance, connectivity, coverage
    zone_margin: float = 0.05  # clearance of a zone from obstacles/walls beyond the robot radius
    zone_gap: float = 0.5  # minimum distance between the boundaries of two zones
    circle_radius: Range = (0.8, 1.05)  # radius of zones A and C (m)
    square_side: Range = (1.5, 2.0)  # side of zone B (m)
    rect_long: Range = (2.3, 2.8)  # long side of zone D (m)
    rect_short: Range = (1.4, 1.7)  # short side of zone D (m); < rect_long keeps D non-square
    rack_length: Range = (11.0, 12.5)  # id/ood1 rack row length (m)
    rack_depth: Range = (1.0, 1.4)  # rack row depth (m), all rack families
    rack_height: Range = (2.0, 2.5)  # rack height (m), id/ood1/ood2
    aisle_width: Range = (3.0, 3.4)  # free width between adjacent rack rows (m)
    rotated_length: Range = (10.0, 13.0)  # ood2 row length along y (m)
    wall_rack_depth: Range = (0.8, 1.0)  # ood2 racks along the walls (m)
    island_length: Range = (2.4, 3.6)  # ood3 shelving island length (m), < LONG_RACK_M
    island_depth: Range = (1.0, 1.3)  # ood3 shelving island depth (m)
    island_height: Range = (1.5, 1.9)  # ood3 shelving island height (m)
    pallets: tuple[int, int] = (1, 4)  # number of scattered pallets, inclusive range
    grid_cell: float = 0.1  # occupancy-grid cell for the connectivity check (m)
    coverage_cell: float = 0.25  # floor-grid cell for the camera coverage check (m)
    max_attempts: int = 60  # layouts drawn before giving up with LayoutError
    zone_attempts: int = 200  # positions tried per zone before redrawing the layout
    coverage: str = "geometric"  # "geometric" (ray casting) or "rendered" (rendered depth)
    cameras: CameraRigConfig = field(default_factory=CameraRigConfig)  # ceiling camera rig

    def __post_init__(self) -> None:
        if not (len(self.arena_size) == 2 and min(self.arena_size) >= 8.0):
            raise ValueError(f"arena_size must be two extents >= 8 m, got {self.arena_size}")
        if not 0.0 < self.robot_radius < 1.0:
            raise ValueError(f"robot_radius must be in (0, 1) m, got {self.robot_radius}")
        if self.zone_margin < 0.0 or self.zone_gap < 0.0:
            raise ValueError("zone_margin and zone_gap must be non-negative")
        for name in (
            "circle_radius",
            "square_side",
            "rect_long",
            "rect_short",
            "rack_depth",
            "rack_height",
            "aisle_width",
            "wall_rack_depth",
            "island_depth",
            "island_height",
        ):
            _check_range(name, getattr(self, name), lo=0.05)
        _check_range("rack_length", self.rack_length, lo=LONG_RACK_M + 1.0)
        _check_range("rotated_length", self.rotated_length, lo=LONG_RACK_M + 1.0)
        _check_range("island_length", self.island_length, lo=0.5)
        if self.island_length[1] >= LONG_RACK_M:
            raise ValueError(f"island_length must stay below {LONG_RACK_M} m")
        if self.circle_radius[0] < 0.7 or self.square_side[0] < 1.4 or self.rect_short[0] < 1.4:
            raise ValueError("zones must be at least 0.7 m in radius / half-side")
        if self.rect_short[1] >= self.rect_long[0]:
            raise ValueError("rect_short must stay below rect_long so that zone D is not square")
        if not 0 <= self.pallets[0] <= self.pallets[1]:
            raise ValueError(f"pallets must be a (min, max) count range, got {self.pallets}")
        if not 0.02 <= self.grid_cell <= 0.25 or not 0.05 <= self.coverage_cell <= 1.0:
            raise ValueError("grid_cell must be in [0.02, 0.25] and coverage_cell in [0.05, 1]")
        if self.max_attempts < 1 or self.zone_attempts < 1:
            raise ValueError("max_attempts and zone_attempts must be >= 1")
        if self.coverage not in ("geometric", "rendered"):
            raise ValueError(f"coverage must be 'geometric' or 'rendered', got {self.coverage!r}")


@dataclass(frozen=True)
class Style:
    """Appearance of a layout (not stored in episodes): colours, floor texture, lighting."""

    floor_color: RGB  # base colour of the floor
    floor_noise: float  # amplitude of the concrete noise, 0..1
    floor_pattern: str  # "concrete" (id) or "tiles" (ood3)
    lane_color: RGB  # painted lane lines
    rack_style: str  # "pallet_rack" (upright frames + beams) or "gondola" (shelving islands)
    rack_frame_color: RGB  # uprights / end panels
    rack_beam_color: RGB  # beams / shelf edges
    rack_deck_color: RGB  # shelf decks
    box_colors: tuple[RGB, ...]  # goods on the shelves
    pallet_color: RGB  # pallet wood
    wall_color: RGB  # arena walls
    light_direction: tuple[float, float, float]  # direction towards the light
    light_color: RGB  # light colour
    ambient: float  # ambient coefficient of the renderer's light
    diffuse: float  # diffuse coefficient
    specular: float  # specular coefficient
    texture_seed: int  # seed of the procedural floor texture and shelf goods


@dataclass(frozen=True)
class Layout:
    """One warehouse: geometry used by planners plus what is needed to render it."""

    layout_id: str  # stable id, "<family>-<seed:06d>"
    family: str  # one of FAMILIES
    arena: Arena  # walled rectangle
    obstacles: tuple[Obstacle, ...]  # racks, shelves, pallets (walls are the arena bound)
    regions: tuple[Region, ...]  # zones A, B, C, D
    style: Style | None = None  # appearance; None for a layout rebuilt from an episode
    cameras: tuple[CameraModel, ...] = ()  # the true calibration of the ceiling cameras

    def region(self, name: str) -> Region:
        """The zone called ``name``."""
        for r in self.regions:
            if r.name == name:
                return r
        raise KeyError(f"layout {self.layout_id} has no region {name!r}")


# --------------------------------------------------------------------------- geometry helpers


@dataclass(frozen=True)
class BoxFrame:
    """An oriented box recovered from a 4-vertex footprint: long axis first."""

    center: tuple[float, float]
    length: float
    depth: float
    yaw: float  # direction of the long axis, in [0, π)


def box_frame(obstacle: Obstacle) -> BoxFrame:
    """The oriented-box frame of a rectangular footprint (raises ValueError otherwise)."""
    v = obstacle.polygon
    if len(v) != 4:
        raise ValueError(f"{obstacle.kind} footprint has {len(v)} vertices, not a box")
    e0, e1 = v[1] - v[0], v[2] - v[1]
    l0, l1 = float(np.hypot(*e0)), float(np.hypot(*e1))
    axis = e0 if l0 >= l1 else e1
    yaw = math.atan2(axis[1], axis[0]) % math.pi
    c = v.mean(axis=0)
    return BoxFrame((float(c[0]), float(c[1])), max(l0, l1), min(l0, l1), yaw)


def _along_x(frame: BoxFrame, tol_deg: float = 10.0) -> bool:
    return abs(math.cos(frame.yaw)) >= math.cos(math.radians(tol_deg))


def _along_y(frame: BoxFrame, tol_deg: float = 10.0) -> bool:
    return abs(math.sin(frame.yaw)) >= math.cos(math.radians(tol_deg))


def _bounds(ob: Obstacle) -> tuple[float, float, float, float]:
    v = ob.polygon
    return float(v[:, 0].min()), float(v[:, 1].min()), float(v[:, 0].max()), float(v[:, 1].max())


def _zone_boundary(region: Region, step: float = 0.1) -> np.ndarray:
    """Points on the boundary of a zone, at most ``step`` apart."""
    poly = region.as_polygon()
    nxt = np.roll(poly, -1, axis=0)
    pts = []
    for a, b in zip(poly, nxt, strict=True):
        n = max(1, int(math.ceil(float(np.hypot(*(b - a))) / step)))
        s = np.arange(n)[:, None] / n
        pts.append(a + s * (b - a))
    return np.concatenate(pts)


def _bbox_gap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    """Distance between two bounding boxes (a lower bound of their shapes' distance)."""
    dx = max(a[0] - b[2], b[0] - a[2], 0.0)
    dy = max(a[1] - b[3], b[1] - a[3], 0.0)
    return math.hypot(dx, dy)


def zone_clearance(
    region: Region, obstacles: Sequence[Obstacle], arena: Arena, cap: float = 2.0
) -> float:
    """Smallest distance from the zone to an obstacle or wall (negative if they overlap),
    capped at ``cap``: obstacles farther than that are not examined."""
    pts = _zone_boundary(region)
    d = min(cap, float(arena.signed_distance(pts).min()))
    zb = region.bounds
    for ob in obstacles:
        if _bbox_gap(zb, _bounds(ob)) >= d:
            continue
        if np.any(region.signed_distance(ob.polygon) >= 0.0):
            return -1.0
        d = min(d, float(-ob.signed_distance(pts).max()))
    return d


def zones_gap(a: Region, b: Region) -> float:
    """Distance between two zones' boundaries (negative if they overlap or nest)."""
    pa, pb = _zone_boundary(a), _zone_boundary(b)
    if np.any(b.signed_distance(pa) >= 0.0) or np.any(a.signed_distance(pb) >= 0.0):
        return -1.0
    return float(min(-b.signed_distance(pa).max(), -a.signed_distance(pb).max()))


@dataclass(frozen=True)
class FreeGrid:
    """Cells of a regular floor grid where the robot's footprint disc fits."""

    xs: np.ndarray  # cell-centre x coordinates [W]
    ys: np.ndarray  # cell-centre y coordinates [H]
    free: np.ndarray  # bool [H, W]: the disc centred there clears obstacles and walls

    def points(self) -> np.ndarray:
        """Centres ``[N, 2]`` of the free cells."""
        gy, gx = np.nonzero(self.free)
        return np.stack([self.xs[gx], self.ys[gy]], axis=-1)


def free_grid(arena: Arena, obstacles: Sequence[Obstacle], radius: float, cell: float) -> FreeGrid:
    """Rasterise obstacles and inflate them by ``radius`` (distance transform) on a grid."""
    nx = int(round((arena.x_max - arena.x_min) / cell))
    ny = int(round((arena.y_max - arena.y_min) / cell))
    xs = arena.x_min + (np.arange(nx) + 0.5) * cell
    ys = arena.y_min + (np.arange(ny) + 0.5) * cell
    # Supersample 4× so that the rasterised edges are within cell/8 of the true footprint.
    ss = 4
    occ = np.full((ny * ss + 2, nx * ss + 2), 255, np.uint8)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = 0  # walls
    for ob in obstacles:
        v = (ob.polygon - (arena.x_min, arena.y_min)) / cell * ss + 0.5
        cv2.fillPoly(occ, [np.round(v * 16).astype(np.int32)], 0, lineType=cv2.LINE_8, shift=4)
    dist = cv2.distanceTransform(occ, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * (cell / ss)
    centres = dist[1 + ss // 2 :: ss, 1 + ss // 2 :: ss][:ny, :nx]
    return FreeGrid(xs, ys, centres > radius + cell / ss)


def connectivity_ok(grid: FreeGrid, regions: Sequence[Region]) -> bool:
    """Whether all free cells form one 4-connected component that contains every zone centre."""
    n, labels = cv2.connectedComponents(grid.free.astype(np.uint8), connectivity=4)
    if n != 2:  # background + exactly one free component
        return False
    cell_x = grid.xs[1] - grid.xs[0]
    cell_y = grid.ys[1] - grid.ys[0]
    for r in regions:
        ix = int((r.center[0] - grid.xs[0]) / cell_x + 0.5)
        iy = int((r.center[1] - grid.ys[0]) / cell_y + 0.5)
        if not (0 <= iy < labels.shape[0] and 0 <= ix < labels.shape[1]) or labels[iy, ix] != 1:
            return False
    return True


def _segments_hit_box(p0: np.ndarray, p1: np.ndarray, ob: Obstacle) -> np.ndarray:
    """Whether the 2-D segments ``p0[i]``–``p1[i]`` meet the obstacle's footprint."""
    try:
        f = box_frame(ob)
    except ValueError:
        from schemas.geometry import ObstacleField

        return ObstacleField([ob]).segment_clearance(p0, p1) <= 0.0
    c, s = math.cos(f.yaw), math.sin(f.yaw)
    rot = np.array([[c, s], [-s, c]])
    a = (p0 - f.center) @ rot.T
    d = (p1 - f.center) @ rot.T - a
    t0 = np.zeros(len(a))
    t1 = np.ones(len(a))
    hit = np.ones(len(a), dtype=bool)
    for k, h in ((0, f.length / 2), (1, f.depth / 2)):
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (-h - a[:, k]) / d[:, k]
            tb = (h - a[:, k]) / d[:, k]
        parallel = np.abs(d[:, k]) < 1e-12
        hit &= ~(parallel & (np.abs(a[:, k]) > h))
        lo = np.where(parallel, -np.inf, np.minimum(ta, tb))
        hi = np.where(parallel, np.inf, np.maximum(ta, tb))
        t0 = np.maximum(t0, lo)
        t1 = np.minimum(t1, hi)
    return hit & (t0 <= t1)


def geometric_coverage(
    cameras: Sequence[CameraModel], obstacles: Sequence[Obstacle], points: np.ndarray
) -> np.ndarray:
    """Per floor point ``[N, 2]`` (z = 0), whether some camera sees it inside its image with
    the line of sight clear of every obstacle prism."""
    seen = np.zeros(len(points), dtype=bool)
    floor = np.concatenate([points, np.zeros((len(points), 1))], axis=1)
    for cam in cameras:
        uv, depth = cam.project(floor)
        ok = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1)
        ok &= (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
        eye = cam.world_from_camera[:3, 3]
        for ob in obstacles:
            if not ok.any():
                break
            # The part of the sight line below the obstacle's top, projected on the floor.
            t = (eye[2] - ob.height) / eye[2]
            q0 = eye[:2] + t * (points - eye[:2])
            ok &= ~_segments_hit_box(q0, points, ob)
        seen |= ok
    return seen


# --------------------------------------------------------------------------- family predicates


def _aisle_slots(rows: list[Obstacle]) -> list[tuple[float, float, float, float]]:
    """Rectangles ``(x0, y0, x1, y1)`` between consecutive x-aligned rows."""
    b = sorted((_bounds(r) for r in rows), key=lambda t: t[1])
    x0 = max(t[0] for t in b)
    x1 = min(t[2] for t in b)
    return [(x0, lo[3], x1, hi[1]) for lo, hi in zip(b[:-1], b[1:], strict=True)]


def _in_rect(bounds: tuple[float, float, float, float], rect: tuple[float, ...]) -> bool:
    return (
        bounds[0] >= rect[0]
        and bounds[1] >= rect[1]
        and bounds[2] <= rect[2]
        and bounds[3] <= rect[3]
    )


def layout_family_of(layout: Layout) -> str:
    """The family of a layout, decided from its arena, obstacle kinds/footprints and zones only.

    Raises ValueError if the layout matches no family.
    """
    racks = [o for o in layout.obstacles if o.kind == "rack"]
    shelves = [o for o in layout.obstacles if o.kind == "shelf"]
    if shelves:
        short = all(box_frame(s).length < LONG_RACK_M for s in shelves)
        if racks or len(shelves) < 4 or not short:
            raise ValueError(
                f"layout {layout.layout_id}: shelving units mixed with racks or "
                "long shelves match no family"
            )
        return "ood3"
    frames = [box_frame(r) for r in racks]
    rows_y = [f for f in frames if f.length >= LONG_RACK_M and _along_y(f)]
    if len(rows_y) >= 2:
        return "ood2"
    arena = layout.arena
    rows = [
        r for r, f in zip(racks, frames, strict=True) if f.length >= LONG_RACK_M and _along_x(f)
    ]
    away = all(
        min(b[0] - arena.x_min, arena.x_max - b[2], b[1] - arena.y_min, arena.y_max - b[3]) > 1.0
        for b in map(_bounds, rows)
    )
    if len(rows) != 3 or len(racks) != 3 or not away:
        raise ValueError(f"layout {layout.layout_id}: {len(racks)} racks in no known topology")
    slots = _aisle_slots(rows)
    in_aisle = [any(_in_rect(z.bounds, s) for s in slots) for z in layout.regions]
    centre_in_aisle = [
        any(s[0] <= z.center[0] <= s[2] and s[1] <= z.center[1] <= s[3] for s in slots)
        for z in layout.regions
    ]
    if all(in_aisle):
        return "id"
    if not any(centre_in_aisle):
        return "ood1"
    raise ValueError(f"layout {layout.layout_id}: zones partly in aisle slots match no family")


# --------------------------------------------------------------------------- generation

Slot = tuple[float, float, float, float]  # axis-aligned rectangle a zone centre is drawn in


def _u(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1]))


def _draw_style(family: str, rng: np.random.Generator) -> Style:
    ood3 = family == "ood3"
    if ood3:
        base = (_u(rng, (0.30, 0.40)), _u(rng, (0.22, 0.30)), _u(rng, (0.18, 0.24)))
        frame = (_u(rng, (0.80, 0.90)),) * 3
        beam = (_u(rng, (0.55, 0.65)), _u(rng, (0.55, 0.65)), _u(rng, (0.60, 0.70)))
        deck = (_u(rng, (0.70, 0.78)),) * 3
        boxes = ((0.15, 0.30, 0.80), (0.85, 0.20, 0.15), (0.95, 0.75, 0.10))
        light_dir = (_u(rng, (-0.8, 0.8)), _u(rng, (-0.8, 0.8)), _u(rng, (0.35, 0.55)))
        light_col = (1.0, _u(rng, (0.70, 0.80)), _u(rng, (0.45, 0.60)))
        ambient, diffuse = _u(rng, (0.30, 0.42)), _u(rng, (0.55, 0.70))
        noise, pattern, lane = _u(rng, (0.02, 0.05)), "tiles", (0.15, 0.35, 0.85)
    else:
        g = _u(rng, (0.50, 0.62))
        base = (g, g * _u(rng, (0.97, 1.0)), g * _u(rng, (0.93, 0.98)))
        frame = (_u(rng, (0.05, 0.12)), _u(rng, (0.20, 0.30)), _u(rng, (0.55, 0.70)))
        beam = (_u(rng, (0.90, 1.0)), _u(rng, (0.40, 0.50)), _u(rng, (0.0, 0.08)))
        deck = (_u(rng, (0.55, 0.65)), _u(rng, (0.50, 0.58)), _u(rng, (0.45, 0.52)))
        boxes = tuple(
            (_u(rng, (0.60, 0.75)), _u(rng, (0.45, 0.55)), _u(rng, (0.28, 0.36))) for _ in range(3)
        )
        light_dir = (_u(rng, (-0.3, 0.3)), _u(rng, (-0.3, 0.3)), 1.0)
        light_col = (_u(rng, (0.95, 1.0)), _u(rng, (0.95, 1.0)), _u(rng, (0.95, 1.0)))
        ambient, diffuse = _u(rng, (0.50, 0.65)), _u(rng, (0.35, 0.50))
        noise, pattern, lane = _u(rng, (0.06, 0.12)), "concrete", (0.95, 0.80, 0.10)
    return Style(
        floor_color=base,
        floor_noise=noise,
        floor_pattern=pattern,
        lane_color=lane,
        rack_style="gondola" if ood3 else "pallet_rack",
        rack_frame_color=frame,
        rack_beam_color=beam,
        rack_deck_color=deck,
        box_colors=boxes,
        pallet_color=(_u(rng, (0.55, 0.65)), _u(rng, (0.40, 0.48)), _u(rng, (0.25, 0.30))),
        wall_color=(_u(rng, (0.70, 0.80)),) * 3,
        light_direction=light_dir,
        light_color=light_col,
        ambient=ambient,
        diffuse=diffuse,
        specular=0.05,
        texture_seed=int(rng.integers(0, 2**31 - 1)),
    )


def _x_rows(cfg: LayoutConfig, arena: Arena, rng: np.random.Generator) -> list[Obstacle]:
    depth, height = _u(rng, cfg.rack_depth), _u(rng, cfg.rack_height)
    aisle = _u(rng, cfg.aisle_width)
    length = _u(rng, cfg.rack_length)
    cx = _u(rng, (-0.3, 0.3))
    cy = _u(rng, (-0.4, 0.4))
    pitch = depth + aisle
    return [Obstacle.box("rack", (cx, cy + k * pitch), (length, depth), height) for k in (-1, 0, 1)]


def _rotated_rows(cfg: LayoutConfig, arena: Arena, rng: np.random.Generator) -> list[Obstacle]:
    n = int(rng.integers(3, 5))
    depth, height = _u(rng, cfg.rack_depth), _u(rng, cfg.rack_height)
    aisle = _u(rng, cfg.aisle_width)
    length = _u(rng, cfg.rotated_length)
    pitch = depth + aisle
    cx0 = _u(rng, (-0.4, 0.4)) - pitch * (n - 1) / 2
    cy = _u(rng, (-0.4, 0.4))
    obs = [
        Obstacle.box("rack", (cx0 + k * pitch, cy), (length, depth), height, yaw=math.pi / 2)
        for k in range(n)
    ]
    for side in (-1, 1):
        if rng.random() < 0.7:
            d = _u(rng, cfg.wall_rack_depth)
            wl = _u(rng, (0.6, 0.85)) * (arena.x_max - arena.x_min)
            y = (arena.y_max if side > 0 else arena.y_min) - side * (d / 2 + _u(rng, (0.05, 0.2)))
            obs.append(Obstacle.box("rack", (_u(rng, (-1.0, 1.0)), y), (wl, d), height))
    return obs


def _islands(cfg: LayoutConfig, arena: Arena, rng: np.random.Generator) -> list[Obstacle]:
    rows, cols = [(3, 3), (2, 3), (3, 2)][int(rng.integers(0, 3))]
    # The island grid stays inside the camera rig so that no island hides a wall-side aisle.
    inset = 2.5
    x_min, y_min = arena.x_min + inset, arena.y_min + inset
    sx = (arena.x_max - arena.x_min - 2 * inset) / cols
    sy = (arena.y_max - arena.y_min - 2 * inset) / rows
    height = _u(rng, cfg.island_height)
    depth = _u(rng, cfg.island_depth)
    pattern = int(rng.integers(0, 3))  # all along x, all along y, alternating
    obs = []
    for i in range(rows):
        for j in range(cols):
            yaw = [0.0, math.pi / 2, (i + j) % 2 * math.pi / 2][pattern]
            span = sx if yaw == 0.0 else sy
            length = min(_u(rng, cfg.island_length), span - 2.0)
            c = (
                x_min + (j + 0.5) * sx + _u(rng, (-0.3, 0.3)),
                y_min + (i + 0.5) * sy + _u(rng, (-0.3, 0.3)),
            )
            obs.append(Obstacle.box("shelf", c, (length, depth), height, yaw=yaw))
    return obs


def _zone_shapes(cfg: LayoutConfig, rng: np.random.Generator) -> list[tuple[str, Shape, tuple]]:
    ra, rc = _u(rng, cfg.circle_radius), _u(rng, cfg.circle_radius)
    side = _u(rng, cfg.square_side)
    long_, short = _u(rng, cfg.rect_long), _u(rng, cfg.rect_short)
    return [
        ("A", Shape.CIRCLE, (ra,)),
        ("B", Shape.RECT, (side, side)),
        ("C", Shape.CIRCLE, (rc,)),
        ("D", Shape.RECT, (long_, short)),
    ]


def _make_zone(
    name: str, shape: Shape, dims: tuple, c: tuple[float, float], along_y: bool
) -> Region:
    color = WHITE if name in ("A", "B") else GREEN
    if shape is Shape.CIRCLE:
        return Region.circle(name, c, dims[0], color)
    size = (dims[1], dims[0]) if along_y else dims
    return Region.rect(name, c, size, color)


def _slots(
    family: str, arena: Arena, racks: list[Obstacle], cfg: LayoutConfig
) -> tuple[list[Slot], bool]:
    """Rectangles zone centres are drawn in, and whether rectangles lie along y."""
    a = cfg.robot_radius + cfg.zone_margin
    inner = (arena.x_min + a, arena.y_min + a, arena.x_max - a, arena.y_max - a)
    if family == "id":
        return _aisle_slots(racks), False
    if family == "ood1":
        b = [_bounds(r) for r in racks]
        rx0, ry0 = min(t[0] for t in b), min(t[1] for t in b)
        rx1, ry1 = max(t[2] for t in b), max(t[3] for t in b)
        return [
            (inner[0], inner[1], inner[2], ry0),  # south corridor
            (inner[0], ry1, inner[2], inner[3]),  # north corridor
            (inner[0], ry0, rx0, ry1),  # west cross-aisle
            (rx1, ry0, inner[2], ry1),  # east cross-aisle
        ], False
    if family == "ood2":
        rows = sorted((_bounds(r) for r in racks if _along_y(box_frame(r))), key=lambda t: t[0])
        y0 = max(t[1] for t in rows)
        y1 = min(t[3] for t in rows)
        return [(lo[2], y0, hi[0], y1) for lo, hi in zip(rows[:-1], rows[1:], strict=True)], True
    return [inner], False


def _place_zones(
    family: str,
    arena: Arena,
    obstacles: list[Obstacle],
    cfg: LayoutConfig,
    rng: np.random.Generator,
) -> list[Region] | None:
    racks = [o for o in obstacles if o.kind == "rack"]
    slots, along_y = _slots(family, arena, racks, cfg)
    need = cfg.robot_radius + cfg.zone_margin
    placed: list[Region] = []
    for name, shape, dims in _zone_shapes(cfg, rng):
        for _ in range(cfg.zone_attempts):
            s = slots[int(rng.integers(0, len(slots)))]
            c = (_u(rng, (s[0], s[2])), _u(rng, (s[1], s[3])))
            zone = _make_zone(name, shape, dims, c, along_y and rng.random() < 0.8)
            if family == "id" and not any(_in_rect(zone.bounds, sl) for sl in slots):
                continue
            if zone_clearance(zone, obstacles, arena) < need:
                continue
            if all(zones_gap(zone, other) >= cfg.zone_gap for other in placed):
                placed.append(zone)
                break
        else:
            return None
    return placed


def _place_pallets(
    arena: Arena,
    obstacles: list[Obstacle],
    zones: list[Region],
    cfg: LayoutConfig,
    rng: np.random.Generator,
) -> list[Obstacle]:
    n = int(rng.integers(cfg.pallets[0], cfg.pallets[1] + 1))
    out: list[Obstacle] = []
    for _ in range(n):
        for _ in range(50):
            c = (
                _u(rng, (arena.x_min + 1.0, arena.x_max - 1.0)),
                _u(rng, (arena.y_min + 1.0, arena.y_max - 1.0)),
            )
            loaded = rng.random() < 0.6
            height = _u(rng, (0.8, 1.3)) if loaded else 0.15
            yaw = float(rng.choice([0.0, math.pi / 2])) + _u(rng, (-0.15, 0.15))
            pal = Obstacle.box("pallet", c, (1.2, 0.8 if rng.random() < 0.7 else 1.0), height, yaw)
            pb = _bounds(pal)
            others = [o for o in obstacles + out if _bbox_gap(pb, _bounds(o)) < 1.0]
            near = [z for z in zones if _bbox_gap(pb, z.bounds) < 0.4]
            # Keep pallets well apart from everything so they never pinch a passage shut.
            if any(np.any(o.signed_distance(pal.polygon) > -1.0) for o in others):
                continue
            if any(np.any(pal.signed_distance(o.polygon) > -1.0) for o in others):
                continue
            if any(np.any(z.signed_distance(pal.polygon) > -0.4) for z in near):
                continue
            if any(np.any(pal.signed_distance(_zone_boundary(z)) > -0.4) for z in near):
                continue
            out.append(pal)
            break
    return out


_TOPOLOGY: dict[str, Callable[[LayoutConfig, Arena, np.random.Generator], list[Obstacle]]] = {
    "id": _x_rows,
    "ood1": _x_rows,
    "ood2": _rotated_rows,
    "ood3": _islands,
}


def layout_id_for(family: str, seed: int) -> str:
    """The id of the layout of ``family`` drawn from integer ``seed``."""
    return f"{family}-{seed:06d}"


def generate_layout(
    family: str, seed: int | np.random.Generator, config: LayoutConfig | None = None
) -> Layout:
    """Draw a valid layout of ``family``; invalid draws are rejected and redrawn from ``seed``.

    With an integer seed the id is ``<family>-<seed:06d>``; with a Generator, an id token is
    drawn from it first. Raises ValueError on bad arguments, LayoutError when no valid layout
    is found within ``config.max_attempts`` draws.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown layout family {family!r}; expected one of {', '.join(FAMILIES)}")
    cfg = config or LayoutConfig()
    if isinstance(seed, np.random.Generator):
        rng = seed
        layout_id = f"{family}-g{int(rng.integers(0, 2**48)):012x}"
    elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0:
        rng = np.random.default_rng([int(seed), FAMILIES.index(family)])
        layout_id = layout_id_for(family, int(seed))
    else:
        raise ValueError(f"seed must be a non-negative int or a numpy Generator, got {seed!r}")
    hx, hy = cfg.arena_size[0] / 2, cfg.arena_size[1] / 2
    arena = Arena(-hx, hx, -hy, hy)
    for _ in range(cfg.max_attempts):
        layout = _draw_once(family, layout_id, arena, cfg, rng)
        if layout is not None:
            return layout
    hint = (
        f"; {cfg.cameras.num_cameras} ceiling camera(s) rarely cover the whole floor, use 4 or more"
        if cfg.cameras.num_cameras < 4
        else ""
    )
    raise LayoutError(
        f"no valid {family} layout in {cfg.max_attempts} attempts ({layout_id}){hint}"
    )


def _draw_once(
    family: str, layout_id: str, arena: Arena, cfg: LayoutConfig, rng: np.random.Generator
) -> Layout | None:
    obstacles = _TOPOLOGY[family](cfg, arena, rng)
    if not obstacles_ok(arena, obstacles):
        return None
    zones = _place_zones(family, arena, obstacles, cfg, rng)
    if zones is None:
        return None
    style = _draw_style(family, rng)
    cameras = tuple(make_camera_rig(arena, cfg.cameras, rng))
    for _ in range(5):  # pallets are cheap to redraw alone
        pallets = _place_pallets(arena, obstacles, zones, cfg, rng)
        layout = Layout(
            layout_id, family, arena, tuple(obstacles + pallets), tuple(zones), style, cameras
        )
        if validate_layout(layout, cfg):
            return layout
    return None


def obstacles_ok(arena: Arena, obstacles: Sequence[Obstacle]) -> bool:
    """Whether every obstacle lies inside the arena and no two footprints overlap."""
    boxes = [_bounds(o) for o in obstacles]
    for i, ob in enumerate(obstacles):
        if np.any(arena.signed_distance(ob.polygon) < 0.0):
            return False
        for j, other in enumerate(obstacles[i + 1 :], start=i + 1):
            if _bbox_gap(boxes[i], boxes[j]) > 0.0:
                continue
            if np.any(ob.signed_distance(other.polygon) >= 0.0):
                return False
            if np.any(other.signed_distance(ob.polygon) >= 0.0):
                return False
    return True


def validate_layout(layout: Layout, config: LayoutConfig | None = None) -> bool:
    """All acceptance checks: zones clear and apart, connectivity, camera coverage."""
    cfg = config or LayoutConfig()
    return not layout_problems(layout, cfg)


def layout_problems(layout: Layout, config: LayoutConfig | None = None) -> list[str]:
    """Human-readable reasons a layout is invalid (empty when it is valid)."""
    cfg = config or LayoutConfig()
    problems = []
    if sorted(r.name for r in layout.regions) != sorted(ZONE_NAMES):
        problems.append("zones must be exactly A, B, C, D")
    if not obstacles_ok(layout.arena, layout.obstacles):
        problems.append("obstacles overlap or leave the arena")
    need = cfg.robot_radius + cfg.zone_margin
    for z in layout.regions:
        if zone_clearance(z, layout.obstacles, layout.arena) < need:
            problems.append(f"zone {z.name} is closer than {need:.2f} m to an obstacle or wall")
    for i, a in enumerate(layout.regions):
        for b in layout.regions[i + 1 :]:
            if zones_gap(a, b) < cfg.zone_gap:
                problems.append(f"zones {a.name} and {b.name} are closer than {cfg.zone_gap} m")
    if problems:
        return problems
    grid = free_grid(layout.arena, layout.obstacles, cfg.robot_radius, cfg.grid_cell)
    if not connectivity_ok(grid, layout.regions):
        problems.append("free space is not one connected component containing every zone")
        return problems
    if not layout.cameras:
        problems.append("layout has no cameras")
        return problems
    cov = free_grid(layout.arena, layout.obstacles, cfg.robot_radius, cfg.coverage_cell).points()
    if cfg.coverage == "rendered":
        from datagen.render import rendered_coverage

        seen = rendered_coverage(layout, cov)
    else:
        seen = geometric_coverage(layout.cameras, layout.obstacles, cov)
    if not seen.all():
        problems.append(f"{int((~seen).sum())} drivable floor cells are seen by no camera")
    return problems
