"""The corpus's viewer files: a Foxglove layout and a Rerun blueprint for its episodes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from datagen import viewer_files
from datagen.viewer_files import (
    FOXGLOVE_LAYOUT,
    RERUN_BLUEPRINT,
    camera_names,
    foxglove_layout,
    foxglove_layout_text,
    write_viewer_files,
)
from schemas.episode import read_summary
from schemas.rerun_logging import MCAP_APPLICATION_ID

DOCS = Path(__file__).resolve().parents[2] / "docs"


def test_docs_hold_the_shipped_files() -> None:
    shipped = Path(viewer_files.__file__).with_name(RERUN_BLUEPRINT)
    assert (DOCS / RERUN_BLUEPRINT).read_bytes() == shipped.read_bytes()
    assert (DOCS / FOXGLOVE_LAYOUT).read_text() == foxglove_layout_text(camera_names(4))


def _layout_topics(layout: dict) -> set[str]:
    panels = layout["configById"]
    topics = set(panels["3D!scene"]["topics"])
    for name, panel in panels.items():
        if name.startswith("Image!"):
            topics |= {panel["imageMode"]["imageTopic"], panel["imageMode"]["calibrationTopic"]}
    topics.add(panels["RawMessages!task"]["topicPath"])
    topics |= {p["value"].split(".", 1)[0] for p in panels["Plot!expert"]["paths"]}
    return topics


def _panels(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _panels(node["first"]) + _panels(node["second"])


def test_the_layout_shows_topics_of_the_episodes(corpus: Path) -> None:
    layout = json.loads((corpus / FOXGLOVE_LAYOUT).read_text())
    with open(corpus / "train/train_000000.mcap", "rb") as f:
        channels = set(read_summary(f).channels)
    assert _layout_topics(layout) <= channels
    assert sorted(_panels(layout["layout"])) == sorted(layout["configById"])
    scene = layout["configById"]["3D!scene"]
    assert scene["followTf"] == "world"
    assert scene["topics"]["/map/zones"]["colorMode"] == "rgba-fields"


def test_the_blueprint_is_for_the_converted_episodes(tmp_path: Path) -> None:
    rerun = Path(sys.executable).with_name("rerun")
    if not rerun.exists():
        pytest.skip("the rerun CLI is not installed")
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    printed = subprocess.run(
        [str(rerun), "rrd", "print", "-vvv", str(DOCS / RERUN_BLUEPRINT)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert printed.returncode == 0, printed.stderr
    assert f'Blueprint,\n        "{MCAP_APPLICATION_ID}"' in printed.stdout
    for cam in camera_names(4):
        assert f"cameras/{cam}/image" in printed.stdout


def test_other_camera_counts_get_their_own_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("rerun")
    root = tmp_path / "two"
    root.mkdir()
    assert write_viewer_files(root, 2) == [FOXGLOVE_LAYOUT, RERUN_BLUEPRINT]
    layout = json.loads((root / FOXGLOVE_LAYOUT).read_text())
    assert layout == foxglove_layout(["cam0", "cam1"])
    assert sorted(p for p in layout["configById"] if p.startswith("Image!")) == [
        "Image!cam0",
        "Image!cam1",
    ]
    made = (root / RERUN_BLUEPRINT).read_bytes()
    assert write_viewer_files(root, 2) == [FOXGLOVE_LAYOUT, RERUN_BLUEPRINT]
    assert (root / RERUN_BLUEPRINT).read_bytes() == made  # kept, not made again

    def no_rerun(cameras):  # as without rerun-sdk
        raise ImportError("rerun")

    monkeypatch.setattr(viewer_files, "make_blueprint", no_rerun)
    bare = tmp_path / "bare"
    bare.mkdir()
    assert write_viewer_files(bare, 3) == [FOXGLOVE_LAYOUT]


def test_the_shipped_files_are_written_byte_for_byte(tmp_path: Path) -> None:
    assert write_viewer_files(tmp_path, 4) == [FOXGLOVE_LAYOUT, RERUN_BLUEPRINT]
    for name in (FOXGLOVE_LAYOUT, RERUN_BLUEPRINT):
        assert (tmp_path / name).read_bytes() == (DOCS / name).read_bytes()
