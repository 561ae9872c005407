"""Viewer files of a corpus: a Foxglove layout and a Rerun blueprint for its episode files.

``datagen build`` writes both into the corpus root and lists them in the manifest (as files of
no split, so every download brings them along):

- ``foxglove_layout.json`` (import it in Foxglove: *Layouts → Import from file*): the 3-D panel
  in ``world`` with the scene, zones, expert path, robot footprint and camera frustums, one
  image panel per camera, and plots of the expert's speed and turn rate;
- ``rerun_blueprint.rbl``: the 3-D scene from the episode's point clouds beside one view per
  camera. Rerun applies a blueprint to recordings of its application id only, so convert
  the episode with that id first::

      rerun mcap convert --application-id warehouse_stl_mcap EP.mcap -o ep.rrd
      rerun ep.rrd corpus/rerun_blueprint.rbl

Both are pure functions of the camera names, so a corpus of the default 4 views gets the files
shipped with this package (copies in ``docs/``), byte for byte. A blueprint for another number
of views is made with rerun-sdk when it is installed (its bytes then differ from build to
build; it is written once and kept); without rerun-sdk such a corpus has no blueprint.
``python -m datagen.viewer_files`` rewrites the shipped files and their copies in ``docs/``.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from schemas.episode import (
    TOPIC_FOOTPRINT,
    TOPIC_MAP_OBSTACLES,
    TOPIC_MAP_ZONES,
    TOPIC_PATH,
    TOPIC_SCENE,
    TOPIC_STATE,
    TOPIC_TASK,
    TOPIC_TRAJECTORY,
    WORLD_FRAME,
    camera_calibration_topic,
    camera_image_topic,
)
from schemas.manifest import write_atomic
from schemas.rerun_logging import MCAP_APPLICATION_ID, mcap_blueprint

FOXGLOVE_LAYOUT = "foxglove_layout.json"
RERUN_BLUEPRINT = "rerun_blueprint.rbl"
#: The viewer files of a corpus root, in manifest order.
VIEWER_FILES: tuple[str, ...] = (FOXGLOVE_LAYOUT, RERUN_BLUEPRINT)
#: Views of the corpus the shipped blueprint is made for (every preset's default).
SHIPPED_VIEWS = 4
_SHIPPED = Path(__file__).with_name(RERUN_BLUEPRINT)
_DOCS = Path(__file__).resolve().parent.parent / "docs"


def camera_names(views: int) -> list[str]:
    """Camera names of a corpus of ``views`` ceiling cameras (as ``datagen.render`` names them)."""
    return [f"cam{i}" for i in range(views)]


def foxglove_layout(cameras: Sequence[str]) -> dict[str, Any]:
    """The Foxglove layout of an episode file with ``cameras``, as a JSON object.

    The 3-D panel follows ``world`` from above the arena's south side; ``/map/scene`` draws the
    solid obstacles, so the obstacle cloud (a copy for viewers without scene support) starts
    hidden; the clouds take their colours from their ``red``/``green``/``blue``/``alpha``
    fields.
    """
    cloud = {"visible": True, "colorMode": "rgba-fields", "pointSize": 3, "pointShape": "circle"}
    topics: dict[str, Any] = {
        TOPIC_SCENE: {"visible": True},
        TOPIC_MAP_OBSTACLES: {**cloud, "visible": False},
        TOPIC_MAP_ZONES: cloud,
        TOPIC_PATH: {**cloud, "pointSize": 4},
        TOPIC_FOOTPRINT: {**cloud, "pointSize": 4},
        TOPIC_TRAJECTORY: {"visible": False},
    }
    for cam in cameras:
        topics[camera_calibration_topic(cam)] = {"visible": True}
        topics[camera_image_topic(cam)] = {"visible": False}
    scene = {
        "cameraState": {
            "distance": 30.0,
            "perspective": True,
            "phi": 35.0,
            "thetaOffset": 0.0,
            "target": [0.0, 0.0, 0.0],
            "targetOffset": [0.0, 0.0, 0.0],
            "targetOrientation": [0.0, 0.0, 0.0, 1.0],
            "fovy": 45.0,
            "near": 0.1,
            "far": 500.0,
        },
        "followMode": "follow-none",
        "followTf": WORLD_FRAME,
        "scene": {"enableStats": False},
        "transforms": {},
        "topics": topics,
        "layers": {
            "grid": {
                "visible": True,
                "frameLocked": True,
                "label": "Grid",
                "instanceId": "grid",
                "layerId": "foxglove.Grid",
                "frameId": WORLD_FRAME,
                "size": 20,
                "divisions": 20,
                "lineWidth": 1,
                "color": "#24242480",
                "position": [0, 0, 0],
                "rotation": [0, 0, 0],
            }
        },
    }
    config: dict[str, Any] = {"3D!scene": scene}
    images = []
    for cam in cameras:
        panel = f"Image!{cam}"
        images.append(panel)
        config[panel] = {
            "imageMode": {
                "imageTopic": camera_image_topic(cam),
                "calibrationTopic": camera_calibration_topic(cam),
            },
            "topics": {},
            "layers": {},
        }
    config["Plot!expert"] = {
        "title": "expert speed and turn rate",
        "paths": [
            {"value": f"{TOPIC_STATE}.v", "enabled": True, "timestampMethod": "receiveTime"},
            {"value": f"{TOPIC_STATE}.w", "enabled": True, "timestampMethod": "receiveTime"},
        ],
        "showLegend": True,
    }
    config["RawMessages!task"] = {"topicPath": TOPIC_TASK, "expansion": "none"}
    below = {
        "first": "Plot!expert",
        "second": "RawMessages!task",
        "direction": "row",
        "splitPercentage": 60,
    }
    right = {"first": _mosaic(images, "column"), "second": below, "direction": "column"}
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": {
            "first": "3D!scene",
            "second": {**right, "splitPercentage": 70},
            "direction": "row",
            "splitPercentage": 55,
        },
    }


def _mosaic(panels: list[str], direction: str) -> dict[str, Any] | str:
    """``panels`` in a balanced Foxglove mosaic, split along ``direction`` then across it."""
    if len(panels) == 1:
        return panels[0]
    half = len(panels) // 2
    across = "column" if direction == "row" else "row"
    return {
        "first": _mosaic(panels[:half], across),
        "second": _mosaic(panels[half:], across),
        "direction": direction,
        "splitPercentage": 100.0 * half / len(panels),
    }


def foxglove_layout_text(cameras: Sequence[str]) -> str:
    """:func:`foxglove_layout` as the file's text (sorted keys, stable)."""
    return json.dumps(foxglove_layout(cameras), indent=2, sort_keys=True) + "\n"


