"""Episode files: one MCAP file per episode, protobuf-encoded throughout.

:class:`Episode` holds everything of one episode in memory; :func:`write_episode` stores it
as an MCAP file (zstd chunks, summary, message index, every schema embedded as a
FileDescriptorSet) that opens in Rerun and Foxglove, and :func:`read_episode` reads it back
exactly. :func:`read_metadata` returns only the ``episode`` metadata record.

Stream images are written in chunks of their own, so ``read_episode(path, stream=False)``
does not even decompress them. Version-3 files also carry point clouds for viewers
(:mod:`schemas.clouds`, in a chunk of their own); readers here skip them.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import struct
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.message import DecodeError
from google.protobuf.message import Message as ProtoMessage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import ChunkIndex
from mcap.records import Message as McapMessage
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set
from numpy.typing import ArrayLike, NDArray

from schemas import __version__, clouds, stl
from schemas.certify import Certificate, certify
from schemas.errors import WarehouseSTLError
from schemas.geometry import Arena, Obstacle, Region, Shape
from schemas.proto import warehouse_stl_pb2 as pb
from schemas.splits import SPLIT_NAMES

try:  # zstandard is what mcap decompresses zstd chunks with
    from zstandard import ZstdError
except ImportError:  # pragma: no cover - mcap cannot read zstd chunks without it
    ZstdError = McapError  # type: ignore[assignment,misc]

FloatArray = NDArray[np.float64]

#: Version of the episode file format written here (3: point clouds that Rerun and Foxglove
#: draw natively; 2: the ``ood0`` split, and ``test``/``val`` on the training layouts).
FORMAT_VERSION = 3
#: Format versions read here: version 2 files read exactly as before (they have no clouds).
READ_FORMAT_VERSIONS: tuple[int, ...] = (2, 3)
#: Name of the MCAP metadata record that describes the episode.
METADATA_NAME = "episode"
#: Keys of the ``episode`` metadata record, then the ones this version adds.
METADATA_KEYS: tuple[str, ...] = (
    "format_version",
    "episode_id",
    "split",
    "subset",
    "layout_family",
    "layout_id",
    "template_id",
    "formula",
    "seed",
    "generator_version",
    "config_hash",
    "horizon",
    "dt",
    "frame_stride",
)
#: Splits of the corpus, in table order (declared in :mod:`schemas.splits`).
SPLITS: tuple[str, ...] = SPLIT_NAMES
#: STL subsets of the corpus (the paper's table columns).
SUBSETS: tuple[str, ...] = ("single-F", "single-G", "only-AND", "only-OR", "and-or")
#: Encodings accepted for camera images.
IMAGE_FORMATS: tuple[str, ...] = ("jpeg", "png")

WORLD_FRAME = "world"
ROBOT_FRAME = "base_link"
TOPIC_TASK = "/task"
TOPIC_MAP = "/map"
TOPIC_SCENE = "/map/scene"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_TRAJECTORY = "/expert/trajectory"
TOPIC_STATE = "/expert/state"
TOPIC_TF = "/tf"
TOPIC_CERTIFICATE = "/expert/certificate"
TOPIC_MAP_OBSTACLES = "/map/obstacles"
TOPIC_MAP_ZONES = "/map/zones"
TOPIC_PATH = "/expert/path"
TOPIC_FOOTPRINT = "/robot/footprint"
#: Point-cloud topics for viewers (format 3); readers of the episode skip them.
VIEWER_TOPICS: tuple[str, ...] = (TOPIC_MAP_OBSTACLES, TOPIC_MAP_ZONES, TOPIC_PATH, TOPIC_FOOTPRINT)

#: Chunks close after this many uncompressed bytes.
CHUNK_SIZE = 1 << 20
_PROFILE = "warehouse_stl"
_LIBRARY = f"warehouse-stl/{__version__}"
_NS = 1_000_000_000
_CAMERA_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_IMAGE_MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}
_MAGIC = b"\x89MCAP0\r\n"
_FOOTER = struct.Struct("<BQQQI")  # opcode, record length, summary_start, offsets, crc
_DATA_END = struct.Struct("<BQI")  # opcode, record length, data section crc
_OP_FOOTER, _OP_DATA_END = 0x02, 0x0F
_ROTATION_TOLERANCE = 1e-6


class CorruptEpisodeError(WarehouseSTLError):
    """An episode file is truncated, damaged, incomplete or of another format version."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = os.fspath(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self) -> tuple[type[CorruptEpisodeError], tuple[str, str]]:
        return (type(self), (self.path, self.reason))


def camera_image_topic(camera: str) -> str:
    """The image topic of camera ``camera``."""
    return f"/cameras/{camera}/image"


def camera_calibration_topic(camera: str) -> str:
    """The calibration topic of camera ``camera``."""
    return f"/cameras/{camera}/calibration"


def log_time_ns(t: int, dt: float) -> int:
    """The MCAP log time (nanoseconds from 0) of time step ``t``."""
    return int(round(t * dt * _NS))


# --------------------------------------------------------------------------- data model


