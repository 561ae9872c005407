"""Point clouds of an episode that MCAP viewers draw without any plug-in.

Rerun's MCAP importer turns ``foxglove.PointCloud`` into ``Points3D`` and Foxglove draws it in
its 3-D panel, so the map, the zones, the expert path and the robot are written as point
clouds beside the richer ``/map/scene`` (which only Foxglove draws). Points are sampled densely
enough that the default point size of either viewer reads as lines and filled areas; the
spacings are below (metres). Everything here is a pure function of the episode's geometry, so
the same episode always gives the same bytes.

Every cloud packs ``x``, ``y``, ``z`` (float32, metres) and ``red``, ``green``, ``blue``,
``alpha`` (uint8); the path adds ``t`` (float32, the time step, fractional between poses).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from numpy.typing import ArrayLike, NDArray

from schemas.geometry import Arena, Obstacle, Region, _points_in_polygon, polygon_signed_distance

FloatArray = NDArray[np.float64]
RGBA = tuple[float, float, float, float]

#: Spacing of points along outlines: obstacle and arena edges, zone borders, the robot rim.
EDGE_SPACING = 0.04
#: Spacing of the grid that fills obstacle tops.
TOP_SPACING = 0.1
#: Spacing of the grid that fills zones, and of the points between two expert poses.
FILL_SPACING = 0.05
#: Height of the arena's wall outline.
ARENA_WALL_HEIGHT = 0.5
#: Heights (metres) of the layers, so that later layers are drawn over earlier ones.
ZONE_Z, ZONE_EDGE_Z, LABEL_Z, PATH_Z, ROBOT_Z = 0.01, 0.015, 0.02, 0.05, 0.1
#: Height of a zone's name (7 glyph rows), unless the zone is too small for it.
LABEL_HEIGHT = 0.84
#: Spacing of the grid searched for the inside point farthest from a zone's outline.
LABEL_SEARCH_SPACING = 0.2
#: Radius of the ring that marks each expert pose.
POSE_MARK_RADIUS = 0.08
#: Offsets (metres, across the path) of the three lines of points between two poses.
PATH_LANES = (-0.03, 0.0, 0.03)

KIND_COLORS: dict[str, RGBA] = {
    "rack": (0.85, 0.45, 0.15, 1.0),
    "shelf": (0.35, 0.45, 0.75, 1.0),
    "pallet": (0.65, 0.5, 0.3, 1.0),
    "wall": (0.6, 0.6, 0.6, 1.0),
}
DEFAULT_KIND_COLOR: RGBA = (0.5, 0.5, 0.5, 1.0)
ARENA_COLOR: RGBA = (0.55, 0.55, 0.55, 1.0)
ZONE_EDGE_COLOR: RGBA = (0.15, 0.15, 0.15, 1.0)
ROBOT_COLOR: RGBA = (0.98, 0.98, 0.98, 1.0)
ROBOT_EDGE_COLOR: RGBA = (0.05, 0.05, 0.05, 1.0)
#: Colour of the path from t = 0 to t = T: blue, purple, red (linear between the stops).
PATH_STOPS: tuple[RGBA, ...] = (
    (0.1, 0.25, 0.95, 1.0),
    (0.6, 0.15, 0.85, 1.0),
    (0.9, 0.05, 0.2, 1.0),
)
_EDGE_SHADE = 0.6  # obstacle outlines are the kind colour times this

_XYZ_RGBA = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + [
    (c, "u1") for c in ("red", "green", "blue", "alpha")
]
_POINT = np.dtype(_XYZ_RGBA)
_PATH_POINT = np.dtype([*_XYZ_RGBA, ("t", "<f4")])
_FIELD_TYPES = {"<f4": PackedElementField.FLOAT32, "|u1": PackedElementField.UINT8}
_NS = 1_000_000_000

# A 5×7 font for zone labels: rows top to bottom, "#" lit.
_GLYPHS: dict[str, str] = {
    "A": ".###./#...#/#...#/#####/#...#/#...#/#...#",
    "B": "####./#...#/#...#/####./#...#/#...#/####.",
    "C": ".###./#...#/#..../#..../#..../#...#/.###.",
    "D": "###../#..#./#...#/#...#/#...#/#..#./###..",
    "E": "#####/#..../#..../####./#..../#..../#####",
    "F": "#####/#..../#..../####./#..../#..../#....",
    "G": ".###./#...#/#..../#.###/#...#/#...#/.####",
    "H": "#...#/#...#/#...#/#####/#...#/#...#/#...#",
    "I": ".###./..#../..#../..#../..#../..#../.###.",
    "J": "..###/...#./...#./...#./...#./#..#./.##..",
    "K": "#...#/#..#./#.#../##.../#.#../#..#./#...#",
    "L": "#..../#..../#..../#..../#..../#..../#####",
    "M": "#...#/##.##/#.#.#/#.#.#/#...#/#...#/#...#",
    "N": "#...#/#...#/##..#/#.#.#/#..##/#...#/#...#",
    "O": ".###./#...#/#...#/#...#/#...#/#...#/.###.",
    "P": "####./#...#/#...#/####./#..../#..../#....",
    "Q": ".###./#...#/#...#/#...#/#.#.#/#..#./.##.#",
    "R": "####./#...#/#...#/####./#.#../#..#./#...#",
    "S": ".####/#..../#..../.###./....#/....#/####.",
    "T": "#####/..#../..#../..#../..#../..#../..#..",
    "U": "#...#/#...#/#...#/#...#/#...#/#...#/.###.",
    "V": "#...#/#...#/#...#/#...#/#...#/.#.#./..#..",
    "W": "#...#/#...#/#...#/#.#.#/#.#.#/#.#.#/.#.#.",
    "X": "#...#/#...#/.#.#./..#../.#.#./#...#/#...#",
    "Y": "#...#/#...#/.#.#./..#../..#../..#../..#..",
    "Z": "#####/....#/...#./..#../.#.../#..../#####",
    "0": ".###./#...#/#..##/#.#.#/##..#/#...#/.###.",
    "1": "..#../.##../..#../..#../..#../..#../.###.",
    "2": ".###./#...#/....#/...#./..#../.#.../#####",
    "3": "####./....#/....#/.###./....#/....#/####.",
    "4": "...#./..##./.#.#./#..#./#####/...#./...#.",
    "5": "#####/#..../####./....#/....#/#...#/.###.",
    "6": "..##./.#.../#..../####./#...#/#...#/.###.",
    "7": "#####/....#/...#./..#../.#.../.#.../.#...",
    "8": ".###./#...#/#...#/.###./#...#/#...#/.###.",
    "9": ".###./#...#/#...#/.####/....#/...#./.##..",
}
_LABEL_SUBPIXELS = 3  # points per glyph pixel along each axis


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // _NS, nanos=ns % _NS)


def _rgba8(rgba: Iterable[float]) -> tuple[int, int, int, int]:
    r, g, b, a = (min(max(float(c), 0.0), 1.0) for c in rgba)
    return (round(255 * r), round(255 * g), round(255 * b), round(255 * a))


def _shade(rgba: RGBA, factor: float) -> RGBA:
    r, g, b, a = rgba
    return (r * factor, g * factor, b * factor, a)


def _cloud(
    frame_id: str,
    stamp_ns: int,
    layers: Sequence[tuple[FloatArray, RGBA | NDArray[np.uint8]]],
    t: FloatArray | None = None,
) -> PointCloud:
    """A cloud of ``layers``: (points ``[N, 3]``, one colour or ``[N, 4]`` uint8 colours)."""
    dtype = _POINT if t is None else _PATH_POINT
    n = sum(len(xyz) for xyz, _ in layers)
    data = np.zeros(n, dtype=dtype)
    at = 0
    for xyz, color in layers:
        k = len(xyz)
        part = data[at : at + k]
        part["x"], part["y"], part["z"] = np.asarray(xyz, dtype=np.float64).T
        rgba = np.asarray(color if isinstance(color, np.ndarray) else _rgba8(color), np.uint8)
        for i, c in enumerate(("red", "green", "blue", "alpha")):
            part[c] = rgba[..., i]
        at += k
    if t is not None:
        data["t"] = t
    fields = [
        PackedElementField(name=name, offset=offset, type=_FIELD_TYPES[dt.str])
        for name, (dt, offset) in dtype.fields.items()  # type: ignore[union-attr]
    ]
    return PointCloud(
        timestamp=_stamp(stamp_ns),
        frame_id=frame_id,
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        point_stride=dtype.itemsize,
        fields=fields,
        data=data.tobytes(),
    )


def _with_z(xy: FloatArray, z: float | FloatArray) -> FloatArray:
    return np.column_stack([xy, np.broadcast_to(z, (len(xy),))])


def ring(polygon: ArrayLike, spacing: float) -> FloatArray:
    """Points ``[N, 2]`` along the closed outline of ``polygon``, every edge split into equal
    parts no longer than ``spacing`` (each vertex included once)."""
    p = np.asarray(polygon, dtype=np.float64)
    edges = np.roll(p, -1, axis=0) - p
    n = np.maximum(1, np.ceil(np.hypot(edges[:, 0], edges[:, 1]) / spacing)).astype(int)
    edge = np.repeat(np.arange(len(p)), n)
    step = np.arange(len(edge)) - np.repeat(np.cumsum(n) - n, n)  # 0 .. n-1 along each edge
    return p[edge] + (step / n[edge])[:, None] * edges[edge]


def fill(polygon: ArrayLike, spacing: float) -> FloatArray:
    """Grid points ``[N, 2]`` inside ``polygon``, ``spacing`` apart, on a grid aligned with its
    longest edge and centred on its extent (so a rectangle gets even margins)."""
    p = np.asarray(polygon, dtype=np.float64)
    edges = np.roll(p, -1, axis=0) - p
    k = int(np.argmax(np.hypot(edges[:, 0], edges[:, 1])))
    u = edges[k] / np.hypot(*edges[k])
    v = np.array([-u[1], u[0]])
    local = (p - p[k]) @ np.column_stack([u, v])
    lo, hi = local.min(axis=0), local.max(axis=0)
    axes = []
    for d in range(2):
        n = max(1, math.ceil((hi[d] - lo[d]) / spacing - 1e-6))  # margins in (0, spacing / 2]
        start = lo[d] + 0.5 * ((hi[d] - lo[d]) - (n - 1) * spacing)
        axes.append(start + spacing * np.arange(n))
    gu, gv = np.meshgrid(axes[0], axes[1], indexing="ij")
    grid = np.column_stack([gu.ravel(), gv.ravel()])
    inside = grid[_points_in_polygon(grid, local)]
    return p[k] + inside[:, :1] * u + inside[:, 1:] * v


def label(text: str, center: ArrayLike, height: float) -> FloatArray:
    """Points ``[N, 2]`` writing ``text`` (letters and digits, 5×7 glyphs) ``height`` metres
    tall, centred on ``center``, read along +x with +y up. Other characters leave a gap."""
    pitch = height / 7.0
    sub = (np.arange(_LABEL_SUBPIXELS) + 0.5) / _LABEL_SUBPIXELS - 0.5
    cells = []
    for i, char in enumerate(text.upper()):
        rows = _GLYPHS.get(char, ".....").split("/")
        for r, row in enumerate(rows):
            cells += [(6 * i + c, 6 - r) for c, lit in enumerate(row) if lit == "#"]
    if not cells:
        return np.zeros((0, 2))
    width = 6 * len(text) - 1
    cxy = (np.asarray(cells, dtype=np.float64) + 0.5 - [width / 2.0, 3.5]) * pitch
    du, dv = np.meshgrid(sub * pitch, sub * pitch, indexing="ij")
    offsets = np.column_stack([du.ravel(), dv.ravel()])
    return (cxy[:, None, :] + offsets[None, :, :]).reshape(-1, 2) + np.asarray(center)


def obstacles_cloud(arena: Arena, obstacles: Sequence[Obstacle]) -> PointCloud:
    """Arena walls and obstacles in ``world``: edges of every footprint at the floor and at
    its height, vertical edges at its corners, and its top filled, in the colour of its kind
    (edges darker); the arena's outline at the floor and at :data:`ARENA_WALL_HEIGHT`."""
    corners = np.array(
        [
            [arena.x_min, arena.y_min],
            [arena.x_max, arena.y_min],
            [arena.x_max, arena.y_max],
            [arena.x_min, arena.y_max],
        ]
    )
    layers: list[tuple[FloatArray, RGBA | NDArray[np.uint8]]] = [
        (_prism_edges(corners, ARENA_WALL_HEIGHT), ARENA_COLOR)
    ]
    for ob in obstacles:
        color = KIND_COLORS.get(ob.kind, DEFAULT_KIND_COLOR)
        layers.append((_with_z(fill(ob.polygon, TOP_SPACING), ob.height), color))
        layers.append((_prism_edges(ob.polygon, ob.height), _shade(color, _EDGE_SHADE)))
    return _cloud("world", 0, layers)