def make_blueprint(cameras: Sequence[str]) -> bytes:
    """A fresh ``.rbl`` of :func:`schemas.rerun_logging.mcap_blueprint` (needs rerun-sdk; the bytes
    differ from call to call)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / RERUN_BLUEPRINT
        mcap_blueprint(cameras).save(MCAP_APPLICATION_ID, str(path))
        return path.read_bytes()


def blueprint_bytes(cameras: Sequence[str]) -> bytes | None:
    """The Rerun blueprint for ``cameras``: the shipped file for the default views, else a
    fresh one, or None without rerun-sdk."""
    if list(cameras) == camera_names(SHIPPED_VIEWS):
        return _SHIPPED.read_bytes()
    try:
        return make_blueprint(cameras)
    except ImportError:
        return None


def write_viewer_files(root: str | os.PathLike[str], views: int) -> list[str]:
    """Write the viewer files of a corpus of ``views`` cameras into ``root``.

    The layout is rewritten when it differs; the shipped blueprint likewise; a made blueprint
    is written only when there is none, so resuming a build keeps it.

    Returns:
        The names of the viewer files now in ``root`` (see :data:`VIEWER_FILES`).
    """
    base = Path(root)
    cameras = camera_names(views)
    _write_if_changed(base / FOXGLOVE_LAYOUT, foxglove_layout_text(cameras).encode())
    target = base / RERUN_BLUEPRINT
    if cameras == camera_names(SHIPPED_VIEWS):
        _write_if_changed(target, _SHIPPED.read_bytes())
    elif not target.is_file():
        data = blueprint_bytes(cameras)
        if data is not None:
            write_atomic(target, data)
    return [name for name in VIEWER_FILES if (base / name).is_file()]


def _write_if_changed(path: Path, data: bytes) -> None:
    if not (path.is_file() and path.read_bytes() == data):
        write_atomic(path, data)


def main() -> None:
    """Rewrite the shipped blueprint and the copies of both files in ``docs/``."""
    cameras = camera_names(SHIPPED_VIEWS)
    blueprint = make_blueprint(cameras)
    write_atomic(_SHIPPED, blueprint)
    write_atomic(_DOCS / RERUN_BLUEPRINT, blueprint)
    write_atomic(_DOCS / FOXGLOVE_LAYOUT, foxglove_layout_text(cameras).encode())
    print(f"wrote {_SHIPPED}, {_DOCS / RERUN_BLUEPRINT}, {_DOCS / FOXGLOVE_LAYOUT}")


if __name__ == "__main__":
    main()