def _quaternion_from_rotation(r: FloatArray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)`` of a rotation matrix, ``w >= 0`` (Shepperd's method)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4.0)
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = (s / 4.0, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s)
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = ((r[0, 1] + r[1, 0]) / s, s / 4.0, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = ((r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4.0, (r[1, 0] - r[0, 1]) / s)
    return _normalised_quaternion(q)


def _normalised_quaternion(q: Iterable[float]) -> tuple[float, float, float, float]:
    x, y, z, w = (float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError(f"quaternion must be finite and non-zero, got {(x, y, z, w)}")
    if abs(n - 1.0) > 1e-12:  # leave unit quaternions bit for bit as they are
        x, y, z, w = x / n, y / n, z / n, w / n
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    return (x, y, z, w)


def _rotation_from_quaternion(q: tuple[float, float, float, float]) -> FloatArray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ],
        dtype=np.float64,
    )


def _yaw_quaternion(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def _frozen_array(value: ArrayLike, shape: tuple[int, ...], what: str) -> FloatArray:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{what} must have shape {list(shape)}, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite")
    arr.setflags(write=False)
    return arr


def _equal(a: Any, b: Any) -> bool:
    """Exact, field-by-field equality that also handles numpy arrays."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.shape == b.shape
            and a.dtype == b.dtype
            and bool(np.array_equal(a, b))
        )
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        if type(a) is not type(b):
            return False
        return all(
            _equal(getattr(a, f.name), getattr(b, f.name))
            for f in dataclasses.fields(a)
            if f.compare
        )
    if isinstance(a, (list, tuple)):
        return (
            isinstance(b, (list, tuple))
            and len(a) == len(b)
            and all(_equal(x, y) for x, y in zip(a, b, strict=True))
        )
    if isinstance(a, Mapping):
        return (
            isinstance(b, Mapping)
            and list(a.keys()) == list(b.keys())
            and all(_equal(a[k], b[k]) for k in a)
        )
    return bool(a == b) and type(a) is type(b)


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole ceiling camera (no distortion), in the optical convention: z forward, x right,
    y down.

    The rotation of ``world_from_camera`` is stored in files as a unit quaternion (the
    ``/tf_static`` transform); it is normalised on construction to the exact matrix of that
    quaternion, so a camera survives a write and a read bit for bit.
    """

    name: str  # frame id and topic segment, e.g. "cam0"
    width: int  # image width in pixels
    height: int  # image height in pixels
    K: FloatArray  # 3x3 intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    world_from_camera: FloatArray  # 4x4 pose of the camera frame in the world
    rotation_xyzw: tuple[float, float, float, float] | None = None  # orientation as a unit
    # quaternion (x, y, z, w); derived from world_from_camera when None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _CAMERA_NAME.match(self.name):
            raise ValueError(f"camera name must match {_CAMERA_NAME.pattern}, got {self.name!r}")
        if self.name in (WORLD_FRAME, ROBOT_FRAME):
            raise ValueError(f"camera name {self.name!r} is a reserved frame id")
        for what in ("width", "height"):
            value = getattr(self, what)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(
                    f"camera {self.name}: {what} must be a positive int, got {value!r}"
                )
            object.__setattr__(self, what, int(value))
        k = _frozen_array(self.K, (3, 3), f"camera {self.name}: K")
        if not (k[0, 0] > 0 and k[1, 1] > 0 and k[1, 0] == 0 and tuple(k[2]) == (0.0, 0.0, 1.0)):
            raise ValueError(
                f"camera {self.name}: K is not a pinhole intrinsic matrix: {k.tolist()}"
            )
        pose = _frozen_array(
            self.world_from_camera, (4, 4), f"camera {self.name}: world_from_camera"
        )
        rot = pose[:3, :3]
        if tuple(pose[3]) != (0.0, 0.0, 0.0, 1.0) or not (
            np.allclose(rot.T @ rot, np.eye(3), atol=_ROTATION_TOLERANCE) and np.linalg.det(rot) > 0
        ):
            raise ValueError(f"camera {self.name}: world_from_camera is not a rigid transform")
        if self.rotation_xyzw is None:
            q = _quaternion_from_rotation(rot)
        else:
            q = _normalised_quaternion(self.rotation_xyzw)
            if not np.allclose(_rotation_from_quaternion(q), rot, atol=_ROTATION_TOLERANCE):
                raise ValueError(
                    f"camera {self.name}: rotation_xyzw disagrees with world_from_camera"
                )
        exact = np.eye(4)
        exact[:3, :3] = _rotation_from_quaternion(q)
        exact[:3, 3] = pose[:3, 3]
        exact.setflags(write=False)
        object.__setattr__(self, "K", k)
        object.__setattr__(self, "world_from_camera", exact)
        object.__setattr__(self, "rotation_xyzw", q)

    def __eq__(self, other: object) -> bool:
        return _equal(self, other)

    __hash__ = None  # type: ignore[assignment]

    @property
    def position(self) -> FloatArray:
        """The optical centre in the world frame."""
        return self.world_from_camera[:3, 3]


@dataclass(frozen=True)
class EncodedImage:
    """One encoded camera image."""

    data: bytes  # the encoded file contents
    format: str  # "jpeg" or "png"

    def __post_init__(self) -> None:
        _check_image(self.data, self.format, "image")


@dataclass(frozen=True)
class StreamFrame:
    """One image of the stream (the scene with the robot) at time step ``t``."""

    t: int  # time step, 0 < t <= horizon, a multiple of the episode's frame_stride
    camera: str  # name of the camera that took it
    data: bytes  # the encoded file contents
    format: str  # "jpeg" or "png"

    def __post_init__(self) -> None:
        if isinstance(self.t, bool) or not isinstance(self.t, (int, np.integer)):
            raise ValueError(f"stream frame t must be an int, got {self.t!r}")
        object.__setattr__(self, "t", int(self.t))
        _check_image(self.data, self.format, f"stream frame t={self.t} of {self.camera}")


def _check_image(data: bytes, fmt: str, what: str) -> None:
    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"{what}: format must be one of {IMAGE_FORMATS}, got {fmt!r}")
    if not isinstance(data, bytes):
        raise ValueError(f"{what}: data must be bytes, got {type(data).__name__}")
    if not data.startswith(_IMAGE_MAGIC[fmt]):
        raise ValueError(f"{what}: data is not a {fmt} file")


def _check_int(value: Any, what: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{what} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _check_positive(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{what} must be a number, got {value!r}")
    value = float(value)
    if not (value > 0.0 and math.isfinite(value)):
        raise ValueError(f"{what} must be positive and finite, got {value}")
    return value


@dataclass(eq=False, kw_only=True)
class Episode:
    """Everything of one episode: metadata, task, layout, cameras, images, expert, certificate.

    Equality is exact and field by field (arrays included), so ``read_episode(p) == e``
    after ``write_episode(p, e)``.
    """

    # metadata
    episode_id: str  # "<split>_<index:06d>"
    split: str  # one of SPLITS
    subset: str  # one of SUBSETS
    layout_family: str  # generator-parameter family of the layout, e.g. "id"
    layout_id: str  # identifier of the layout instance
    template_id: str  # identifier of the STL template the formula came from
    formula: str  # canonical STL text (str(schemas.stl.parse(formula)) == formula)
    seed: int  # seed the episode was generated from
    generator_version: str  # version of the generator that made it
    config_hash: str  # hash of the generator configuration
    horizon: int  # T: the trajectory has T+1 poses
    dt: float  # seconds per time step
    # task
    start_pose: tuple[float, float, float]  # (x, y, yaw) of pose 0
    d_max: float  # largest step length, metres
    dpsi_max: float  # largest heading change per step, radians
    robot_radius: float  # footprint disc radius, metres
    # layout
    arena: Arena  # walled rectangle
    obstacles: list[Obstacle]  # racks, shelves, pallets, walls
    regions: list[Region]  # task regions, unique names
    # cameras and images
    cameras: list[Camera]  # ceiling cameras, unique names
    images: dict[str, EncodedImage]  # static scene at t = 0 per camera name (the model input)
    stream: list[StreamFrame] = field(default_factory=list)  # images with the robot, sorted by
    # (t, camera order)
    frame_stride: int = 1  # stream frames are taken every frame_stride steps
    # expert
    trajectory: FloatArray  # [T+1, 3] expert poses (x, y, yaw), pose 0 = start_pose
    v: FloatArray  # [T+1] speed at each step, m/s
    w: FloatArray  # [T+1] turn rate at each step, rad/s
    certificate: Certificate  # exact checks of the expert trajectory

    def __post_init__(self) -> None:
        self.validate()

    def __eq__(self, other: object) -> bool:
        return _equal(self, other)

    __hash__ = None  # type: ignore[assignment]

    def certify(
        self, trajectory: ArrayLike | None = None, formula: stl.Formula | None = None
    ) -> Certificate:
        """Exact checks of ``trajectory`` ``[T+1, 3]`` (default: the stored expert) against
        this episode's formula, obstacles, arena and limits."""
        return certify(
            self.trajectory if trajectory is None else trajectory,
            formula
            if formula is not None
            else stl.parse(self.formula, horizon=self.horizon, regions=None),
            self.regions,
            self.obstacles,
            self.arena,
            d_max=self.d_max,
            dpsi_max=self.dpsi_max,
            robot_radius=self.robot_radius,
        )

    def validate(self) -> None:
        """Check every field (and normalise arrays); raises ``ValueError`` naming the problem."""
        texts = ("episode_id", "layout_family", "layout_id", "template_id", "formula")
        for name in (*texts, "generator_version", "config_hash"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{name} must be a string, got {getattr(self, name)!r}")
        if not self.episode_id or "/" in self.episode_id:
            raise ValueError(f"episode_id must be a non-empty name, got {self.episode_id!r}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        if self.subset not in SUBSETS:
            raise ValueError(f"subset must be one of {SUBSETS}, got {self.subset!r}")
        if not self.formula:
            raise ValueError("formula must not be empty")
        self.seed = _check_int(self.seed, "seed", 0)
        self.horizon = _check_int(self.horizon, "horizon", 1)
        self.frame_stride = _check_int(self.frame_stride, "frame_stride", 1)
        self.dt = _check_positive(self.dt, "dt")
        self.d_max = _check_positive(self.d_max, "d_max")
        self.dpsi_max = _check_positive(self.dpsi_max, "dpsi_max")
        self.robot_radius = _check_positive(self.robot_radius, "robot_radius")
        x, y, yaw = _frozen_array(self.start_pose, (3,), "start_pose").tolist()
        self.start_pose = (x, y, yaw)
        if not isinstance(self.arena, Arena):
            raise ValueError(f"arena must be a schemas.geometry.Arena, got {type(self.arena)}")
        self.obstacles = list(self.obstacles)
        if not all(isinstance(o, Obstacle) for o in self.obstacles):
            raise ValueError("obstacles must be schemas.geometry.Obstacle instances")
        self.regions = list(self.regions)
        if not all(isinstance(r, Region) for r in self.regions):
            raise ValueError("regions must be schemas.geometry.Region instances")
        names = [r.name for r in self.regions]
        if len(set(names)) != len(names):
            raise ValueError(f"region names must be unique, got {names}")
        self.cameras = list(self.cameras)
        if not self.cameras or not all(isinstance(c, Camera) for c in self.cameras):
            raise ValueError("cameras must be a non-empty list of Camera")
        cams = [c.name for c in self.cameras]
        if len(set(cams)) != len(cams):
            raise ValueError(f"camera names must be unique, got {cams}")
        self.images = dict(self.images)
        if sorted(self.images) != sorted(cams):
            raise ValueError(
                f"images must hold one image per camera {cams}, got {list(self.images)}"
            )
        if not all(isinstance(i, EncodedImage) for i in self.images.values()):
            raise ValueError("images must be EncodedImage instances")
        self.images = {name: self.images[name] for name in cams}
        self.stream = list(self.stream)
        order = {name: i for i, name in enumerate(cams)}
        keys = []
        for frame in self.stream:
            if not isinstance(frame, StreamFrame):
                raise ValueError("stream must hold StreamFrame instances")
            if frame.camera not in order:
                raise ValueError(f"stream frame t={frame.t}: unknown camera {frame.camera!r}")
            if not 0 < frame.t <= self.horizon or frame.t % self.frame_stride:
                raise ValueError(
                    f"stream frame t={frame.t} must be in 1..{self.horizon} and a multiple "
                    f"of frame_stride={self.frame_stride}"
                )
            keys.append((frame.t, order[frame.camera]))
        if any(a >= b for a, b in zip(keys, keys[1:], strict=False)):
            raise ValueError("stream frames must be unique and sorted by (t, camera order)")
        steps = self.horizon + 1
        self.trajectory = _frozen_array(self.trajectory, (steps, 3), "trajectory")
        self.v = _frozen_array(self.v, (steps,), "v")
        self.w = _frozen_array(self.w, (steps,), "w")
        if tuple(self.trajectory[0].tolist()) != self.start_pose:
            raise ValueError(
                f"trajectory[0] {self.trajectory[0].tolist()} is not the start pose "
                f"{self.start_pose}"
            )
        if not isinstance(self.certificate, Certificate):
            raise ValueError("certificate must be a schemas.certify.Certificate")


# --------------------------------------------------------------------------- messages


def _timestamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // _NS, nanos=ns % _NS)


def _metadata(ep: Episode) -> dict[str, str]:
    values = {
        "format_version": str(FORMAT_VERSION),
        "episode_id": ep.episode_id,
        "split": ep.split,
        "subset": ep.subset,
        "layout_family": ep.layout_family,
        "layout_id": ep.layout_id,
        "template_id": ep.template_id,
        "formula": ep.formula,
        "seed": str(ep.seed),
        "generator_version": ep.generator_version,
        "config_hash": ep.config_hash,
        "horizon": str(ep.horizon),
        "dt": repr(ep.dt),
        "frame_stride": str(ep.frame_stride),
    }
    return {k: values[k] for k in METADATA_KEYS}


def _task_nodes(formula: str, horizon: int) -> list[pb.StlNode]:
    phi = stl.parse(formula, horizon=horizon, regions=None)
    canonical = str(phi)
    if canonical != formula:
        raise ValueError(f"formula is not in canonical form: {formula!r} (canonical {canonical!r})")
    return [
        pb.StlNode(op=tok.op, a=tok.a, b=tok.b, region=tok.region, depth=tok.depth, arity=tok.arity)
        for tok in stl.structural_tokens(phi)
    ]


def _task_message(ep: Episode) -> pb.Task:
    x, y, yaw = ep.start_pose
    return pb.Task(
        formula=ep.formula,
        subset=ep.subset,
        template_id=ep.template_id,
        horizon=ep.horizon,
        dt=ep.dt,
        start_pose=pb.Pose2D(x=x, y=y, yaw=yaw),
        d_max=ep.d_max,
        dpsi_max=ep.dpsi_max,
        robot_radius=ep.robot_radius,
        nodes=_task_nodes(ep.formula, ep.horizon),
    )


def _points2(vertices: ArrayLike) -> list[pb.Point2]:
    return [pb.Point2(x=float(x), y=float(y)) for x, y in np.asarray(vertices, dtype=np.float64)]


def _layout_message(ep: Episode) -> pb.Layout:
    a = ep.arena
    return pb.Layout(
        layout_id=ep.layout_id,
        family=ep.layout_family,
        arena=pb.Arena(x_min=a.x_min, x_max=a.x_max, y_min=a.y_min, y_max=a.y_max),
        obstacles=[
            pb.Obstacle(kind=o.kind, polygon=_points2(o.vertices), height=o.height)
            for o in ep.obstacles
        ],
        regions=[
            pb.Region(
                name=r.name,
                shape=int(r.shape),
                polygon=_points2(r.as_polygon()),
                center=pb.Point2(x=r.center[0], y=r.center[1]),
                radius=r.radius,
                size=pb.Size2(x=r.size[0], y=r.size[1]),
                color=pb.ColorRGBA(r=r.color[0], g=r.color[1], b=r.color[2], a=r.color[3]),
            )
            for r in ep.regions
        ],
    )


def _triangulate(polygon: FloatArray) -> list[tuple[int, int, int]]:
    """Ear-clipping triangulation of a simple polygon (either orientation)."""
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

    tris: list[tuple[int, int, int]] = []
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


def _color(rgba: Iterable[float]) -> Color:
    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a)


def _prism(polygon: FloatArray, height: float, rgba: Iterable[float]) -> TriangleListPrimitive:
    """An extruded footprint: side walls and a top cap, as an indexed triangle list."""
    n = len(polygon)
    points = [Point3(x=float(x), y=float(y), z=0.0) for x, y in polygon]
    points += [Point3(x=float(x), y=float(y), z=float(height)) for x, y in polygon]
    indices: list[int] = []
    for i in range(n):
        j = (i + 1) % n
        indices += [i, j, n + j, i, n + j, n + i]
    for a, b, c in _triangulate(polygon):
        indices += [n + a, n + b, n + c]
    return TriangleListPrimitive(
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        points=points,
        color=_color(rgba),
        indices=indices,
    )


def _flat(polygon: FloatArray, z: float, rgba: Iterable[float]) -> TriangleListPrimitive:
    points = [Point3(x=float(x), y=float(y), z=z) for x, y in polygon]
    indices = [i for tri in _triangulate(polygon) for i in tri]
    return TriangleListPrimitive(
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        points=points,
        color=_color(rgba),
        indices=indices,
    )


def _outline(polygon: FloatArray, z: float, rgba: Iterable[float]) -> LinePrimitive:
    return LinePrimitive(
        type=LinePrimitive.Type.LINE_LOOP,
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        thickness=0.05,
        scale_invariant=False,
        points=[Point3(x=float(x), y=float(y), z=z) for x, y in polygon],
        color=_color(rgba),
    )


def _scene_message(ep: Episode) -> SceneUpdate:
    stamp = _timestamp(0)
    a = ep.arena
    walls = np.array(
        [[a.x_min, a.y_min], [a.x_max, a.y_min], [a.x_max, a.y_max], [a.x_min, a.y_max]]
    )
    entities = [
        SceneEntity(
            timestamp=stamp,
            frame_id=WORLD_FRAME,
            id="arena",
            lines=[_outline(walls, 0.0, (0.2, 0.2, 0.2, 1.0))],
        )
    ]
    for i, ob in enumerate(ep.obstacles):
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=WORLD_FRAME,
                id=f"obstacle/{i:03d}",
                metadata=[KeyValuePair(key="kind", value=ob.kind)],
                triangles=[
                    _prism(
                        ob.polygon,
                        ob.height,
                        clouds.KIND_COLORS.get(ob.kind, clouds.DEFAULT_KIND_COLOR),
                    )
                ],
            )
        )
    for region in ep.regions:
        poly = region.as_polygon()
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=WORLD_FRAME,
                id=f"region/{region.name}",
                metadata=[KeyValuePair(key="shape", value=region.shape.name.lower())],
                triangles=[_flat(poly, 0.005, region.color)],
                lines=[_outline(poly, 0.01, (0.1, 0.1, 0.1, 1.0))],
            )
        )
    return SceneUpdate(entities=entities)


def _camera_transform(cam: Camera) -> FrameTransform:
    x, y, z = (float(c) for c in cam.world_from_camera[:3, 3])
    qx, qy, qz, qw = cam.rotation_xyzw  # type: ignore[misc]
    return FrameTransform(
        timestamp=_timestamp(0),
        parent_frame_id=WORLD_FRAME,
        child_frame_id=cam.name,
        translation=Vector3(x=x, y=y, z=z),
        rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
    )


def _calibration_message(cam: Camera) -> CameraCalibration:
    k = cam.K
    p = np.zeros((3, 4))
    p[:, :3] = k
    return CameraCalibration(
        timestamp=_timestamp(0),
        frame_id=cam.name,
        width=cam.width,
        height=cam.height,
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=k.reshape(-1).tolist(),
        R=np.eye(3).reshape(-1).tolist(),
        P=p.reshape(-1).tolist(),
    )


def _pose(x: float, y: float, yaw: float) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=0.0), orientation=_yaw_quaternion(yaw))


