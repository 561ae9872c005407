"""The episode's data model: :class:`Episode` and its parts, and the format's constants.

Topic names, frame ids, metadata keys, splits and subsets of the episode file format
(``docs/format.md``), the :class:`CorruptEpisodeError` every reader raises, and the
validated, immutable-where-possible records an episode is made of. Writing and reading live
in :mod:`schemas.episode_writer` and :mod:`schemas.episode_reader`; :mod:`schemas.episode`
gathers the public names of all of them.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from schemas import stl
from schemas.certify import Certificate, certify
from schemas.errors import WarehouseSTLError
from schemas.geometry import Arena, Obstacle, Region
from schemas.splits import SPLIT_NAMES

FloatArray = NDArray[np.float64]

#: Version of the episode file format written here (4: geometry-only episodes, which have no
#: images, and held-out windows inside the training range; 3: point clouds that Rerun and
#: Foxglove draw natively; 2: the ``ood0`` split, and ``test``/``val`` on the training layouts).
FORMAT_VERSION = 4
#: Format versions read here: version 2 and 3 files read exactly as before (a version-2 file
#: has no clouds; every version-2 and version-3 file has images).
READ_FORMAT_VERSIONS: tuple[int, ...] = (2, 3, 4)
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
#: Largest encoded image (the ``data`` of one ``CompressedImage``: a t = 0 view or a stream
#: frame) the writer writes and the readers accept; real ones are tens of KiB.
MAX_IMAGE_BYTES = 8 << 20
#: Largest serialised ``CompressedImage`` message: its image and 64 KiB for its other fields.
MAX_IMAGE_MESSAGE_BYTES = MAX_IMAGE_BYTES + (64 << 10)
#: Most uncompressed bytes the chunks holding an episode's images may declare in all (checked
#: from the chunk index before any chunk is read); the writer keeps the images themselves
#: :data:`FILE_IMAGE_HEADROOM` below it, for the t = 0 messages that share their chunk.
MAX_FILE_IMAGE_BYTES = 128 << 20
#: Largest side, in pixels, of a camera image a calibration may declare (real ones: 480x720).
MAX_IMAGE_SIDE = 16384
#: What the writer leaves of :data:`MAX_FILE_IMAGE_BYTES` to record headers and the other
#: t = 0 messages of the chunk that holds the t = 0 images.
FILE_IMAGE_HEADROOM = 4 * CHUNK_SIZE
_NS = 1_000_000_000
_CAMERA_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_IMAGE_MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}
_ROTATION_TOLERANCE = 1e-6


class CorruptEpisodeError(WarehouseSTLError):
    """An episode file is truncated, damaged, incomplete or of another format version.

    Made from the file's path and the reason, its message is ``"<path>: <reason>"``. Made
    from one message, as ``torch.utils.data.DataLoader`` re-raises a worker's error in the
    main process (the worker's traceback, whose last line is the error), it keeps that
    message and takes ``path`` and ``reason`` from its last line, so a worker's error is still
    a ``CorruptEpisodeError`` where it is caught.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str | None = None) -> None:
        if reason is None:  # one message, e.g. a DataLoader worker's traceback
            message = os.fspath(path)
            self.path, self.reason = _path_and_reason(message)
            super().__init__(message)
            return
        self.path = os.fspath(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self) -> tuple[type[CorruptEpisodeError], tuple[str, str]]:
        return (type(self), (self.path, self.reason))


def _path_and_reason(message: str) -> tuple[str, str]:
    """``(path, reason)`` of the last line of ``message`` that reads ``[Class: ]path: reason``
    (``("", message)`` when no line does)."""
    prefix = f"{CorruptEpisodeError.__module__}.{CorruptEpisodeError.__name__}: "
    for line in reversed(message.strip().splitlines()):
        line = line.strip()
        if line.startswith(prefix):
            line = line[len(prefix) :]
        elif line.startswith(f"{CorruptEpisodeError.__name__}: "):
            line = line[len(CorruptEpisodeError.__name__) + 2 :]
        else:
            continue
        path, sep, reason = line.partition(": ")
        if sep:
            return path, reason
    return "", message.strip()


def camera_image_topic(camera: str) -> str:
    """The image topic of camera ``camera``."""
    return f"/cameras/{camera}/image"


def camera_calibration_topic(camera: str) -> str:
    """The calibration topic of camera ``camera``."""
    return f"/cameras/{camera}/calibration"


def log_time_ns(t: int, dt: float) -> int:
    """The MCAP log time (nanoseconds from 0) of time step ``t``."""
    return int(round(t * dt * _NS))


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


def rotation_from_quaternion(q: Iterable[float]) -> FloatArray:
    """The rotation matrix of a quaternion ``(x, y, z, w)`` as readers of a file take it.

    Args:
        q: A finite, non-zero quaternion; normalised first (a unit one is left as it is).

    Returns:
        The 3x3 rotation matrix (float64), bit for bit the one a :class:`Camera` holds.

    Raises:
        ValueError: The quaternion is zero or not finite.
    """
    return _rotation_from_quaternion(_normalised_quaternion(q))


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
    if len(data) > MAX_IMAGE_BYTES:
        raise ValueError(f"{what}: {len(data)} bytes (an image holds at most {MAX_IMAGE_BYTES})")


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
    images: dict[str, EncodedImage]  # static scene at t = 0 per camera name (the model input);
    # empty in a geometry-only episode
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

    @property
    def geometry_only(self) -> bool:
        """Whether the episode has no images (a ``datagen build --no-render`` episode)."""
        return not self.images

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
        if self.images and sorted(self.images) != sorted(cams):
            raise ValueError(
                f"images must hold one image per camera {cams} (or none: geometry-only), got "
                f"{list(self.images)}"
            )
        if not all(isinstance(i, EncodedImage) for i in self.images.values()):
            raise ValueError("images must be EncodedImage instances")
        self.images = {name: self.images[name] for name in cams if self.images}
        self.stream = list(self.stream)
        if self.stream and not self.images:
            raise ValueError("a geometry-only episode (no images at t = 0) has no stream")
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
        image_bytes = sum(len(i.data) for i in self.images.values())
        image_bytes += sum(len(f.data) for f in self.stream)
        if image_bytes > MAX_FILE_IMAGE_BYTES - FILE_IMAGE_HEADROOM:
            raise ValueError(
                f"images of {image_bytes} bytes in all (an episode holds at most "
                f"{MAX_FILE_IMAGE_BYTES - FILE_IMAGE_HEADROOM})"
            )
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
