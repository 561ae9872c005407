"""Writing episode files: :func:`write_episode` stores an :class:`Episode` as one MCAP file.

zstd chunks, summary, message index, every schema embedded as a FileDescriptorSet, CRCs of
every chunk and of both sections; the file opens in Rerun and Foxglove. The write is atomic
(a synced temporary file renamed over the target) and deterministic: the same episode gives
the same bytes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import IO

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.message import Message as ProtoMessage
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

from schemas import __version__, clouds
from schemas import episode_model as model
from schemas.episode_messages import (
    _calibration_message,
    _camera_transform,
    _certificate_message,
    _layout_message,
    _metadata,
    _pose,
    _scene_message,
    _task_message,
    _timestamp,
    _yaw_quaternion,
)
from schemas.episode_model import (
    CHUNK_SIZE,
    METADATA_NAME,
    ROBOT_FRAME,
    WORLD_FRAME,
    Episode,
    StreamFrame,
    camera_calibration_topic,
    camera_image_topic,
    log_time_ns,
)
from schemas.proto import warehouse_stl_pb2 as pb

_PROFILE = "warehouse_stl"
_LIBRARY = f"warehouse-stl/{__version__}"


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
    out.write(model.TOPIC_TASK, task, 0)
    out.write(model.TOPIC_MAP, _layout_message(ep), 0)
    out.write(model.TOPIC_SCENE, _scene_message(ep), 0)
    out.write(
        model.TOPIC_TF_STATIC,
        FrameTransforms(transforms=[_camera_transform(c) for c in ep.cameras]),
        0,
    )
    for cam in ep.cameras:
        out.write(camera_calibration_topic(cam.name), _calibration_message(cam), 0)
    for cam in ep.cameras if ep.images else ():  # a geometry-only episode has none
        image = ep.images[cam.name]
        msg = CompressedImage(
            timestamp=_timestamp(0), frame_id=cam.name, data=image.data, format=image.format
        )
        out.write(camera_image_topic(cam.name), msg, 0)
    poses = [_pose(x, y, yaw) for x, y, yaw in ep.trajectory.tolist()]
    out.write(
        model.TOPIC_TRAJECTORY,
        PosesInFrame(timestamp=_timestamp(0), frame_id=WORLD_FRAME, poses=poses),
        0,
    )
    out.write(model.TOPIC_CERTIFICATE, _certificate_message(ep.certificate), 0)
    # The viewers' clouds get a chunk of their own, so readers that skip them never read it.
    out.mcap.flush()
    out.write(model.TOPIC_MAP_OBSTACLES, clouds.obstacles_cloud(ep.arena, ep.obstacles), 0)
    out.write(model.TOPIC_MAP_ZONES, clouds.zones_cloud(ep.regions), 0)
    out.write(model.TOPIC_PATH, clouds.path_cloud(ep.trajectory), 0)
    out.mcap.flush()
    footprint = clouds.footprint_cloud(ep.robot_radius, 0, ROBOT_FRAME)

    frames: dict[int, list[StreamFrame]] = {}
    for frame in ep.stream:
        frames.setdefault(frame.t, []).append(frame)
    traj, v, w = ep.trajectory.tolist(), ep.v.tolist(), ep.w.tolist()
    for t in range(ep.horizon + 1):
        ns = log_time_ns(t, ep.dt)
        x, y, yaw = traj[t]
        out.write(model.TOPIC_STATE, pb.EgoState(t=t, x=x, y=y, yaw=yaw, v=v[t], w=w[t]), ns, t)
        tf = FrameTransform(
            timestamp=_timestamp(ns),
            parent_frame_id=WORLD_FRAME,
            child_frame_id=ROBOT_FRAME,
            translation=Vector3(x=x, y=y, z=0.0),
            rotation=_yaw_quaternion(yaw),
        )
        out.write(model.TOPIC_TF, tf, ns, t)
        footprint.timestamp.CopyFrom(_timestamp(ns))
        out.write(model.TOPIC_FOOTPRINT, footprint, ns, t)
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