def _certificate_message(cert: Certificate) -> pb.Certificate:
    return pb.Certificate(**{f.name: getattr(cert, f.name) for f in dataclasses.fields(cert)})


# --------------------------------------------------------------------------- writing


class _TopicWriter:
    """An MCAP writer that registers one protobuf channel per topic on first use."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.mcap = McapWriter(
            stream,
            chunk_size=CHUNK_SIZE,
            compression=CompressionType.ZSTD,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self.mcap.start(profile=_PROFILE, library=_LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def write(self, topic: str, message: ProtoMessage, log_time: int, sequence: int = 0) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            type_name = message.DESCRIPTOR.full_name
            schema = self._schemas.get(type_name)
            if schema is None:
                schema = self.mcap.register_schema(
                    name=type_name,
                    encoding=SchemaEncoding.Protobuf,
                    data=build_file_descriptor_set(type(message)).SerializeToString(),
                )
                self._schemas[type_name] = schema
            channel = self.mcap.register_channel(
                topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema
            )
            self._channels[topic] = channel
        self.mcap.add_message(
            channel_id=channel,
            log_time=log_time,
            publish_time=log_time,
            data=message.SerializeToString(deterministic=True),
            sequence=sequence,
        )


def _write_mcap(stream: IO[bytes], ep: Episode, task: pb.Task) -> None:
    out = _TopicWriter(stream)
    out.mcap.add_metadata(METADATA_NAME, _metadata(ep))
    out.write(TOPIC_TASK, task, 0)
    out.write(TOPIC_MAP, _layout_message(ep), 0)
    out.write(TOPIC_SCENE, _scene_message(ep), 0)
    out.write(
        TOPIC_TF_STATIC, FrameTransforms(transforms=[_camera_transform(c) for c in ep.cameras]), 0
    )
    for cam in ep.cameras:
        out.write(camera_calibration_topic(cam.name), _calibration_message(cam), 0)
    for cam in ep.cameras:
        image = ep.images[cam.name]
        msg = CompressedImage(
            timestamp=_timestamp(0), frame_id=cam.name, data=image.data, format=image.format
        )
        out.write(camera_image_topic(cam.name), msg, 0)
    poses = [_pose(x, y, yaw) for x, y, yaw in ep.trajectory.tolist()]
    out.write(
        TOPIC_TRAJECTORY,
        PosesInFrame(timestamp=_timestamp(0), frame_id=WORLD_FRAME, poses=poses),
        0,
    )
    out.write(TOPIC_CERTIFICATE, _certificate_message(ep.certificate), 0)
    # The viewers' clouds get a chunk of their own, so readers that skip them never read it.
    out.mcap.flush()
    out.write(TOPIC_MAP_OBSTACLES, clouds.obstacles_cloud(ep.arena, ep.obstacles), 0)
    out.write(TOPIC_MAP_ZONES, clouds.zones_cloud(ep.regions), 0)
    out.write(TOPIC_PATH, clouds.path_cloud(ep.trajectory), 0)
    out.mcap.flush()
    footprint = clouds.footprint_cloud(ep.robot_radius, 0, ROBOT_FRAME)

    frames: dict[int, list[StreamFrame]] = {}
    for frame in ep.stream:
        frames.setdefault(frame.t, []).append(frame)
    traj, v, w = ep.trajectory.tolist(), ep.v.tolist(), ep.w.tolist()
    for t in range(ep.horizon + 1):
        ns = log_time_ns(t, ep.dt)
        x, y, yaw = traj[t]
        out.write(TOPIC_STATE, pb.EgoState(t=t, x=x, y=y, yaw=yaw, v=v[t], w=w[t]), ns, t)
        tf = FrameTransform(
            timestamp=_timestamp(ns),
            parent_frame_id=WORLD_FRAME,
            child_frame_id=ROBOT_FRAME,
            translation=Vector3(x=x, y=y, z=0.0),
            rotation=_yaw_quaternion(yaw),
        )
        out.write(TOPIC_TF, tf, ns, t)
        footprint.timestamp.CopyFrom(_timestamp(ns))
        out.write(TOPIC_FOOTPRINT, footprint, ns, t)
        if t in frames:
            # Stream images get chunks of their own, so readers can skip them cheaply.
            out.mcap.flush()
            for frame in frames[t]:
                msg = CompressedImage(
                    timestamp=_timestamp(ns),
                    frame_id=frame.camera,
                    data=frame.data,
                    format=frame.format,
                )
                out.write(camera_image_topic(frame.camera), msg, ns, t)
            out.mcap.flush()
    out.mcap.finish()


def write_episode(path: str | os.PathLike[str], episode: Episode) -> None:
    """Write ``episode`` to the MCAP file ``path`` atomically and deterministically.

    The file is written to a temporary file in the same folder, synced and renamed over
    ``path``; on any error no file is left behind and an existing ``path`` is untouched.
    """
    if not isinstance(episode, Episode):
        raise TypeError(f"write_episode needs an Episode, got {type(episode).__name__}")
    episode.validate()
    for frame in episode.stream:
        if log_time_ns(frame.t, episode.dt) == 0:
            raise ValueError(f"dt={episode.dt} is too small: step {frame.t} falls at log time 0")
    task = _task_message(episode)
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise FileNotFoundError(f"folder of episode file does not exist: {folder}")
    fd, tmp = _create_temp(folder, target.name)
    try:
        with os.fdopen(fd, "wb") as f:
            _write_mcap(f, episode, task)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        with _suppress_os_error():
            os.unlink(tmp)
        raise
    _sync_folder(folder)


def _create_temp(folder: Path, name: str) -> tuple[int, str]:
    """A new, exclusively created temporary file next to ``name`` (permissions from the umask)."""
    for attempt in range(1000):
        tmp = os.path.join(folder, f".{name}.{os.getpid()}.{attempt}.tmp")
        try:
            return os.open(
                tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666
            ), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"could not create a temporary file for {name} in {folder}")


class _suppress_os_error:
    def __enter__(self) -> None:
        return None

    def __exit__(self, exc_type: object, exc: object, tb: object) -> bool:
        return isinstance(exc, OSError)


def _sync_folder(folder: Path) -> None:
    """Make the rename durable where the platform allows syncing a directory."""
    if not hasattr(os, "O_DIRECTORY"):
        return
    with _suppress_os_error():
        dir_fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


# --------------------------------------------------------------------------- reading

#: Exceptions that reading a damaged episode file can raise from the mcap/protobuf layers.
PARSE_ERRORS = (
    McapError,
    DecodeError,
    ZstdError,
    ValueError,
    KeyError,
    IndexError,
    EOFError,
    struct.error,
    OverflowError,
)


def _footer(tail: bytes) -> tuple[int, int, int, bytes]:
    """``(summary_start, summary_offset_start, summary_crc, crc-covered footer bytes)``."""
    if len(tail) != _FOOTER.size + len(_MAGIC) or tail[-len(_MAGIC) :] != _MAGIC:
        raise ValueError("no MCAP end magic (truncated file?)")
    opcode, length, start, offsets, crc = _FOOTER.unpack(tail[: _FOOTER.size])
    if opcode != _OP_FOOTER or length != _FOOTER.size - 9:
        raise ValueError("no MCAP footer (truncated file?)")
    return start, offsets, crc, tail[: _FOOTER.size - 4]


def _check_summary(f: IO[bytes], size: int) -> tuple[int, bytes]:
    """Verify the magic, the footer and the summary section's CRC of a file of ``size``
    bytes; return where the summary starts and its bytes (up to the footer)."""
    tail_size = _FOOTER.size + len(_MAGIC)
    if size < len(_MAGIC) + _DATA_END.size + tail_size:
        raise ValueError(f"file too short for an MCAP file ({size} bytes)")
    f.seek(0)
    if f.read(len(_MAGIC)) != _MAGIC:
        raise ValueError("not an MCAP file (bad magic)")
    f.seek(size - tail_size)
    start, _, crc, covered = _footer(f.read(tail_size))
    if start == 0:
        raise ValueError("the file has no summary section")
    if not len(_MAGIC) + _DATA_END.size <= start <= size - tail_size:
        raise ValueError(f"summary offset {start} out of range")
    if crc == 0:
        raise ValueError("the summary section has no CRC")
    if size - tail_size - start > MAX_SUMMARY_BYTES:
        raise ValueError(
            f"summary section of {size - tail_size - start} bytes (at most {MAX_SUMMARY_BYTES})"
        )
    f.seek(start)
    summary = f.read(size - tail_size - start)
    if len(summary) != size - tail_size - start:
        raise ValueError("the summary section is truncated")
    actual = zlib.crc32(covered, zlib.crc32(summary))
    if actual != crc:
        raise ValueError(f"summary CRC mismatch (stored {crc:#010x}, computed {actual:#010x})")
    return start, summary


def _check_data_section(f: IO[bytes], summary_start: int) -> None:
    """Verify the data section's CRC (covers the header, every chunk and the metadata)."""
    end = summary_start - _DATA_END.size
    f.seek(end)
    opcode, length, crc = _DATA_END.unpack(f.read(_DATA_END.size))
    if opcode != _OP_DATA_END or length != 4:
        raise ValueError("no DataEnd record before the summary")
    if crc == 0:
        raise ValueError("the data section has no CRC")
    f.seek(0)
    actual = 0
    remaining = end
    while remaining:
        block = f.read(min(remaining, 1 << 22))
        if not block:
            raise ValueError("unexpected end of data section")
        actual = zlib.crc32(block, actual)
        remaining -= len(block)
    if actual != crc:
        raise ValueError(f"data section CRC mismatch (stored {crc:#010x}, computed {actual:#010x})")


