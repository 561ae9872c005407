"""Protobuf messages of an episode file, built from an :class:`Episode` and read back.

The ``warehouse_stl`` messages (task, layout, certificate, states), the Foxglove ones (the
scene with obstacles as extruded footprints and zones as flat faces, camera transforms and
calibrations, poses), and the conversions a reader needs from messages back to the model.
Serialised deterministically, these are the bytes of every episode file.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from numpy.typing import ArrayLike

from schemas import clouds, mesh, stl
from schemas.certify import Certificate
from schemas.episode_model import (
    _NS,
    FORMAT_VERSION,
    METADATA_KEYS,
    WORLD_FRAME,
    Camera,
    Episode,
    FloatArray,
)
from schemas.geometry import Region, Shape, _as_vertices
from schemas.proto import warehouse_stl_pb2 as pb


def _yaw_quaternion(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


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


def _color(rgba: Iterable[float]) -> Color:
    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a)


def _points3(vertices: FloatArray) -> list[Point3]:
    return [Point3(x=x, y=y, z=z) for x, y, z in vertices.tolist()]


def _triangles(
    vertices: FloatArray, tris: list[mesh.Triangle], rgba: Iterable[float]
) -> TriangleListPrimitive:
    return TriangleListPrimitive(
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        points=_points3(vertices),
        color=_color(rgba),
        indices=[i for tri in tris for i in tri],
    )


def _prism(polygon: FloatArray, height: float, rgba: Iterable[float]) -> TriangleListPrimitive:
    """An extruded footprint: side walls and a top cap, as an indexed triangle list."""
    return _triangles(*mesh.prism(polygon, height), rgba)


def _flat(polygon: FloatArray, z: float, rgba: Iterable[float]) -> TriangleListPrimitive:
    return _triangles(*mesh.flat(polygon, z), rgba)


def _outline(polygon: FloatArray, z: float, rgba: Iterable[float]) -> LinePrimitive:
    return LinePrimitive(
        type=LinePrimitive.Type.LINE_LOOP,
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        thickness=0.05,
        scale_invariant=False,
        points=_points3(mesh.outline(polygon, z)),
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


def _point_list(points: Iterable[pb.Point2]) -> tuple[tuple[float, float], ...]:
    return tuple((p.x, p.y) for p in points)


def region_from_message(msg: pb.Region) -> Region:
    """The :class:`~schemas.geometry.Region` a ``warehouse_stl.Region`` message describes.

    Every stored field is taken as it is (a region survives a write and a read exactly).

    Raises:
        ValueError: An unknown shape, or a polygon without three finite vertices.
    """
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
        vertices=_as_vertices(_point_list(msg.polygon)) if shape is Shape.POLYGON else (),
        color=(c.r, c.g, c.b, c.a),
    )
