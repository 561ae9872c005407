"""The warehouse layout data model: geometry, appearance and the generator's settings.

A :class:`Layout` is pure geometry plus appearance parameters; :mod:`datagen.layouts` draws
layouts, :mod:`datagen.layout_checks` accepts or rejects them, and nothing here renders.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from datagen.cameras import CameraModel, CameraRigConfig
from schemas.errors import ConfigError, WarehouseSTLError
from schemas.geometry import Arena, Obstacle, Region

FAMILIES: tuple[str, ...] = ("id", "ood1", "ood2", "ood3")
ZONE_NAMES: tuple[str, ...] = ("A", "B", "C", "D")
WHITE: tuple[float, float, float, float] = (0.95, 0.95, 0.95, 1.0)
GREEN: tuple[float, float, float, float] = (0.10, 0.72, 0.22, 1.0)
#: Racks at least this long are "rows"; shelving islands are shorter.
LONG_RACK_M = 5.0

RGB = tuple[float, float, float]
Range = tuple[float, float]


class LayoutError(WarehouseSTLError, RuntimeError):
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
            raise ConfigError(f"arena_size must be two extents >= 8 m, got {self.arena_size}")
        if not 0.0 < self.robot_radius < 1.0:
            raise ConfigError(f"robot_radius must be in (0, 1) m, got {self.robot_radius}")
        if self.zone_margin < 0.0 or self.zone_gap < 0.0:
            raise ConfigError("zone_margin and zone_gap must be non-negative")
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
            raise ConfigError(f"island_length must stay below {LONG_RACK_M} m")
        if self.circle_radius[0] < 0.7 or self.square_side[0] < 1.4 or self.rect_short[0] < 1.4:
            raise ConfigError("zones must be at least 0.7 m in radius / half-side")
        if self.rect_short[1] >= self.rect_long[0]:
            raise ConfigError("rect_short must stay below rect_long so that zone D is not square")
        if not 0 <= self.pallets[0] <= self.pallets[1]:
            raise ConfigError(f"pallets must be a (min, max) count range, got {self.pallets}")
        if not 0.02 <= self.grid_cell <= 0.25 or not 0.05 <= self.coverage_cell <= 1.0:
            raise ConfigError("grid_cell must be in [0.02, 0.25] and coverage_cell in [0.05, 1]")
        if self.max_attempts < 1 or self.zone_attempts < 1:
            raise ConfigError("max_attempts and zone_attempts must be >= 1")
        if self.coverage not in ("geometric", "rendered"):
            raise ConfigError(f"coverage must be 'geometric' or 'rendered', got {self.coverage!r}")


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
