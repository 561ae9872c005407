"""The head of an episode file: its t = 0 messages and metadata, and its images as bytes.

:func:`read_head` reads only the chunks that hold t = 0 messages, found through the summary
(:func:`~schemas.episode_reader.read_summary`); each is decompressed and CRC-checked once and
its message index gives the offsets of the wanted messages, so no other record is parsed. It
parses the task, the layout, the camera transforms and calibrations and the expert's poses,
and locates each t = 0 image without decoding it (its bytes are read from the protobuf wire
format, its JPEG size from its header). :func:`read_images` reads images at places a head
gave, :func:`stream_images` the stream frames after t = 0.

The checks are those of :func:`~schemas.episode_reader.read_episode` for the messages read:
the metadata record's keys and version, its values against ``/task`` and ``/map``
(:func:`~schemas.episode_reader.check_metadata_values`), cameras, calibrations and image
sizes. Everything here raises ``ValueError`` (or another of
:data:`~schemas.episode_reader.PARSE_ERRORS`) for a damaged file; callers name the file in a
:class:`~schemas.episode_model.CorruptEpisodeError`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, NamedTuple

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from mcap.records import ChunkIndex

from schemas.episode_model import (
    MAX_IMAGE_BYTES,
    MAX_IMAGE_MESSAGE_BYTES,
    TOPIC_MAP,
    TOPIC_TASK,
    TOPIC_TF_STATIC,
    TOPIC_TRAJECTORY,
    camera_calibration_topic,
    camera_image_topic,
)
from schemas.episode_reader import (
    FileSummary,
    camera_intrinsics,
    camera_pose,
    check_metadata_values,
    time_step,
)
from schemas.jpeg import jpeg_size
from schemas.mcap_index import MESSAGE_HEAD_SIZE, chunk_records, message_at, message_index
from schemas.proto import warehouse_stl_pb2 as pb

__all__ = [
    "HEAD_TOPICS",
    "EpisodeHead",
    "ImageBytes",
    "ImageRef",
    "check_place",
    "image_in",
    "read_head",
    "read_images",
    "stream_images",
]

#: Topics of one message each at t = 0 that a head holds (besides calibrations and images).
HEAD_TOPICS: tuple[str, ...] = (TOPIC_TASK, TOPIC_MAP, TOPIC_TF_STATIC, TOPIC_TRAJECTORY)


class ImageBytes(NamedTuple):
    """The fields of a ``foxglove.CompressedImage`` that decoding needs; ``data`` shares the
    chunk's buffer instead of copying the image bytes."""

    format: str
    data: memoryview
    jpeg_hw: tuple[int, int] | None = None  # (height, width) from its JPEG header, if a JPEG


class ImageRef(NamedTuple):
    """Where one image's bytes lie in a file: its chunk and the byte range in the chunk's
    decompressed records, with its format and JPEG size (if a JPEG)."""

    chunk: ChunkIndex
    start: int
    stop: int
    format: str
    jpeg_hw: tuple[int, int] | None


@dataclass(frozen=True)
class EpisodeHead:
    """The parsed t = 0 messages of one episode file other than images, and where its t = 0
    images lie. Arrays are read-only."""

    metadata: dict[str, str]  # the ``episode`` metadata record, checked against task and map
    task: pb.Task
    layout: pb.Layout
    cameras: tuple[str, ...]  # camera names, in /tf_static order
    sizes: tuple[tuple[int, int], ...]  # (height, width) per camera, from its calibration
    K: np.ndarray  # [C, 3, 3] float64 intrinsics per camera
    world_from_camera: np.ndarray  # [C, 4, 4] float64 pose per camera
    trajectory: PosesInFrame  # the expert's T + 1 poses (``/expert/trajectory``)
    images: dict[str, ImageRef]  # t = 0 image per camera name; empty for geometry-only


def _varint(buf: memoryview, at: int) -> tuple[int, int]:
    if at < len(buf) and buf[at] < 0x80:  # one byte: tags and short lengths
        return buf[at], at + 1
    value = shift = 0
    while True:
        if at >= len(buf) or shift > 63:
            raise ValueError("truncated or overlong protobuf varint")
        byte = buf[at]
        at += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, at
        shift += 7


def _compressed_image(buf: memoryview) -> tuple[str, int, int]:
    """``format`` and the byte range of ``data`` in a serialised ``foxglove.CompressedImage``
    (fields 3 and 2), read from the protobuf wire format; other fields are skipped."""
    fmt = ""
    start = stop = 0
    at, n = 0, len(buf)
    while at < n:
        key, at = _varint(buf, at)
        field, wire = key >> 3, key & 7
        if wire == 2:
            size, at = _varint(buf, at)
            if at + size > n:
                raise ValueError("truncated CompressedImage field")
            if field == 2:
                start, stop = at, at + size
            elif field == 3:
                fmt = bytes(buf[at : at + size]).decode()
            at += size
        elif wire == 0:
            _, at = _varint(buf, at)
        elif wire == 1:
            at += 8
        elif wire == 5:
            at += 4
        else:
            raise ValueError(f"CompressedImage has a field of wire type {wire}")
    if at != n:
        raise ValueError("truncated CompressedImage message")
    return fmt, start, stop