def _checked_metadata(records: list[dict[str, str]]) -> dict[str, str]:
    """The one ``episode`` metadata record among ``records``, its keys and version checked."""
    if len(records) != 1:
        raise ValueError(f"expected one {METADATA_NAME!r} metadata record, found {len(records)}")
    meta = records[0]
    missing = [k for k in METADATA_KEYS if k not in meta]
    if missing:
        raise ValueError(f"metadata record lacks keys {missing}")
    if meta["format_version"] not in {str(v) for v in READ_FORMAT_VERSIONS}:
        raise ValueError(
            f"unsupported format_version {meta['format_version']!r} "
            f"(this reader reads {', '.join(map(str, READ_FORMAT_VERSIONS))})"
        )
    return meta


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The ``episode`` metadata record of an episode file (all values strings).

    Reads only the summary and the record itself: the summary's CRC is checked, the record's
    place, length, keys and format version too, but its values are covered only by the data
    section's CRC, which :func:`read_episode` checks (and ``EpisodeDataset`` checks them
    against the task and layout messages and the file's place).
    """
    try:
        with open(path, "rb") as f:
            return read_summary(f).metadata
    except PARSE_ERRORS as exc:
        raise CorruptEpisodeError(path, str(exc) or type(exc).__name__) from exc


def file_identity(path: str | os.PathLike[str]) -> str:
    """A cheap identity of an episode file's bytes: its size and the CRCs of its data section
    and of its summary section, read from its DataEnd record and footer (two small reads).

    Every byte of a file this module writes is covered by one of the two CRCs, so another
    content gives another identity (up to CRC collisions); nothing is hashed. Raises
    :class:`CorruptEpisodeError` for a file without both CRCs (truncated, foreign, or written
    without CRCs).
    """
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            tail_size = _FOOTER.size + len(_MAGIC)
            if size < len(_MAGIC) + _DATA_END.size + tail_size:
                raise ValueError(f"file too short for an MCAP file ({size} bytes)")
            f.seek(size - tail_size)
            start, _, summary_crc, _ = _footer(f.read(tail_size))
            if not len(_MAGIC) + _DATA_END.size <= start <= size - tail_size:
                raise ValueError(f"summary offset {start} out of range")
            f.seek(start - _DATA_END.size)
            opcode, length, data_crc = _DATA_END.unpack(f.read(_DATA_END.size))
            if opcode != _OP_DATA_END or length != 4:
                raise ValueError("no DataEnd record before the summary")
            if not (data_crc and summary_crc):
                raise ValueError("the file has no data or summary CRC")
    except PARSE_ERRORS as exc:
        raise CorruptEpisodeError(path, str(exc) or type(exc).__name__) from exc
    return f"{size}-{data_crc:08x}-{summary_crc:08x}"


@dataclass(frozen=True)
class FileSummary:
    """What an episode file's summary section says that a reader needs to find messages.

    Every chunk index has been checked against the file (see :func:`read_summary`).
    """

    channels: dict[str, int]  # topic -> channel id, of the channels that have a schema
    chunks: tuple[ChunkIndex, ...]  # chunk index records, in file order
    metadata: dict[str, str]  # the ``episode`` metadata record (keys and version checked)
    size: int = 0  # bytes of the file
    data_end: int = 0  # where the data section's DataEnd record starts (chunks lie before it)


_OP_CHANNEL, _OP_CHUNK_INDEX, _OP_METADATA, _OP_METADATA_INDEX = 0x04, 0x08, 0x0C, 0x0D
_OP_CHUNK, _OP_MESSAGE_INDEX, _OP_MESSAGE, _OP_STATISTICS = 0x06, 0x07, 0x05, 0x0B
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_CHANNEL_IDS = struct.Struct("<HH")  # channel id, schema id
_CHUNK_INDEX = struct.Struct("<QQQQI")  # start, end time, chunk offset and length, offsets size
_INDEX_OFFSET = struct.Struct("<HQ")  # channel id, message index offset
_SIZES = struct.Struct("<QQ")  # (compressed, uncompressed) or (offset, length)
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, size, crc, compression
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, records length
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log/publish time
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length

#: Compressions a chunk may use.
CHUNK_COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "")
#: Largest uncompressed chunk a reader accepts. The writer closes a chunk once it holds
#: :data:`CHUNK_SIZE` bytes and gives stream images chunks of their own, so real chunks are a
#: few MiB at most; a claim beyond this is a damaged or forged file, refused before anything
#: is allocated for it.
MAX_CHUNK_BYTES = 256 << 20
#: Largest summary section read (real ones are a few KiB).
MAX_SUMMARY_BYTES = 16 << 20
#: Largest ``episode`` metadata record read (real ones are well under 1 KiB).
MAX_METADATA_BYTES = 1 << 20
#: Most chunks an episode file may have (a v1 episode has about 20).
MAX_CHUNKS = 100_000


def _string(buf: bytes, at: int, end: int) -> tuple[str, int]:
    """The length-prefixed UTF-8 string at ``buf[at:]`` (within ``end``), and where it ends."""
    if at + 4 > end:
        raise ValueError("a string runs past its record")
    (n,) = _U32.unpack_from(buf, at)
    stop = at + 4 + n
    if stop > end:
        raise ValueError("a string runs past its record")
    return buf[at + 4 : stop].decode(), stop


def _string_map(buf: bytes, at: int, end: int) -> dict[str, str]:
    if at + 4 > end:
        raise ValueError("a map runs past its record")
    (n,) = _U32.unpack_from(buf, at)
    at, stop = at + 4, at + 4 + n
    if stop > end:
        raise ValueError("a map runs past its record")
    out = {}
    while at < stop:
        key, at = _string(buf, at, stop)
        out[key], at = _string(buf, at, stop)
    return out


def _chunk_header_size(compression: str) -> int:
    """Bytes of a Chunk record before its compressed records (opcode and length included)."""
    return _CHUNK_HEAD.size + len(compression.encode()) + 8


def check_chunk_index(ci: ChunkIndex, data_end: int, previous_end: int = 0) -> None:
    """Check one chunk index record against the file it came from, whose data section ends
    (its DataEnd record starts) at ``data_end``; the previous chunk and its message indexes end
    at ``previous_end``. Raises ``ValueError`` naming the first field out of range.

    The chunk and its message index records must lie inside the data section, after the
    previous chunk, the message index offsets inside those records, the sizes within
    :data:`MAX_CHUNK_BYTES` and consistent with the chunk's length, the compression one of
    :data:`CHUNK_COMPRESSIONS`, and the time range ordered.
    """
    start, length, index_length = ci.chunk_start_offset, ci.chunk_length, ci.message_index_length
    where = f"chunk index of the chunk at {start}"
    if ci.compression not in CHUNK_COMPRESSIONS:
        raise ValueError(f"{where}: unsupported compression {ci.compression!r}")
    head = _chunk_header_size(ci.compression)
    if not max(len(_MAGIC), previous_end) <= start < data_end:
        raise ValueError(
            f"{where}: chunk start out of range (data section {max(len(_MAGIC), previous_end)}"
            f"..{data_end})"
        )
    if not head <= length <= data_end - start:
        raise ValueError(
            f"{where}: chunk length {length} out of range (data section ends at {data_end})"
        )
    if index_length > data_end - start - length:
        raise ValueError(f"{where}: message index length {index_length} runs past the data section")
    if ci.compressed_size != length - head:
        raise ValueError(
            f"{where}: compressed size {ci.compressed_size} does not fit its chunk length {length}"
        )
    if ci.uncompressed_size > MAX_CHUNK_BYTES:
        raise ValueError(
            f"{where}: {ci.uncompressed_size} uncompressed bytes (at most {MAX_CHUNK_BYTES})"
        )
    if ci.compression == "" and ci.uncompressed_size != ci.compressed_size:
        raise ValueError(f"{where}: an uncompressed chunk with two sizes")
    if ci.message_start_time > ci.message_end_time:
        raise ValueError(f"{where}: message start time after its end time")
    first, last = start + length, start + length + index_length - _MESSAGE_INDEX_HEAD.size
    for cid, offset in ci.message_index_offsets.items():
        if not first <= offset <= last:
            raise ValueError(
                f"{where}: message index of channel {cid} at {offset} lies outside its "
                f"message index records ({first}..{first + index_length})"
            )


def read_chunk_header(f: IO[bytes], ci: ChunkIndex) -> None:
    """Check that the Chunk record ``ci`` points at is the chunk it describes (opcode, record
    length, times, sizes, compression and, for zstd, the frame's content size).

    Raises ``ValueError`` for a disagreement. ``ci`` must have passed :func:`check_chunk_index`.
    """
    where = f"chunk at {ci.chunk_start_offset}"
    head = _chunk_header_size(ci.compression)
    f.seek(ci.chunk_start_offset)
    raw = f.read(head + 18)  # the header and the start of a zstd frame header
    if len(raw) < head:
        raise ValueError(f"{where} is truncated")
    op, length, t0, t1, size, _, n = _CHUNK_HEAD.unpack_from(raw, 0)
    if op != _OP_CHUNK or length != ci.chunk_length - 9:
        raise ValueError(f"the chunk index does not point at a chunk of its length ({where})")
    if (t0, t1, size) != (ci.message_start_time, ci.message_end_time, ci.uncompressed_size):
        raise ValueError(f"{where} disagrees with its chunk index (times or uncompressed size)")
    if raw[_CHUNK_HEAD.size : _CHUNK_HEAD.size + n] != ci.compression.encode():
        raise ValueError(f"{where} disagrees with its chunk index (compression)")
    (records,) = _U64.unpack_from(raw, head - 8)
    if records != ci.compressed_size:
        raise ValueError(
            f"{where} holds {records} compressed bytes, its index says {ci.compressed_size}"
        )
    if ci.compression == "zstd":
        _check_zstd_size(bytes(raw[head:]), size, where)


def _check_zstd_size(frame: bytes, size: int, where: str) -> None:
    """A zstd frame whose header gives a content size must give ``size``: a decompressor
    allocates what the frame header says."""
    try:
        import zstandard

        declared = zstandard.get_frame_parameters(frame).content_size
    except ImportError:  # pragma: no cover - mcap cannot read zstd chunks without it
        return
    except zstandard.ZstdError as exc:
        raise ValueError(f"{where}: not a zstd frame ({exc})") from None
    if declared not in (size, zstandard.CONTENTSIZE_UNKNOWN):
        raise ValueError(f"{where}: its zstd frame holds {declared} bytes, the chunk says {size}")


def read_summary(f: IO[bytes]) -> FileSummary:
    """The channels, chunk indexes and ``episode`` metadata of an open episode file.

    The summary section is read in one piece after the footer, its CRC checked, and only the
    records needed are parsed (schemas and statistics are skipped): many times faster than
    ``mcap.reader.SeekingReader.get_summary``, for readers that open many files. Every offset,
    length and count is checked against the file's length and the limits of this module
    (:func:`check_chunk_index`) before it is used. Raises ``ValueError`` (or ``struct.error``)
    for a damaged or foreign file.
    """
    size = os.fstat(f.fileno()).st_size
    start, data = _check_summary(f, size)
    data_end = start - _DATA_END.size
    channels: dict[str, int] = {}
    chunks: list[ChunkIndex] = []
    metadata_at: list[tuple[int, int]] = []
    at = 0
    previous_end = 0
    while at < len(data):
        if at + 9 > len(data):
            raise ValueError("a summary record runs past the footer")
        op = data[at]
        (length,) = _U64.unpack_from(data, at + 1)
        body, end = at + 9, at + 9 + length
        if end > len(data):
            raise ValueError("a summary record runs past the footer")
        if op == _OP_CHANNEL:
            if body + _CHANNEL_IDS.size > end:
                raise ValueError("a channel record is truncated")
            cid, schema_id = _CHANNEL_IDS.unpack_from(data, body)
            topic, _ = _string(data, body + _CHANNEL_IDS.size, end)
            if schema_id != 0:
                channels[topic] = cid
        elif op == _OP_CHUNK_INDEX:
            if body + _CHUNK_INDEX.size > end:
                raise ValueError("a chunk index record is truncated")
            t0, t1, offset, chunk_length, n = _CHUNK_INDEX.unpack_from(data, body)
            k = body + _CHUNK_INDEX.size
            if n % _INDEX_OFFSET.size or k + n + 8 > end:
                raise ValueError("bad message index offsets in a chunk index")
            offsets = dict(_INDEX_OFFSET.iter_unpack(data[k : k + n]))
            if len(offsets) != n // _INDEX_OFFSET.size:
                raise ValueError("a chunk index lists a channel twice")
            (index_length,) = _U64.unpack_from(data, k + n)
            compression, k = _string(data, k + n + 8, end)
            if k + _SIZES.size > end:
                raise ValueError("a chunk index record is truncated")
            compressed, uncompressed = _SIZES.unpack_from(data, k)
            ci = ChunkIndex(
                message_start_time=t0,
                message_end_time=t1,
                chunk_start_offset=offset,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=index_length,
                compression=compression,
                compressed_size=compressed,
                uncompressed_size=uncompressed,
            )
            check_chunk_index(ci, data_end, previous_end)
            previous_end = offset + chunk_length + index_length
            chunks.append(ci)
            if len(chunks) > MAX_CHUNKS:
                raise ValueError(f"more than {MAX_CHUNKS} chunks")
        elif op == _OP_METADATA_INDEX:
            if body + _SIZES.size > end:
                raise ValueError("a metadata index record is truncated")
            offset, record_length = _SIZES.unpack_from(data, body)
            name, _ = _string(data, body + _SIZES.size, end)
            if name == METADATA_NAME:
                metadata_at.append((offset, record_length))
        at = end
    records = []
    for offset, record_length in metadata_at:
        if not len(_MAGIC) <= offset <= data_end or record_length > data_end - offset:
            raise ValueError("a metadata index points outside the data section")
        if not 9 <= record_length <= MAX_METADATA_BYTES:
            raise ValueError(f"a metadata index has a bad record length ({record_length})")
        f.seek(offset)
        record = f.read(record_length)
        if len(record) != record_length:
            raise ValueError("a metadata index has a bad record length")
        if record[0] != _OP_METADATA or _U64.unpack_from(record, 1)[0] != record_length - 9:
            raise ValueError("a metadata index does not point at a metadata record")
        name, k = _string(record, 9, record_length)
        if name == METADATA_NAME:
            records.append(_string_map(record, k, record_length))
    return FileSummary(channels, tuple(chunks), _checked_metadata(records), size, data_end)


class _BoundedFile:
    """A read-only view of an open file that never seeks outside it nor reads past its end.

    The MCAP reader follows lengths and offsets it finds in the file; through this view a
    forged one gives a short read (which it reports as a truncated record) or a ``ValueError``
    instead of an allocation of that many bytes or an ``OSError`` from the kernel.
    """

    def __init__(self, f: IO[bytes], size: int) -> None:
        self._f = f
        self._size = size

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        base = {os.SEEK_SET: 0, os.SEEK_CUR: self._f.tell(), os.SEEK_END: self._size}[whence]
        target = base + offset
        if not 0 <= target <= self._size:
            raise ValueError(f"offset {target} is outside the file ({self._size} bytes)")
        return self._f.seek(target)

    def tell(self) -> int:
        return self._f.tell()

    def read(self, n: int | None = -1) -> bytes:
        left = max(0, self._size - self._f.tell())
        return self._f.read(left if n is None or n < 0 else min(n, left))

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True


_OP_HEADER, _OP_SCHEMA, _OP_SUMMARY_OFFSET = 0x01, 0x03, 0x0E
_STATISTICS = struct.Struct("<QHIIIIQQ")  # messages, schemas, channels, attachments, ...
_SUMMARY_OFFSET = struct.Struct("<BQQ")  # group opcode, group start, group length


def _records(buf: bytes, start: int, stop: int, what: str) -> list[tuple[int, int, int]]:
    """``(opcode, offset, body length)`` of the records that fill ``buf[start:stop]``."""
    out = []
    at = start
    while at < stop:
        if at + 9 > stop:
            raise ValueError(f"a record header at {at} runs past the {what}")
        op, length = _RECORD_HEAD.unpack_from(buf, at)
        if length > stop - at - 9:
            raise ValueError(f"a record at {at} runs past the {what} ({length} bytes)")
        out.append((op, at, length))
        at += 9 + length
    return out


def _decompressed(data: bytes, compression: str, size: int, crc: int, where: str) -> bytes:
    """The records of a chunk, decompressed to exactly ``size`` bytes and CRC-checked."""
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f"{where}: {size} uncompressed bytes (at most {MAX_CHUNK_BYTES})")
    if compression == "zstd":
        import zstandard

        _check_zstd_size(data[:18], size, where)
        with zstandard.ZstdDecompressor().stream_reader(data) as reader:
            records = reader.read(size + 1)
    elif compression == "lz4":
        import lz4.frame

        records = lz4.frame.decompress(data)
    elif compression == "":
        records = bytes(data)
    else:
        raise ValueError(f"{where}: unsupported compression {compression!r}")
    if len(records) != size:
        raise ValueError(f"{where} does not decompress to its {size} bytes")
    if crc and zlib.crc32(records) != crc:
        raise ValueError(f"{where}: chunk CRC mismatch")
    return records


def check_index(path: str | os.PathLike[str]) -> None:
    """Check every index of an episode file against what it indexes (``datagen verify``).

    The data section is walked record by record; each chunk is decompressed and its messages
    listed. The summary's chunk index must list exactly these chunks (offsets, lengths,
    times, sizes, compression, message index offsets and lengths), each chunk's message index
    records must list exactly its messages, the statistics must count what is there and the
    summary offsets must point at their groups. Raises :class:`CorruptEpisodeError` for the
    first inconsistency.
    """
    try:
        with open(path, "rb") as f:
            summary = read_summary(f)
            f.seek(0)
            buf = f.read(summary.size)
        if len(buf) != summary.size:
            raise ValueError("the file changed while it was read")
        _check_index(buf, summary)
    except PARSE_ERRORS as exc:
        raise CorruptEpisodeError(path, str(exc) or type(exc).__name__) from exc


def _check_index(buf: bytes, summary: FileSummary) -> None:
    data_end = summary.data_end
    records = _records(buf, len(_MAGIC), data_end + _DATA_END.size, "data section")
    if not records or records[0][0] != _OP_HEADER:
        raise ValueError("the data section does not start with a Header record")
    if records[-1][:2] != (_OP_DATA_END, data_end) or records[-1][2] != 4:
        raise ValueError("the data section does not end with its DataEnd record")
    chunks: list[ChunkIndex] = []
    counts: dict[int, int] = {}
    times: list[int] = []
    metadata = 0
    k = 0
    while k < len(records):
        op, at, length = records[k]
        k += 1
        if op == _OP_METADATA:
            metadata += 1
            continue
        if op == _OP_MESSAGE_INDEX:
            raise ValueError(f"a message index at {at} follows no chunk")
        if op != _OP_CHUNK:
            continue
        where = f"chunk at {at}"
        if length < _CHUNK_HEAD.size - 9:
            raise ValueError(f"{where} is truncated")
        _, _, t0, t1, size, crc, n = _CHUNK_HEAD.unpack_from(buf, at)
        compression, head = _string(buf, at + _CHUNK_HEAD.size - 4, at + 9 + length)
        if head + 8 > at + 9 + length:
            raise ValueError(f"{where} is truncated")
        (compressed,) = _U64.unpack_from(buf, head)
        if compressed != at + 9 + length - head - 8:
            raise ValueError(f"{where}: its records length disagrees with its record length")
        records_bytes = _decompressed(
            buf[head + 8 : at + 9 + length], compression, size, crc, where
        )
        messages: dict[int, set[tuple[int, int]]] = {}
        for inner_op, inner_at, inner_length in _records(records_bytes, 0, size, where):
            if inner_op != _OP_MESSAGE:
                continue
            if inner_length < _MESSAGE_HEAD.size - 9:
                raise ValueError(f"{where}: a message record at {inner_at} is truncated")
            _, _, cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(records_bytes, inner_at)
            messages.setdefault(cid, set()).add((log_time, inner_at))
            counts[cid] = counts.get(cid, 0) + 1
            times.append(log_time)
        stamps = [t for entries in messages.values() for t, _ in entries]
        if not stamps or (min(stamps), max(stamps)) != (t0, t1):
            raise ValueError(f"{where}: its time range is not that of its messages")
        offsets: dict[int, int] = {}
        index_start = at + 9 + length
        index_end = index_start
        while k < len(records) and records[k][0] == _OP_MESSAGE_INDEX:
            _, index_at, index_length = records[k]
            k += 1
            if index_length < 6:
                raise ValueError(f"a message index at {index_at} is truncated")
            cid, n = struct.unpack_from("<HI", buf, index_at + 9)
            if n != index_length - 6 or n % 16:
                raise ValueError(f"the message index at {index_at} has a bad length")
            entries = struct.unpack_from(f"<{n // 8}Q", buf, index_at + 15)
            listed = set(zip(entries[::2], entries[1::2], strict=True))
            if cid in offsets or listed != messages.get(cid, set()):
                raise ValueError(
                    f"the message index at {index_at} does not list the messages of channel "
                    f"{cid} in the {where}"
                )
            offsets[cid] = index_at
            index_end = index_at + 9 + index_length
        if set(offsets) != set(messages):
            raise ValueError(f"{where}: not every channel of its messages has a message index")
        chunks.append(
            ChunkIndex(
                message_start_time=t0,
                message_end_time=t1,
                chunk_start_offset=at,
                chunk_length=9 + length,
                message_index_offsets=offsets,
                message_index_length=index_end - index_start,
                compression=compression,
                compressed_size=compressed,
                uncompressed_size=size,
            )
        )
    if len(chunks) != len(summary.chunks):
        raise ValueError(
            f"the chunk index lists {len(summary.chunks)} chunks, the file holds {len(chunks)}"
        )
    for listed, found in zip(summary.chunks, chunks, strict=True):
        if listed != found:
            raise ValueError(
                f"the chunk index disagrees with the chunk at {found.chunk_start_offset}"
            )
    _check_summary_records(buf, data_end + _DATA_END.size, summary, counts, times, metadata)


def _check_summary_records(
    buf: bytes,
    start: int,
    summary: FileSummary,
    counts: dict[int, int],
    times: list[int],
    metadata: int,
) -> None:
    """The statistics count what the data section holds; the summary offsets point at their
    groups; every message's channel is declared."""
    footer_at = len(buf) - _FOOTER.size - len(_MAGIC)
    records = _records(buf, start, footer_at, "summary section")
    groups: dict[int, list[tuple[int, int]]] = {}
    offsets: list[tuple[int, int, int]] = []
    stats: tuple[int, ...] | None = None
    channels: set[int] = set()
    channel_schemas: set[int] = set()
    schema_ids: set[int] = set()
    schemas = 0
    for op, at, length in records:
        if op == _OP_SUMMARY_OFFSET:
            if length < _SUMMARY_OFFSET.size:
                raise ValueError(f"a summary offset at {at} is truncated")
            offsets.append(_SUMMARY_OFFSET.unpack_from(buf, at + 9))
            continue
        groups.setdefault(op, []).append((at, at + 9 + length))
        if op == _OP_STATISTICS:
            if length < _STATISTICS.size + 4 or stats is not None:
                raise ValueError("the statistics record is truncated or repeated")
            stats = _STATISTICS.unpack_from(buf, at + 9)
        elif op == _OP_CHANNEL:
            end = at + 9 + length
            if length < 4:
                raise ValueError(f"the channel record at {at} is truncated")
            cid, schema_id = _CHANNEL_IDS.unpack_from(buf, at + 9)
            _, k = _string(buf, at + 13, end)  # topic
            _, k = _string(buf, k, end)  # message encoding
            _string_map(buf, k, end)
            if k + 4 + _U32.unpack_from(buf, k)[0] != end:
                raise ValueError(f"the channel record at {at} has bytes after its fields")
            channels.add(cid)
            channel_schemas.add(schema_id)
        elif op == _OP_SCHEMA:
            end = at + 9 + length
            if length < 2:
                raise ValueError(f"the schema record at {at} is truncated")
            schema_ids.add(struct.unpack_from("<H", buf, at + 9)[0])
            _, k = _string(buf, at + 11, end)  # name
            _, k = _string(buf, k, end)  # encoding
            if k + 4 > end or k + 4 + _U32.unpack_from(buf, k)[0] != end:
                raise ValueError(f"the schema record at {at} has a bad data length")
            schemas += 1
    if channel_schemas - schema_ids - {0}:
        raise ValueError(f"channels name undeclared schemas {sorted(channel_schemas - schema_ids)}")
    first_offset = next((at for op, at, _ in records if op == _OP_SUMMARY_OFFSET), 0)
    if _U64.unpack_from(buf, footer_at + 17)[0] != first_offset:
        raise ValueError("the footer's summary offset start does not point at the summary offsets")
    if set(counts) - channels:
        raise ValueError(f"messages on undeclared channels {sorted(set(counts) - channels)}")
    if stats is None:
        raise ValueError("the summary has no statistics record")
    n_messages, n_schemas, n_channels, _, n_metadata, n_chunks, t0, t1 = stats
    expected = (
        sum(counts.values()),
        schemas,
        len(channels),
        metadata,
        len(summary.chunks),
        min(times, default=0),
        max(times, default=0),
    )
    if (n_messages, n_schemas, n_channels, n_metadata, n_chunks, t0, t1) != expected:
        raise ValueError("the statistics record does not count what the file holds")
    for op, group_start, group_length in offsets:
        spans = groups.get(op)
        if spans is None:  # an empty group (the writer lists the attachment index's)
            ok = group_length == 0 and start <= group_start <= footer_at
        else:
            ok = (group_start, group_length) == (spans[0][0], spans[-1][1] - spans[0][0])
        if not ok:
            raise ValueError(f"the summary offset of opcode {op:#04x} does not point at its group")


