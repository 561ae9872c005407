"""Acceptance checks of a warehouse layout (zones clear and apart, free space connected,
every drivable floor cell seen by a camera), the geometry helpers they share with the
generator, and which family a layout looks like."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from datagen.cameras import CameraModel
from datagen.layout_types import (
    LONG_RACK_M,
    ZONE_NAMES,
    BoxFrame,
    Layout,
    LayoutConfig,
    box_frame,
)
from schemas.geometry import Arena, Obstacle, ObstacleField, Region


def along_x(frame: BoxFrame, tol_deg: float = 10.0) -> bool:
    return abs(math.cos(frame.yaw)) >= math.cos(math.radians(tol_deg))


def along_y(frame: BoxFrame, tol_deg: float = 10.0) -> bool:
    return abs(math.sin(frame.yaw)) >= math.cos(math.radians(tol_deg))


def obstacle_bounds(ob: Obstacle) -> tuple[float, float, float, float]:
    v = ob.polygon
    return float(v[:, 0].min()), float(v[:, 1].min()), float(v[:, 0].max()), float(v[:, 1].max())


def zone_boundary(region: Region, step: float = 0.1) -> np.ndarray:
    """Points on the boundary of a zone, at most ``step`` apart."""
    poly = region.as_polygon()
    nxt = np.roll(poly, -1, axis=0)
    pts = []
    for a, b in zip(poly, nxt, strict=True):
        n = max(1, int(math.ceil(float(np.hypot(*(b - a))) / step)))
        s = np.arange(n)[:, None] / n
        pts.append(a + s * (b - a))
    return np.concatenate(pts)


def bbox_gap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    """Distance between two bounding boxes (a lower bound of their shapes' distance)."""
    dx = max(a[0] - b[2], b[0] - a[2], 0.0)
    dy = max(a[1] - b[3], b[1] - a[3], 0.0)
    return math.hypot(dx, dy)


def zone_clearance(
    region: Region, obstacles: Sequence[Obstacle], arena: Arena, cap: float = 2.0
) -> float:
    """Smallest distance from the zone to an obstacle or wall (negative if they overlap),
    capped at ``cap``: obstacles farther than that are not examined."""
    pts = zone_boundary(region)
    d = min(cap, float(arena.signed_distance(pts).min()))
    zb = region.bounds
    for ob in obstacles:
        if bbox_gap(zb, obstacle_bounds(ob)) >= d:
            continue
        if np.any(region.signed_distance(ob.polygon) >= 0.0):
            return -1.0
        d = min(d, float(-ob.signed_distance(pts).max()))
    return d


def zones_gap(a: Region, b: Region) -> float:
    """Distance between two zones' boundaries (negative if they overlap or nest)."""
    pa, pb = zone_boundary(a), zone_boundary(b)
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


def aisle_slots(rows: list[Obstacle]) -> list[tuple[float, float, float, float]]:
    """Rectangles ``(x0, y0, x1, y1)`` between consecutive x-aligned rows."""
    b = sorted((obstacle_bounds(r) for r in rows), key=lambda t: t[1])
    x0 = max(t[0] for t in b)
    x1 = min(t[2] for t in b)
    return [(x0, lo[3], x1, hi[1]) for lo, hi in zip(b[:-1], b[1:], strict=True)]


def in_rect(bounds: tuple[float, float, float, float], rect: tuple[float, ...]) -> bool:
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
    rows_y = [f for f in frames if f.length >= LONG_RACK_M and along_y(f)]
    if len(rows_y) >= 2:
        return "ood2"
    arena = layout.arena
    rows = [r for r, f in zip(racks, frames, strict=True) if f.length >= LONG_RACK_M and along_x(f)]
    away = all(
        min(b[0] - arena.x_min, arena.x_max - b[2], b[1] - arena.y_min, arena.y_max - b[3]) > 1.0
        for b in map(obstacle_bounds, rows)
    )
    if len(rows) != 3 or len(racks) != 3 or not away:
        raise ValueError(f"layout {layout.layout_id}: {len(racks)} racks in no known topology")
    slots = aisle_slots(rows)
    in_aisle = [any(in_rect(z.bounds, s) for s in slots) for z in layout.regions]
    centre_in_aisle = [
        any(s[0] <= z.center[0] <= s[2] and s[1] <= z.center[1] <= s[3] for s in slots)
        for z in layout.regions
    ]
    if all(in_aisle):
        return "id"
    if not any(centre_in_aisle):
        return "ood1"
    raise ValueError(f"layout {layout.layout_id}: zones partly in aisle slots match no family")


def obstacles_ok(arena: Arena, obstacles: Sequence[Obstacle]) -> bool:
    """Whether every obstacle lies inside the arena and no two footprints overlap."""
    boxes = [obstacle_bounds(o) for o in obstacles]
    for i, ob in enumerate(obstacles):
        if np.any(arena.signed_distance(ob.polygon) < 0.0):
            return False
        for j, other in enumerate(obstacles[i + 1 :], start=i + 1):
            if bbox_gap(boxes[i], boxes[j]) > 0.0:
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
        # trimesh and pybullet: checking layouts (``datagen verify``) needs cv2 alone
        from datagen.render import rendered_coverage

        seen = rendered_coverage(layout, cov)
    else:
        seen = geometric_coverage(layout.cameras, layout.obstacles, cov)
    if not seen.all():
        problems.append(f"{int((~seen).sum())} drivable floor cells are seen by no camera")
    return problems