def _prism_edges(polygon: FloatArray, height: float) -> FloatArray:
    outline = ring(polygon, EDGE_SPACING)
    n = max(1, math.ceil(height / EDGE_SPACING))
    z = np.arange(1, n) * (height / n)
    verticals = [np.column_stack([np.tile(v, (len(z), 1)), z]) for v in polygon]
    return np.vstack([_with_z(outline, 0.0), _with_z(outline, height), *verticals])


def zones_cloud(regions: Sequence[Region]) -> PointCloud:
    """The zones in ``world``: filled in their colours, a dark border, and their names written
    in dark glyphs (at most :data:`LABEL_HEIGHT` tall) around the inside point farthest from
    the border, small enough to stay inside."""
    layers: list[tuple[FloatArray, RGBA | NDArray[np.uint8]]] = []
    names: list[tuple[FloatArray, RGBA | NDArray[np.uint8]]] = []
    for region in regions:
        poly = region.as_polygon()
        layers.append((_with_z(fill(poly, FILL_SPACING), ZONE_Z), tuple(region.color)))  # type: ignore[arg-type]
        layers.append((_with_z(ring(poly, EDGE_SPACING / 2), ZONE_EDGE_Z), ZONE_EDGE_COLOR))
        spots = fill(poly, LABEL_SEARCH_SPACING)
        if not len(spots):  # a thin or hollow zone: search the fine grid
            spots = fill(poly, FILL_SPACING)
            if not len(spots):
                continue
        depth = polygon_signed_distance(spots, poly)
        k = int(np.argmax(depth))
        half_width = (6 * len(region.name) - 1) / 14.0  # per metre of height
        height = min(LABEL_HEIGHT, float(depth[k]) / math.hypot(0.5, half_width))
        names.append((_with_z(label(region.name, spots[k], height), LABEL_Z), ZONE_EDGE_COLOR))
    return _cloud("world", 0, layers + names)