def image_in(data: memoryview, chunk: ChunkIndex, offset: int) -> tuple[ImageBytes, ImageRef]:
    """The serialised ``CompressedImage`` ``data`` (at ``offset`` in the records of ``chunk``)
    and where its image bytes lie.

    The message, then its image, must be within the limits of :mod:`schemas.episode_model`
    (from their declared sizes, before any byte is decoded); raises ``ValueError`` otherwise.
    """
    if len(data) > MAX_IMAGE_MESSAGE_BYTES:
        raise ValueError(
            f"an image message of {len(data)} bytes (at most {MAX_IMAGE_MESSAGE_BYTES})"
        )
    fmt, start, stop = _compressed_image(data)
    if stop - start > MAX_IMAGE_BYTES:
        raise ValueError(f"an image of {stop - start} bytes (at most {MAX_IMAGE_BYTES})")
    pixels = data[start:stop]
    hw = jpeg_size(pixels)
    return ImageBytes(fmt, pixels, hw), ImageRef(chunk, offset + start, offset + stop, fmt, hw)


def _read_chunk(f: IO[bytes], ci: ChunkIndex, *, indexes: bool) -> tuple[bytes, memoryview]:
    """The bytes of chunk ``ci`` (and its message indexes) and its checked records."""
    length = ci.chunk_length + (ci.message_index_length if indexes else 0)
    f.seek(ci.chunk_start_offset)
    blob = f.read(length)
    if len(blob) != length:
        raise EOFError(f"chunk at {ci.chunk_start_offset} is truncated")
    return blob, chunk_records(blob, ci)


def _messages(
    f: IO[bytes], summary: FileSummary, topics: Sequence[str], *, static: bool
) -> Iterator[tuple[str, int, memoryview, ChunkIndex, int]]:
    """``(topic, log_time, data, chunk, offset)`` of ``topics`` at log time 0 (``static``)
    or after it: ``data`` lies at ``offset`` in the records of ``chunk``.

    Only chunks whose index lists one of the channels in that time range are read; each is
    decompressed and CRC-checked once, and its message index gives the offsets of the wanted
    messages, so no other record of the chunk is parsed.
    """
    ids = {summary.channels[t]: t for t in topics if t in summary.channels}
    for ci in summary.chunks:
        if static and ci.message_start_time > 0:
            continue
        if not static and ci.message_end_time < 1:
            continue
        offsets = {c: o for c, o in ci.message_index_offsets.items() if c in ids}
        if not offsets:
            continue
        blob, records = _read_chunk(f, ci, indexes=True)
        for cid, offset in offsets.items():
            at_index = offset - ci.chunk_start_offset
            for log_time, at in message_index(blob, at_index, cid, len(records)):
                if (log_time == 0) != static:
                    continue
                channel, stored_time, data = message_at(records, at)
                if channel != cid or stored_time != log_time:
                    raise ValueError(f"message index of {ids[cid]} points at another record")
                yield ids[cid], log_time, data, ci, at + MESSAGE_HEAD_SIZE


def _once(topic: str, into: dict[str, object]) -> None:
    if topic in into:
        raise ValueError(f"expected one message on {topic} at t=0, found more")