class _Messages:
    """Decoded messages of one episode file, grouped by topic."""

    def __init__(self) -> None:
        self.by_topic: dict[str, list[tuple[int, ProtoMessage]]] = {}

    def add(self, topic: str, log_time: int, message: ProtoMessage) -> None:
        self.by_topic.setdefault(topic, []).append((log_time, message))

    def once(self, topic: str) -> ProtoMessage:
        items = self.all(topic)
        if len(items) != 1:
            raise ValueError(f"expected one message on {topic}, found {len(items)}")
        return items[0][1]

    def all(self, topic: str) -> list[tuple[int, ProtoMessage]]:
        items = self.by_topic.get(topic)
        if not items:
            raise ValueError(f"missing topic {topic}")
        return items


_STATIC_TYPES: dict[str, type[ProtoMessage]] = {
    TOPIC_TASK: pb.Task,
    TOPIC_MAP: pb.Layout,
    TOPIC_SCENE: SceneUpdate,
    TOPIC_TF_STATIC: FrameTransforms,
    TOPIC_TRAJECTORY: PosesInFrame,
    TOPIC_STATE: pb.EgoState,
    TOPIC_TF: FrameTransform,
    TOPIC_CERTIFICATE: pb.Certificate,
}
_CAMERA_TOPIC = re.compile(r"^/cameras/([A-Za-z][A-Za-z0-9_]*)/(image|calibration)$")


