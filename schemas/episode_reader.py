"""Reading episode files: :func:`read_episode`, :func:`read_metadata`, :func:`check_index`.

Every byte of a file is covered by a CRC that a reader checks, and every index it follows
is checked against the file first (:mod:`schemas.mcap_index`); a damaged, incomplete or
foreign file gives a :class:`~schemas.episode_model.CorruptEpisodeError` naming it.
"""

from __future__ import annotations

import dataclasses
import os
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import DecodeError
from google.protobuf.message import Message as ProtoMessage
from mcap.exceptions import McapError
from mcap.records import ChunkIndex
from zstandard import ZstdError

from schemas import episode_model as model
from schemas import mcap_index
from schemas.certify import Certificate
from schemas.episode_messages import _point_list, region_from_message
from schemas.episode_model import (
    _NS,
    MAX_FILE_IMAGE_BYTES,
    MAX_IMAGE_BYTES,
    MAX_IMAGE_MESSAGE_BYTES,
    MAX_IMAGE_SIDE,
    METADATA_KEYS,
    METADATA_NAME,
    READ_FORMAT_VERSIONS,
    VIEWER_TOPICS,
    WORLD_FRAME,
    Camera,
    CorruptEpisodeError,
    EncodedImage,
    Episode,
    StreamFrame,
    camera_calibration_topic,
    camera_image_topic,
    log_time_ns,
    rotation_from_quaternion,
)
from schemas.geometry import Arena, Obstacle
from schemas.proto import warehouse_stl_pb2 as pb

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


def check_metadata_values(meta: dict[str, str], task: pb.Task, layout: pb.Layout) -> None:
    """Check the values of the ``episode`` metadata record against the ``/task`` and ``/map``
    messages: horizon, time step, formula, subset and template of the task, id and family of
    the layout (what every reader of this module checks).

    The record has no CRC of its own (the summary's covers only its place), so every value a
    reader passes on is checked against a CRC-checked message. Raises ``ValueError`` for a
    disagreement (or a value that does not parse).
    """
    if (task.horizon, task.dt, task.formula, task.subset, task.template_id) != (
        int(meta["horizon"]),
        float(meta["dt"]),
        meta["formula"],
        meta["subset"],
        meta["template_id"],
    ):
        raise ValueError("/task disagrees with the metadata record")
    if (layout.layout_id, layout.family) != (meta["layout_id"], meta["layout_family"]):
        raise ValueError("/map disagrees with the metadata record")


def camera_pose(tf: FrameTransform) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """The ``world_from_camera`` matrix (4x4 float64) and the rotation quaternion ``(x, y, z,
    w)`` of a camera's ``/tf_static`` transform, which must have the world frame as parent.
    Raises ``ValueError`` for another parent or a zero or non-finite quaternion."""
    if tf.parent_frame_id != WORLD_FRAME:
        raise ValueError(f"/tf_static: camera {tf.child_frame_id} is not a child of {WORLD_FRAME}")
    r, t = tf.rotation, tf.translation
    q = (r.x, r.y, r.z, r.w)
    pose = np.eye(4)
    pose[:3, :3] = rotation_from_quaternion(q)
    pose[:3, 3] = (t.x, t.y, t.z)
    return pose, q


def camera_intrinsics(name: str, calib: CameraCalibration) -> tuple[np.ndarray, tuple[int, int]]:
    """The intrinsics ``K`` (3x3 float64) and image ``(height, width)`` of camera ``name``'s
    calibration message; each side must be within 1..:data:`MAX_IMAGE_SIDE`.
    Raises ``ValueError`` for a ``K`` of other than 9 values or a side out of range."""
    if len(calib.K) != 9:
        raise ValueError(f"camera {name} has no calibration")
    if not (0 < calib.height <= MAX_IMAGE_SIDE and 0 < calib.width <= MAX_IMAGE_SIDE):
        raise ValueError(
            f"camera {name} has images of {calib.width}x{calib.height} (each side "
            f"1..{MAX_IMAGE_SIDE})"
        )
    return np.array(calib.K, dtype=np.float64).reshape(3, 3), (int(calib.height), int(calib.width))