def read_head(f: IO[bytes], summary: FileSummary) -> tuple[EpisodeHead, dict[str, ImageBytes]]:
    """The head of the open episode file whose summary is ``summary``, and its t = 0 images.

    Args:
        f: the file, open for binary reading (seekable).
        summary: its summary, from :func:`~schemas.episode_reader.read_summary`.

    Returns:
        The head, and the t = 0 image of every camera that has one, by camera name (their
        bytes lie in the chunk buffers just read; :func:`read_images` reads them again from
        ``head.images`` later).

    Raises:
        ValueError: a missing, repeated or inconsistent message, a metadata value that
            disagrees with ``/task`` or ``/map``, an image over its limits (or another of
            :data:`~schemas.episode_reader.PARSE_ERRORS` for a damaged chunk).
    """
    meta = summary.metadata
    topics = summary.channels
    if not summary.chunks:
        raise ValueError("the file has no chunk index")
    missing = sorted(set(HEAD_TOPICS) - set(topics))
    if missing:
        raise ValueError(f"missing topics {missing}")
    calib_topics = sorted(t for t in topics if t.endswith("/calibration"))
    image_topics = sorted(t for t in topics if t.endswith("/image"))

    msgs: dict[str, object] = {}
    calibs: dict[str, CameraCalibration] = {}
    static: dict[str, ImageBytes] = {}
    located: dict[str, ImageRef] = {}
    wanted = [*HEAD_TOPICS, *calib_topics, *image_topics]
    for topic, _, data, chunk, offset in _messages(f, summary, wanted, static=True):
        if topic == TOPIC_TASK:
            _once(topic, msgs)
            msgs[topic] = pb.Task.FromString(data)
        elif topic == TOPIC_MAP:
            _once(topic, msgs)
            msgs[topic] = pb.Layout.FromString(data)
        elif topic == TOPIC_TF_STATIC:
            _once(topic, msgs)
            msgs[topic] = FrameTransforms.FromString(data)
        elif topic == TOPIC_TRAJECTORY:
            _once(topic, msgs)
            msgs[topic] = PosesInFrame.FromString(data)
        elif topic.endswith("/calibration"):
            _once(topic, calibs)  # type: ignore[arg-type]
            calibs[topic] = CameraCalibration.FromString(data)
        else:
            if topic in static:
                raise ValueError(f"{topic} has more than one image at t=0")
            static[topic], located[topic] = image_in(data, chunk, offset)
    for topic in HEAD_TOPICS:
        if topic not in msgs:
            raise ValueError(f"no message on {topic} at t=0")
    task: pb.Task = msgs[TOPIC_TASK]  # type: ignore[assignment]
    layout: pb.Layout = msgs[TOPIC_MAP]  # type: ignore[assignment]
    tf_static: FrameTransforms = msgs[TOPIC_TF_STATIC]  # type: ignore[assignment]
    traj: PosesInFrame = msgs[TOPIC_TRAJECTORY]  # type: ignore[assignment]
    check_metadata_values(meta, task, layout)
    horizon = int(meta["horizon"])
    if len(traj.poses) != horizon + 1:
        raise ValueError(f"{TOPIC_TRAJECTORY} has {len(traj.poses)} poses, need {horizon + 1}")

    names = tuple(tf.child_frame_id for tf in tf_static.transforms)
    if len(set(names)) != len(names):
        raise ValueError(f"/tf_static names a camera twice: {list(names)}")
    C = len(names)
    K = np.zeros((C, 3, 3))
    pose = np.zeros((C, 4, 4))
    sizes = []
    for c, tf in enumerate(tf_static.transforms):
        name = names[c]
        calib = calibs.get(camera_calibration_topic(name))
        if calib is None:
            raise ValueError(f"camera {name} has no calibration")
        K[c], size = camera_intrinsics(name, calib)
        sizes.append(size)
        pose[c], _ = camera_pose(tf)
    by_topic = {camera_image_topic(n): n for n in names}
    known = {camera_calibration_topic(n) for n in names} | set(by_topic)
    strays = sorted(t for t in (*calibs, *static) if t not in known)
    if strays:
        raise ValueError(f"topics {strays} belong to no camera of /tf_static")
    if located or meta["format_version"] in ("2", "3"):  # geometry-only: format 4, no images
        for topic, name in by_topic.items():
            if topic not in located:
                raise ValueError(f"camera {name} has no image at t=0")
    for arr in (K, pose):
        arr.setflags(write=False)
    head = EpisodeHead(
        metadata=meta,
        task=task,
        layout=layout,
        cameras=names,
        sizes=tuple(sizes),
        K=K,
        world_from_camera=pose,
        trajectory=traj,
        images={by_topic[t]: ref for t, ref in located.items()},
    )
    return head, {by_topic[t]: img for t, img in static.items()}


def read_images(f: IO[bytes], refs: Mapping[str, ImageRef]) -> dict[str, ImageBytes]:
    """The images at the places ``refs`` gives (by any key, e.g. camera name), from the open
    file of the head they come from: each chunk holding one is read, decompressed and
    CRC-checked once; no record is parsed. Raises ``ValueError`` for a damaged chunk."""
    out: dict[str, ImageBytes] = {}
    chunks = {ref.chunk.chunk_start_offset: ref.chunk for ref in refs.values()}
    for start in sorted(chunks):
        _, records = _read_chunk(f, chunks[start], indexes=False)
        for key, ref in refs.items():
            if ref.chunk.chunk_start_offset == start:
                if ref.stop > len(records):
                    raise ValueError(f"the image of {key} lies outside its chunk")
                out[key] = ImageBytes(ref.format, records[ref.start : ref.stop], ref.jpeg_hw)
    return out


def stream_images(
    f: IO[bytes], summary: FileSummary, cameras: Sequence[str]
) -> Iterator[tuple[int, str, ImageBytes]]:
    """``(t, camera, image)`` of every stream image after t = 0 of ``cameras``, chunk by chunk
    (each read and CRC-checked once); each image's log time must be that of a time step.
    Raises ``ValueError`` for a damaged chunk or an image off the time steps."""
    dt = float(summary.metadata["dt"])
    by_topic = {camera_image_topic(n): n for n in cameras}
    for topic, log_time, data, chunk, offset in _messages(f, summary, list(by_topic), static=False):
        name = by_topic[topic]
        yield time_step(log_time, dt, name), name, image_in(data, chunk, offset)[0]


def check_place(meta: dict[str, str], path: str | os.PathLike[str], split: str) -> None:
    """Check that the metadata record names the episode at ``path`` in split ``split``: a
    file copied under another episode's name is not that episode. Raises ``ValueError``."""
    name = Path(path)
    if meta["split"] != split or meta["episode_id"] != name.stem:
        raise ValueError(
            f"the metadata record names episode {meta['episode_id']!r} of split "
            f"{meta['split']!r}, the file is {split}/{name.name}"
        )