def _topic_type(topic: str) -> type[ProtoMessage]:
    if topic in _STATIC_TYPES:
        return _STATIC_TYPES[topic]
    m = _CAMERA_TOPIC.match(topic)
    if m is None:
        raise ValueError(f"unexpected topic {topic}")
    return CompressedImage if m.group(2) == "image" else CameraCalibration


def _decode(items: Iterator[tuple[Any, Any, McapMessage]], into: _Messages) -> None:
    for schema, channel, message in items:
        cls = _topic_type(channel.topic)
        if schema is None or schema.name != cls.DESCRIPTOR.full_name:
            found = None if schema is None else schema.name
            raise ValueError(
                f"topic {channel.topic} has schema {found}, expected {cls.DESCRIPTOR.full_name}"
            )
        into.add(channel.topic, message.log_time, cls.FromString(message.data))


def _point_list(points: Iterable[pb.Point2]) -> tuple[tuple[float, float], ...]:
    return tuple((p.x, p.y) for p in points)


def _region_from(msg: pb.Region) -> Region:
    if msg.shape not in (Shape.CIRCLE, Shape.RECT, Shape.POLYGON):
        raise ValueError(f"region {msg.name!r} has unknown shape {msg.shape}")
    shape = Shape(msg.shape)
    c = msg.color
    return Region(
        name=msg.name,
        shape=shape,
        center=(msg.center.x, msg.center.y),
        radius=msg.radius,
        size=(msg.size.x, msg.size.y),
        vertices=_point_list(msg.polygon) if shape is Shape.POLYGON else (),
        color=(c.r, c.g, c.b, c.a),
    )