def path_color(s: ArrayLike) -> NDArray[np.uint8]:
    """Colours ``[N, 4]`` (uint8) of path positions ``s`` in [0, 1] (0 the start, 1 the end)."""
    stops = np.asarray(PATH_STOPS, dtype=np.float64)
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0) * (len(stops) - 1)
    k = np.minimum(s.astype(int), len(stops) - 2)
    w = (s - k)[:, None]
    rgba = stops[k] * (1.0 - w) + stops[k + 1] * w
    return np.round(255 * rgba).astype(np.uint8)


def path_cloud(trajectory: ArrayLike) -> PointCloud:
    """The expert path in ``world``: each of the ``T+1`` poses as a centre point and a ring of
    :data:`POSE_MARK_RADIUS` (the first ``13 (T+1)`` points, pose by pose), then three lines
    (:data:`PATH_LANES`) of points every :data:`FILL_SPACING` between consecutive poses, all
    coloured by time (:data:`PATH_STOPS`); field ``t`` holds the time step of each point (an
    integer on the poses)."""
    xy = np.asarray(trajectory, dtype=np.float64)[:, :2]
    horizon = len(xy) - 1
    parts, times = [], []
    for k in range(horizon):
        a, b = xy[k], xy[k + 1]
        length = float(np.hypot(*(b - a)))
        n = max(1, math.ceil(length / FILL_SPACING))
        s = np.arange(1, n) / n
        if not len(s):
            continue
        normal = np.array([a[1] - b[1], b[0] - a[0]]) / length
        line = a + s[:, None] * (b - a)
        parts += [line + offset * normal for offset in PATH_LANES]
        times += [k + s] * len(PATH_LANES)
    ang = np.arange(12) * (2.0 * math.pi / 12)
    mark = np.vstack([[0.0, 0.0], POSE_MARK_RADIUS * np.column_stack([np.cos(ang), np.sin(ang)])])
    poses = (xy[:, None, :] + mark[None, :, :]).reshape(-1, 2)
    t = np.concatenate([np.repeat(np.arange(horizon + 1, dtype=np.float64), len(mark)), *times])
    points = np.vstack([poses, *parts]) if parts else poses
    colors = path_color(t / max(horizon, 1))
    return _cloud("world", 0, [(_with_z(points, PATH_Z), colors)], t=t)


