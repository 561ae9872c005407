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
from collections.abc import Callable

import numpy as np

from datagen.cameras import make_camera_rig
from datagen.layout_checks import (
    aisle_slots,
    along_y,
    bbox_gap,
    in_rect,
    layout_problems,
    obstacle_bounds,
    obstacles_ok,
    validate_layout,
    zone_boundary,
    zone_clearance,
    zones_gap,
)
from datagen.layout_types import (
    FAMILIES,
    GREEN,
    WHITE,
    ZONE_NAMES,
    Layout,
    LayoutConfig,
    LayoutError,
    Range,
    Style,
    box_frame,
)
from schemas.geometry import Arena, Obstacle, Region, Shape

__all__ = [
    "FAMILIES",
    "ZONE_NAMES",
    "Layout",
    "LayoutConfig",
    "LayoutError",
    "Style",
    "generate_layout",
    "layout_id_for",
    "layout_problems",
    "validate_layout",
]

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
        return aisle_slots(racks), False
    if family == "ood1":
        b = [obstacle_bounds(r) for r in racks]
        rx0, ry0 = min(t[0] for t in b), min(t[1] for t in b)
        rx1, ry1 = max(t[2] for t in b), max(t[3] for t in b)
        return [
            (inner[0], inner[1], inner[2], ry0),  # south corridor
            (inner[0], ry1, inner[2], inner[3]),  # north corridor
            (inner[0], ry0, rx0, ry1),  # west cross-aisle
            (rx1, ry0, inner[2], ry1),  # east cross-aisle
        ], False
    if family == "ood2":
        rows = sorted(
            (obstacle_bounds(r) for r in racks if along_y(box_frame(r))), key=lambda t: t[0]
        )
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
            if family == "id" and not any(in_rect(zone.bounds, sl) for sl in slots):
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
            pb = obstacle_bounds(pal)
            others = [o for o in obstacles + out if bbox_gap(pb, obstacle_bounds(o)) < 1.0]
            near = [z for z in zones if bbox_gap(pb, z.bounds) < 0.4]
            # Keep pallets well apart from everything so they never pinch a passage shut.
            if any(np.any(o.signed_distance(pal.polygon) > -1.0) for o in others):
                continue
            if any(np.any(pal.signed_distance(o.polygon) > -1.0) for o in others):
                continue
            if any(np.any(z.signed_distance(pal.polygon) > -0.4) for z in near):
                continue
            if any(np.any(pal.signed_distance(zone_boundary(z)) > -0.4) for z in near):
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