def time_step(log_time: int, dt: float, camera: str) -> int:
    """The time step of an image of ``camera`` at ``log_time`` (nanoseconds), which must be
    exactly a step's log time; raises ``ValueError`` for one between steps."""
    t = round(log_time / (dt * _NS))
    if log_time_ns(t, dt) != log_time:
        raise ValueError(f"image of {camera} at log time {log_time} is not on a time step")
    return t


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

    Every byte of a file :func:`~schemas.episode_writer.write_episode` writes is covered by
    one of the two CRCs, so another content gives another identity (up to CRC collisions);
    nothing is hashed. Raises :class:`CorruptEpisodeError` for a file without both CRCs
    (truncated, foreign, or written without CRCs).
    """
    try:
        with open(path, "rb") as f:
            size, data_crc, summary_crc = mcap_index.section_crcs(f)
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


def check_image_budget(index: mcap_index.SummaryIndex) -> None:
    """Check, from the chunk index alone, that the chunks holding images declare no more than
    the images' limits allow: at most :data:`~schemas.episode_model.MAX_IMAGE_MESSAGE_BYTES`
    for each message they hold and :data:`~schemas.episode_model.MAX_FILE_IMAGE_BYTES` in all.
    Raises ``ValueError`` for a chunk or a file over its budget, before any chunk is read."""
    images = {cid for cid, (topic, _) in index.channel_schemas.items() if _is_image(topic)}
    mcap_index.check_chunk_budget(
        index.chunks,
        images,
        per_message=MAX_IMAGE_MESSAGE_BYTES,
        per_file=MAX_FILE_IMAGE_BYTES,
        what="image",
    )


def _is_image(topic: str) -> bool:
    m = _CAMERA_TOPIC.match(topic)
    return m is not None and m.group(2) == "image"


def read_summary(f: IO[bytes]) -> FileSummary:
    """The channels, chunk indexes and ``episode`` metadata of an open episode file.

    The summary section is read in one piece after the footer, its CRC checked, and only the
    records needed are parsed (of schemas only their names): many times faster than
    ``mcap.reader.SeekingReader.get_summary``, for readers that open many files. Every offset,
    length and count is checked against the file's length and the limits of
    :mod:`schemas.mcap_index` (:func:`~schemas.mcap_index.check_chunk_index`) before it is
    used. Raises ``ValueError`` (or ``struct.error``) for a damaged or foreign file.
    """
    index = mcap_index.read_summary_index(f, METADATA_NAME)
    metadata = _checked_metadata(list(index.metadata))
    check_image_budget(index)
    return FileSummary(index.channels, index.chunks, metadata, index.size, index.data_end)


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
        mcap_index.check_indexes(buf, summary.chunks, summary.data_end)
    except PARSE_ERRORS as exc:
        raise CorruptEpisodeError(path, str(exc) or type(exc).__name__) from exc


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
    model.TOPIC_TASK: pb.Task,
    model.TOPIC_MAP: pb.Layout,
    model.TOPIC_SCENE: SceneUpdate,
    model.TOPIC_TF_STATIC: FrameTransforms,
    model.TOPIC_TRAJECTORY: PosesInFrame,
    model.TOPIC_STATE: pb.EgoState,
    model.TOPIC_TF: FrameTransform,
    model.TOPIC_CERTIFICATE: pb.Certificate,
}
_CAMERA_TOPIC = re.compile(r"^/cameras/([A-Za-z][A-Za-z0-9_]*)/(image|calibration)$")


def _topic_type(topic: str) -> type[ProtoMessage]:
    if topic in _STATIC_TYPES:
        return _STATIC_TYPES[topic]
    m = _CAMERA_TOPIC.match(topic)
    if m is None:
        raise ValueError(f"unexpected topic {topic}")
    return CompressedImage if m.group(2) == "image" else CameraCalibration


def _decode(
    items: list[tuple[int, int, memoryview]],
    channels: dict[int, tuple[str, str | None]],
    into: _Messages,
) -> None:
    for cid, log_time, data in items:
        topic, schema = channels[cid]
        cls = _topic_type(topic)
        if schema != cls.DESCRIPTOR.full_name:
            raise ValueError(
                f"topic {topic} has schema {schema}, expected {cls.DESCRIPTOR.full_name}"
            )
        if cls is CompressedImage:
            mcap_index.check_message_size(data, MAX_IMAGE_MESSAGE_BYTES, topic, log_time)
        message = cls.FromString(data)
        if cls is CompressedImage and len(message.data) > MAX_IMAGE_BYTES:  # type: ignore[attr-defined]
            raise ValueError(
                f"the image on {topic} at log time {log_time} has {len(message.data)} bytes "  # type: ignore[attr-defined]
                f"(at most {MAX_IMAGE_BYTES})"
            )
        into.add(topic, log_time, message)


def _build(msgs: _Messages, meta: dict[str, str], stream: bool) -> Episode:
    task: pb.Task = msgs.once(model.TOPIC_TASK)  # type: ignore[assignment]
    layout: pb.Layout = msgs.once(model.TOPIC_MAP)  # type: ignore[assignment]
    msgs.once(model.TOPIC_SCENE)
    msgs.once(model.TOPIC_TRAJECTORY)
    tf_static: FrameTransforms = msgs.once(model.TOPIC_TF_STATIC)  # type: ignore[assignment]
    cert_msg: pb.Certificate = msgs.once(model.TOPIC_CERTIFICATE)  # type: ignore[assignment]
    horizon, dt = int(meta["horizon"]), float(meta["dt"])
    check_metadata_values(meta, task, layout)

    cameras: list[Camera] = []
    images: dict[str, EncodedImage] = {}
    frames: list[StreamFrame] = []
    for tf in tf_static.transforms:
        name = tf.child_frame_id
        pose, q = camera_pose(tf)
        calib: CameraCalibration = msgs.once(camera_calibration_topic(name))  # type: ignore[assignment]
        K, (height, width) = camera_intrinsics(name, calib)
        cameras.append(
            Camera(
                name=name,
                width=width,
                height=height,
                K=K,
                world_from_camera=pose,
                rotation_xyzw=q,
            )
        )
        for log_time, img in msgs.by_topic.get(camera_image_topic(name), []):
            if log_time == 0:
                if name in images:
                    raise ValueError(f"camera {name} has more than one image at t=0")
                images[name] = EncodedImage(data=img.data, format=img.format)  # type: ignore[attr-defined]
            elif stream:
                t = time_step(log_time, dt, name)
                frames.append(StreamFrame(t=t, camera=name, data=img.data, format=img.format))  # type: ignore[attr-defined]
    known = {c.name for c in cameras}
    for topic in msgs.by_topic:
        m = _CAMERA_TOPIC.match(topic)
        if m and m.group(1) not in known:
            raise ValueError(f"topic {topic} belongs to no camera of /tf_static")
    order = {c.name: i for i, c in enumerate(cameras)}
    frames.sort(key=lambda f: (f.t, order[f.camera]))
    image_topics = [camera_image_topic(c.name) for c in cameras]
    if any(t in msgs.by_topic for t in image_topics) or meta["format_version"] in ("2", "3"):
        for topic in image_topics:  # every camera has images, or none (geometry-only, format 4)
            msgs.all(topic)

    states = msgs.all(model.TOPIC_STATE)
    if len(states) != horizon + 1 or any(s.t != t for t, (_, s) in enumerate(states)):  # type: ignore[attr-defined]
        raise ValueError(f"/expert/state must hold t = 0..{horizon} once each, in order")
    rows = np.array([[s.x, s.y, s.yaw, s.v, s.w] for _, s in states], dtype=np.float64)  # type: ignore[attr-defined]
    if len(msgs.all(model.TOPIC_TF)) != horizon + 1:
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
        regions=[region_from_message(r) for r in layout.regions],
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


def _selection(
    index: mcap_index.SummaryIndex, stream: bool
) -> tuple[list[ChunkIndex], Callable[[ChunkIndex, int, int], bool]]:
    """The chunks to read and the messages to keep of them: every message but the viewers'
    clouds; with ``stream=False`` of the images only those at log time 0, and only the chunks
    whose index lists a wanted channel in that time range (stream chunks are not even read),
    as ``mcap.reader`` selects them for the same topics and times."""

    def topic(cid: int) -> str:
        if cid not in index.channel_schemas:
            raise ValueError(f"a message on undeclared channel {cid}")
        return index.channel_schemas[cid][0]

    viewers = set(VIEWER_TOPICS)  # drawn by viewers, derived from the rest
    if stream:
        return list(index.chunks), lambda ci, cid, t: topic(cid) not in viewers

    def images(cid: int) -> bool:
        return topic(cid).endswith("/image")

    def lists(ci: ChunkIndex, wanted: Callable[[int], bool]) -> bool:
        offsets = ci.message_index_offsets
        return not offsets or any(wanted(c) for c in offsets)

    def others(cid: int) -> bool:
        return not images(cid) and topic(cid) not in viewers

    first = {ci.chunk_start_offset for ci in index.chunks if lists(ci, others)}
    static = {
        ci.chunk_start_offset
        for ci in index.chunks
        if ci.message_start_time < 1 and lists(ci, images)
    }

    def keep(ci: ChunkIndex, cid: int, t: int) -> bool:
        if images(cid):
            return t < 1 and ci.chunk_start_offset in static
        return ci.chunk_start_offset in first and topic(cid) not in viewers

    chunks = [ci for ci in index.chunks if ci.chunk_start_offset in first | static]
    return chunks, keep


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
            index = mcap_index.read_summary_index(f, METADATA_NAME)
            meta = _checked_metadata(list(index.metadata))
            check_image_budget(index)
            mcap_index.check_data_section(f, index.data_end + mcap_index.DATA_END_SIZE)
            for ci in index.chunks:
                mcap_index.read_chunk_header(f, ci)
            channels = index.channel_schemas
            topics = {topic for topic, _ in channels.values()}
            if meta["format_version"] != "2":
                for topic in VIEWER_TOPICS:
                    if topic not in topics:
                        raise ValueError(f"missing topic {topic}")
            msgs = _Messages()
            _decode(mcap_index.read_messages(f, *_selection(index, stream)), channels, msgs)
            return _build(msgs, meta, stream)
    except PARSE_ERRORS as exc:
        raise CorruptEpisodeError(path, str(exc) or type(exc).__name__) from exc