def footprint_cloud(robot_radius: float, stamp_ns: int, frame_id: str = "base_link") -> PointCloud:
    """The robot's footprint in its own frame: a filled disc of ``robot_radius`` with a dark
    rim and a dark heading line along +x to just past the rim."""
    n = max(8, math.ceil(2.0 * math.pi * robot_radius / (EDGE_SPACING / 2)))
    ang = np.arange(n) * (2.0 * math.pi / n)
    rim = robot_radius * np.column_stack([np.cos(ang), np.sin(ang)])
    disc = fill(robot_radius * np.column_stack([np.cos(ang[::2]), np.sin(ang[::2])]), FILL_SPACING)
    steps = math.ceil((robot_radius + 0.15) / (EDGE_SPACING / 2))
    heading = np.column_stack([np.arange(steps) * (EDGE_SPACING / 2), np.zeros(steps)])
    layers: list[tuple[FloatArray, RGBA | NDArray[np.uint8]]] = [
        (_with_z(disc, ROBOT_Z), ROBOT_COLOR),
        (_with_z(rim, ROBOT_Z + 0.005), ROBOT_EDGE_COLOR),
        (_with_z(heading, ROBOT_Z + 0.005), ROBOT_EDGE_COLOR),
    ]
    return _cloud(frame_id, stamp_ns, layers)


def unpack(cloud: PointCloud) -> np.ndarray:
    """The points of a cloud written here, as a numpy structured array (its field names)."""
    names, formats, offsets = [], [], []
    for f in cloud.fields:
        names.append(f.name)
        formats.append("<f4" if f.type == PackedElementField.FLOAT32 else "u1")
        offsets.append(f.offset)
    dtype = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": cloud.point_stride}
    )
    return np.frombuffer(cloud.data, dtype=dtype)
