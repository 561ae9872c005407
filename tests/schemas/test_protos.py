"""The committed protobuf code is what the .proto file generates, and matches docs/format.md."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from schemas.geometry import Shape
from schemas.proto import warehouse_stl_pb2 as pb

ROOT = Path(__file__).resolve().parents[2]
PROTO_DIR = ROOT / "schemas" / "proto"


def _field_names(message: type) -> set[str]:
    return {f.name for f in message.DESCRIPTOR.fields}


def test_regenerating_gives_identical_files(tmp_path: Path) -> None:
    pytest.importorskip("grpc_tools")
    if shutil.which("bash") is None:
        pytest.skip("bash is needed to run scripts/gen_protos.sh")
    env_python = {"PYTHON": sys.executable}
    subprocess.run(
        ["bash", str(ROOT / "scripts" / "gen_protos.sh"), str(tmp_path)],
        check=True,
        env={**_clean_env(), **env_python},
        cwd=ROOT,
    )
    generated = sorted(p.name for p in tmp_path.iterdir())
    committed = sorted(p.name for p in PROTO_DIR.glob("*_pb2.py*"))
    assert generated == committed == ["warehouse_stl_pb2.py", "warehouse_stl_pb2.pyi"]
    for name in generated:
        assert (tmp_path / name).read_bytes() == (PROTO_DIR / name).read_bytes(), name


def _clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k in ("PATH", "HOME", "LANG", "SYSTEMROOT")}


def test_one_file_without_imports_in_the_v1_package() -> None:
    file = pb.DESCRIPTOR
    assert file.package == "warehouse_stl.v1"
    assert file.name == "warehouse_stl.proto"
    assert list(file.dependencies) == []
    for name in ("Task", "Layout", "EgoState", "Certificate"):
        assert file.message_types_by_name[name].full_name == f"warehouse_stl.v1.{name}"


def test_messages_have_the_fields_of_design_section_4() -> None:
    assert _field_names(pb.Task) == {
        "formula",
        "subset",
        "template_id",
        "horizon",
        "dt",
        "start_pose",
        "d_max",
        "dpsi_max",
        "robot_radius",
        "nodes",
    }
    assert _field_names(pb.Layout) == {"layout_id", "family", "arena", "obstacles", "regions"}
    assert _field_names(pb.EgoState) == {"t", "x", "y", "yaw", "v", "w"}
    assert _field_names(pb.Certificate) == {
        "robustness",
        "min_clearance",
        "max_step",
        "max_turn",
        "stl_ok",
        "collision_free",
        "feasible",
        "planner",
        "plan_time_s",
    }
    assert _field_names(pb.Pose2D) == {"x", "y", "yaw"}
    assert _field_names(pb.Arena) == {"x_min", "x_max", "y_min", "y_max"}
    assert _field_names(pb.Obstacle) == {"kind", "polygon", "height"}
    assert _field_names(pb.Region) == {
        "name",
        "shape",
        "polygon",
        "center",
        "radius",
        "size",
        "color",
    }
    assert _field_names(pb.ColorRGBA) == {"r", "g", "b", "a"}
    assert _field_names(pb.StlNode) == {"op", "a", "b", "region", "depth", "arity"}


def test_float_fields_are_doubles_so_values_round_trip_exactly() -> None:
    double = pb.Task.DESCRIPTOR.fields_by_name["dt"].type
    for message in (pb.Pose2D, pb.Point2, pb.Arena, pb.ColorRGBA, pb.EgoState):
        for f in message.DESCRIPTOR.fields:
            if f.name != "t":
                assert f.type == double, f"{message.DESCRIPTOR.name}.{f.name}"
    x = 0.1 + 0.2
    assert pb.Pose2D.FromString(pb.Pose2D(x=x).SerializeToString()).x == x


def test_region_shape_enum_matches_geometry() -> None:
    assert pb.Region.SHAPE_UNSPECIFIED == 0
    for shape in Shape:
        assert pb.Region.Shape.Value(shape.name) == shape.value
    assert set(pb.Region.Shape.keys()) == {"SHAPE_UNSPECIFIED"} | {s.name for s in Shape}


def test_the_proto_header_states_the_current_format_version() -> None:
    from schemas.episode_model import FORMAT_VERSION

    header = []
    for line in (PROTO_DIR / "warehouse_stl.proto").read_text().splitlines():
        if not line.startswith("//"):
            break
        header.append(line)
    text = " ".join(header)
    assert f"format version {FORMAT_VERSION}," in text
    assert "docs/format.md" in text
    assert "DESIGN" not in (PROTO_DIR / "warehouse_stl.proto").read_text()
