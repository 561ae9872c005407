"""What the Parquet export holds: its columns (type, shape, meaning) and its shard names.

:mod:`datagen.release.export` writes shards of these columns; :mod:`datagen.release.croissant`
describes them.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from schemas.manifest import FileEntry, Manifest
from schemas.splits import SPLIT_NAMES

_SHARD = re.compile(r"^(?P<split>[a-z0-9]+)-(?P<index>\d{5})-of-(?P<count>\d{5})\.parquet$")


@dataclass(frozen=True)
class Column:
    """One column (or struct member) of the export: its type, shape and meaning.

    ``kind`` is ``text``, ``int``, ``float``, ``bool``, ``image`` or ``struct`` (with
    ``members``); ``shape`` is ``()`` for a scalar, else the list dimensions, outermost first,
    ``-1`` where the length varies (``(-1, 3)``: a list of triples).
    """

    name: str
    kind: str
    description: str
    shape: tuple[int, ...] = ()
    members: tuple[Column, ...] = ()


def _c(name: str, kind: str, description: str, *shape: int) -> Column:
    return Column(name, kind, description, tuple(shape))


def _struct(name: str, description: str, members: Sequence[Column], *shape: int) -> Column:
    return Column(name, "struct", description, tuple(shape), tuple(members))


_POSE = "(x, y, yaw) in the world frame: metres, metres, radians"

_POLYGON = "footprint polygon, counter-clockwise, (x, y) in metres"

#: Every column before the image columns, in table order.
COLUMNS: tuple[Column, ...] = (
    _c(
        "episode_id",
        "text",
        "episode id, e.g. test_000012 (split and index); its file is test/test_000012.mcap",
    ),
    _c("split", "text", "corpus split: train, val, test, ood0, ood1, ood2 or ood3"),
    _c("subset", "text", "STL subset: single-F, single-G, only-AND, only-OR or and-or"),
    _c("layout_family", "text", "generator family of the layout: id, ood1, ood2 or ood3"),
    _c("layout_id", "text", "layout instance; equal ids mean equal geometry and views"),
    _c("template_id", "text", "STL template the formula was drawn from: pool/subset/number"),
    _c("formula", "text", "the STL task in canonical text, e.g. F[11,15](agent in C)"),
    _c("seed", "int", "seed the episode was generated from"),
    _c("generator_version", "text", "warehouse-stl version that built the episode"),
    _c("config_hash", "text", "hash of the corpus content config"),
    _c("horizon", "int", "T: the trajectory has T + 1 poses, t = 0..T"),
    _c("dt", "float", "seconds per time step"),
    _c("d_max", "float", "largest step length, metres"),
    _c("dpsi_max", "float", "largest heading change per step, radians"),
    _c("robot_radius", "float", "radius of the robot's footprint disc, metres"),
    _c("start_pose", "float", f"pose at t = 0, {_POSE}", 3),
    _c("trajectory", "float", f"certified expert poses t = 0..T, {_POSE}", -1, 3),
    _c("speed", "float", "expert speed at each step, m/s", -1),
    _c("turn_rate", "float", "expert turn rate at each step, rad/s", -1),
    _c("robustness", "float", "exact STL robustness of the expert (at least 0.1)"),
    _c("min_clearance", "float", "smallest swept clearance to obstacles and walls, metres"),
    _c("max_step", "float", "largest step of the expert, metres"),
    _c("max_turn", "float", "largest heading change of the expert per step, radians"),
    _c("stl_ok", "bool", "robustness > 0"),
    _c("collision_free", "bool", "the swept footprint clears every obstacle, inside the arena"),
    _c("feasible", "bool", "every step within d_max and every turn within dpsi_max"),
    _c("planner", "text", "planner that produced the expert"),
    _struct(
        "arena",
        "the walled rectangle, metres",
        [
            _c("x_min", "float", "west wall, x in metres"),
            _c("x_max", "float", "east wall, x in metres"),
            _c("y_min", "float", "south wall, y in metres"),
            _c("y_max", "float", "north wall, y in metres"),
        ],
    ),
    _struct(
        "zones",
        "the four floor zones the formulas name (A, B, C, D)",
        [
            _c("name", "text", "region name used in formulas: A, B, C or D"),
            _c("shape", "text", "circle, rect (axis-aligned) or polygon"),
            _c("center", "float", "centre (circle, rect) or vertex centroid (polygon), metres", 2),
            _c("radius", "float", "circle radius, metres (0 otherwise)"),
            _c("size", "float", "rect extent along x and y, metres (0 otherwise)", 2),
            _c("vertices", "float", "polygon vertices, metres (empty otherwise)", -1, 2),
            _c("color", "float", "floor marking colour, RGBA in 0..1", 4),
        ],
        -1,
    ),
    _struct(
        "obstacles",
        "racks, shelves, pallets and walls",
        [
            _c("kind", "text", "rack, shelf, pallet or wall"),
            _c("vertices", "float", _POLYGON, -1, 2),
            _c("height", "float", "height above the floor, metres"),
        ],
        -1,
    ),
    _struct(
        "cameras",
        "the calibrated ceiling cameras (pinhole, optical convention: z forward, y down)",
        [
            _c("name", "text", "camera name; its t = 0 view is the column image_<name>"),
            _c("width", "int", "image width, pixels"),
            _c("height", "int", "image height, pixels"),
            _c("K", "float", "intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]", 3, 3),
            _c("world_from_camera", "float", "4x4 pose of the camera frame in the world", 4, 4),
        ],
        -1,
    ),
)


def image_column(camera: str) -> Column:
    """The column of ``camera``'s t = 0 view."""
    return _c(
        f"image_{camera}",
        "image",
        f"static view of camera {camera} at t = 0 (the model input), the episode's file as stored",
    )


def columns_for(cameras: Sequence[str]) -> tuple[Column, ...]:
    """Every column of an export of a corpus with ``cameras``, in table order."""
    return (*COLUMNS, *(image_column(c) for c in cameras))


def shard_name(split: str, index: int, count: int) -> str:
    """``<split>-NNNNN-of-MMMMM.parquet``, shard ``index`` (from 0) of ``count``."""
    return f"{split}-{index:05d}-of-{count:05d}.parquet"


def parse_shard_name(name: str) -> tuple[str, int, int] | None:
    """``(split, index, count)`` of a shard file name, or None for any other name."""
    m = _SHARD.match(name)
    if m is None or m["split"] not in SPLIT_NAMES:
        return None
    return m["split"], int(m["index"]), int(m["count"])


def shard_entries(manifest: Manifest) -> list[FileEntry]:
    """The manifest's entries of Parquet shards (of any output folder inside the corpus)."""
    return [
        e
        for e in manifest.files
        if e.split and parse_shard_name(e.path.rsplit("/", 1)[-1]) is not None
    ]