def _build(msgs: _Messages, meta: dict[str, str], stream: bool) -> Episode:
    task: pb.Task = msgs.once(TOPIC_TASK)  # type: ignore[assignment]
    layout: pb.Layout = msgs.once(TOPIC_MAP)  # type: ignore[assignment]
    msgs.once(TOPIC_SCENE)
    msgs.once(TOPIC_TRAJECTORY)
    tf_static: FrameTransforms = msgs.once(TOPIC_TF_STATIC)  # type: ignore[assignment]
    cert_msg: pb.Certificate = msgs.once(TOPIC_CERTIFICATE)  # type: ignore[assignment]
    horizon, dt = int(meta["horizon"]), float(meta["dt"])
    if (task.horizon, task.dt, task.formula) != (horizon, dt, meta["formula"]):
        raise ValueError("/task disagrees with the metadata record")

    cameras: list[Camera] = []
    images: dict[str, EncodedImage] = {}
    frames: list[StreamFrame] = []
    for tf in tf_static.transforms:
        name = tf.child_frame_id
        if tf.parent_frame_id != WORLD_FRAME:
            raise ValueError(f"/tf_static: camera {name} is not a child of {WORLD_FRAME}")
        calib: CameraCalibration = msgs.once(camera_calibration_topic(name))  # type: ignore[assignment]
        q = (tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w)
        pose = np.eye(4)
        pose[:3, :3] = _rotation_from_quaternion(_normalised_quaternion(q))
        pose[:3, 3] = (tf.translation.x, tf.translation.y, tf.translation.z)
        cameras.append(
            Camera(
                name=name,
                width=calib.width,
                height=calib.height,
                K=np.array(calib.K, dtype=np.float64).reshape(3, 3),
                world_from_camera=pose,
                rotation_xyzw=q,
            )
        )
        for log_time, img in msgs.all(camera_image_topic(name)):
            if log_time == 0:
                if name in images:
                    raise ValueError(f"camera {name} has more than one image at t=0")
                images[name] = EncodedImage(data=img.data, format=img.format)  # type: ignore[attr-defined]
            elif stream:
                t = round(log_time / (dt * _NS))
                if log_time_ns(t, dt) != log_time:
                    raise ValueError(
                        f"image of {name} at log time {log_time} is not on a time step"
                    )
                frames.append(StreamFrame(t=t, camera=name, data=img.data, format=img.format))  # type: ignore[attr-defined]
    known = {c.name for c in cameras}
    for topic in msgs.by_topic:
        m = _CAMERA_TOPIC.match(topic)
        if m and m.group(1) not in known:
            raise ValueError(f"topic {topic} belongs to no camera of /tf_static")
    order = {c.name: i for i, c in enumerate(cameras)}
    frames.sort(key=lambda f: (f.t, order[f.camera]))

    states = msgs.all(TOPIC_STATE)
    if len(states) != horizon + 1 or any(s.t != t for t, (_, s) in enumerate(states)):  # type: ignore[attr-defined]
        raise ValueError(f"/expert/state must hold t = 0..{horizon} once each, in order")
    rows = np.array([[s.x, s.y, s.yaw, s.v, s.w] for _, s in states], dtype=np.float64)  # type: ignore[attr-defined]
    if len(msgs.all(TOPIC_TF)) != horizon + 1:
        raise ValueError(f"/tf must hold {horizon + 1} transforms")

    sp = task.start_pose
    arena = layout.arena
    return Episode(
        episode_id=meta["episode_id"],
        split=meta["split"],
        subset=meta["subset"],
        layout_family=meta["layout_family"],
        layout_id=meta["layout_id"],
        template_id=meta["template_id"],
        formula=meta["formula"],
        seed=int(meta["seed"]),
        generator_version=meta["generator_version"],
        config_hash=meta["config_hash"],
        horizon=horizon,
        dt=dt,
        start_pose=(sp.x, sp.y, sp.yaw),
        d_max=task.d_max,
        dpsi_max=task.dpsi_max,
        robot_radius=task.robot_radius,
        arena=Arena(x_min=arena.x_min, x_max=arena.x_max, y_min=arena.y_min, y_max=arena.y_max),
        obstacles=[Obstacle(o.kind, _point_list(o.polygon), o.height) for o in layout.obstacles],
        regions=[_region_from(r) for r in layout.regions],
        cameras=cameras,
        images=images,
        stream=frames,
        frame_stride=int(meta["frame_stride"]),
        trajectory=rows[:, :3],
        v=rows[:, 3],
        w=rows[:, 4],
        certificate=Certificate(
            **{f.name: getattr(cert_msg, f.name) for f in dataclasses.fields(Certificate)}
        ),
    )


