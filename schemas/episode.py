"""Episode files: one MCAP file per episode, protobuf-encoded throughout.

:class:`Episode` holds everything of one episode in memory; :func:`write_episode` stores it
as an MCAP file (zstd chunks, summary, message index, every schema embedded as a
FileDescriptorSet) that opens in Rerun and Foxglove, and :func:`read_episode` reads it back
exactly. :func:`read_metadata` returns only the ``episode`` metadata record.

Stream images are written in chunks of their own, so ``read_episode(path, stream=False)``
does not even decompress them. Version-3 files also carry point clouds for viewers
(:mod:`schemas.clouds`, in a chunk of their own); readers here skip them.

This module gathers the public names of the format; they live in
:mod:`schemas.episode_model` (the data model, topic names and constants),
:mod:`schemas.episode_messages` (the protobuf messages), :mod:`schemas.episode_writer`,
:mod:`schemas.episode_reader` and :mod:`schemas.mcap_index` (the MCAP indexes readers follow).
"""

from __future__ import annotations

from schemas import episode_model as _model
from schemas.episode_model import (
    CHUNK_SIZE,
    FORMAT_VERSION,
    IMAGE_FORMATS,
    MAX_FILE_IMAGE_BYTES,
    MAX_IMAGE_BYTES,
    MAX_IMAGE_MESSAGE_BYTES,
    METADATA_KEYS,
    METADATA_NAME,
    READ_FORMAT_VERSIONS,
    ROBOT_FRAME,
    SPLITS,
    SUBSETS,
    TOPIC_CERTIFICATE,
    TOPIC_FOOTPRINT,
    TOPIC_MAP,
    TOPIC_MAP_OBSTACLES,
    TOPIC_MAP_ZONES,
    TOPIC_PATH,
    TOPIC_SCENE,
    TOPIC_STATE,
    TOPIC_TASK,
    TOPIC_TF,
    TOPIC_TF_STATIC,
    TOPIC_TRAJECTORY,
    VIEWER_TOPICS,
    WORLD_FRAME,
    Camera,
    CorruptEpisodeError,
    EncodedImage,
    Episode,
    FloatArray,
    StreamFrame,
    camera_calibration_topic,
    camera_image_topic,
    log_time_ns,
)
from schemas.episode_reader import (
    PARSE_ERRORS,
    FileSummary,
    check_index,
    file_identity,
    read_episode,
    read_metadata,
    read_summary,
)
from schemas.episode_writer import write_episode
from schemas.mcap_index import (
    CHUNK_COMPRESSIONS,
    MAX_CHUNK_BYTES,
    MAX_CHUNKS,
    MAX_METADATA_BYTES,
    MAX_SUMMARY_BYTES,
    check_chunk_index,
    read_chunk_header,
)

__all__ = [
    "CHUNK_COMPRESSIONS",
    "CHUNK_SIZE",
    "FORMAT_VERSION",
    "IMAGE_FORMATS",
    "MAX_CHUNKS",
    "MAX_CHUNK_BYTES",
    "MAX_FILE_IMAGE_BYTES",
    "MAX_IMAGE_BYTES",
    "MAX_IMAGE_MESSAGE_BYTES",
    "MAX_METADATA_BYTES",
    "MAX_SUMMARY_BYTES",
    "METADATA_KEYS",
    "METADATA_NAME",
    "PARSE_ERRORS",
    "READ_FORMAT_VERSIONS",
    "ROBOT_FRAME",
    "SPLITS",
    "SUBSETS",
    "TOPIC_CERTIFICATE",
    "TOPIC_FOOTPRINT",
    "TOPIC_MAP",
    "TOPIC_MAP_OBSTACLES",
    "TOPIC_MAP_ZONES",
    "TOPIC_PATH",
    "TOPIC_SCENE",
    "TOPIC_STATE",
    "TOPIC_TASK",
    "TOPIC_TF",
    "TOPIC_TF_STATIC",
    "TOPIC_TRAJECTORY",
    "VIEWER_TOPICS",
    "WORLD_FRAME",
    "Camera",
    "CorruptEpisodeError",
    "EncodedImage",
    "Episode",
    "FileSummary",
    "FloatArray",
    "StreamFrame",
    "camera_calibration_topic",
    "camera_image_topic",
    "check_chunk_index",
    "check_index",
    "file_identity",
    "log_time_ns",
    "read_chunk_header",
    "read_episode",
    "read_metadata",
    "read_summary",
    "write_episode",
]

# Importable from here as before the split (not part of the public names above).
_rotation_from_quaternion = _model._rotation_from_quaternion