def read_episode(path: str | os.PathLike[str], *, stream: bool = True) -> Episode:
    """Read an episode file written by :func:`write_episode`.

    Every byte of the file is CRC-checked before decoding (the data section's CRC also
    covers the metadata record, which nothing else does), and every chunk index is checked
    against the file and against its chunk's header. With ``stream=False`` the stream frames
    are left out (``episode.stream == []``) and their chunks are not decompressed.
    Raises :class:`CorruptEpisodeError` for a damaged, incomplete or foreign file.
    """
    try:
        with open(path, "rb") as f:
            summary = read_summary(f)
            _check_data_section(f, summary.data_end + _DATA_END.size)
            for ci in summary.chunks:
                read_chunk_header(f, ci)
            f.seek(0)
            reader = SeekingReader(_BoundedFile(f, summary.size), validate_crcs=True)  # type: ignore[arg-type]
            meta = summary.metadata
            mcap_summary = reader.get_summary()
            if mcap_summary is None:
                raise ValueError("the file has no summary section")
            topics = {c.topic for c in mcap_summary.channels.values()}
            if meta["format_version"] != "2":
                for topic in VIEWER_TOPICS:
                    if topic not in topics:
                        raise ValueError(f"missing topic {topic}")
            topics -= set(VIEWER_TOPICS)  # drawn by viewers, derived from the rest
            msgs = _Messages()
            if stream:
                # Every message in file order (no message index followed); viewer clouds skipped.
                _decode(
                    (m for m in reader.iter_messages() if m[1].topic not in VIEWER_TOPICS), msgs
                )
            else:
                images = {t for t in topics if t.endswith("/image")}
                _decode(reader.iter_messages(topics=sorted(topics - images)), msgs)
                if images:
                    static = reader.iter_messages(topics=sorted(images), ending_before=1)
                    _decode(static, msgs)
            return _build(msgs, meta, stream)
    except PARSE_ERRORS as exc:
        raise CorruptEpisodeError(path, str(exc) or type(exc).__name__) from exc
