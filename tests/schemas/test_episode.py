"""Episode files: round trip, the MCAP contract of docs/format.md, integrity and atomicity."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from google.protobuf import descriptor_pool, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter

from schemas import episode as episode_module
from schemas import episode_messages, episode_model, stl
from schemas.certify import certify
from schemas.episode import (
    METADATA_KEYS,
    Camera,
    CorruptEpisodeError,
    EncodedImage,
    Episode,
    StreamFrame,
    check_index,
    read_episode,
    read_metadata,
    read_summary,
    write_episode,
)
from schemas.geometry import Arena, Obstacle, Region
from tests.helpers import fuzz_kit

HORIZON = 12
STRIDE = 4


def _image(rng: np.random.Generator, fmt: str, h: int = 24, w: int = 32) -> bytes:
    pixels = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    ok, data = cv2.imencode(".png" if fmt == "png" else ".jpg", pixels)
    assert ok
    return data.tobytes()


def _look_down(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """A camera above (x, y) looking straight down, image x axis along ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    pose = np.eye(4)
    # columns: camera x (right), y (down in the image), z (forward = world down)
    pose[:3, 0] = (c, s, 0.0)
    pose[:3, 1] = (s, -c, 0.0)
    pose[:3, 2] = (0.0, 0.0, -1.0)
    pose[:3, 3] = (x, y, z)
    return pose


def make_episode(seed: int = 0, horizon: int = HORIZON, stream: bool = True) -> Episode:
    """A hand-made episode: three regions, two obstacles, three cameras, an expert line."""
    rng = np.random.default_rng(seed)
    regions = [
        Region.circle("A", (-4.0, 0.0), 1.0),
        Region.rect("B", (4.0, 0.0), (2.0, 1.5)),
        Region.polygon(
            "C", [(0.0, 4.0), (2.0, 4.0), (2.0, 6.0), (1.0, 5.0), (0.0, 6.0)], (0.0, 0.8, 0.2, 1.0)
        ),
    ]
    obstacles = [
        Obstacle.box("rack", (0.0, -4.0), (6.0, 1.0), 2.5, yaw=0.3),
        Obstacle("wall", ((-9.0, 8.0), (-5.0, 8.0), (-5.0, 9.0), (-7.0, 8.5), (-9.0, 9.0)), 1.0),
    ]
    xs = np.linspace(-4.0, 4.0, horizon + 1)
    traj = np.stack([xs, 0.1 * np.sin(xs), np.full_like(xs, 0.1)], axis=-1)
    traj[:, 2] = np.arctan2(np.gradient(traj[:, 1]), np.gradient(xs))
    formula = str(
        stl.parse(
            f"F[0,2](agent in A) and F[{horizon - 2},{horizon}](agent in B)",
            regions=None,
            horizon=horizon,
        )
    )
    arena = Arena()
    cert = certify(
        traj,
        formula,
        regions,
        obstacles,
        arena,
        d_max=1.5,
        dpsi_max=0.6,
        robot_radius=0.3,
        planner="test",
        plan_time_s=0.25,
    )
    k = np.array([[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]])
    cameras = [
        Camera(
            name=f"cam{i}",
            width=32,
            height=24,
            K=k,
            world_from_camera=_look_down(-5.0 + 5.0 * i, 0.5 * i, 8.0, 0.4 * i - 0.3),
        )
        for i in range(3)
    ]
    fmts = {"cam0": "png", "cam1": "jpeg", "cam2": "png"}
    images = {c.name: EncodedImage(_image(rng, fmts[c.name]), fmts[c.name]) for c in cameras}
    frames = [
        StreamFrame(t=t, camera=c.name, data=_image(rng, fmts[c.name]), format=fmts[c.name])
        for t in range(STRIDE, horizon + 1, STRIDE)
        for c in cameras
    ]
    steps = np.hypot(*np.diff(traj[:, :2], axis=0).T)
    return Episode(
        episode_id="val_000042",
        split="val",
        subset="only-AND",
        layout_family="id",
        layout_id="id-0007",
        template_id="and_FF_01",
        formula=formula,
        seed=1234 + seed,
        generator_version="0.1.0",
        config_hash="c0ffee",
        horizon=horizon,
        dt=1.0,
        start_pose=tuple(traj[0]),
        d_max=1.5,
        dpsi_max=0.6,
        robot_radius=0.3,
        arena=arena,
        obstacles=obstacles,
        regions=regions,
        cameras=cameras,
        images=images,
        stream=frames if stream else [],
        frame_stride=STRIDE,
        trajectory=traj,
        v=np.append(steps, 0.0),
        w=np.append(np.diff(traj[:, 2]), 0.0),
        certificate=cert,
    )


@pytest.fixture(scope="module")
def episode() -> Episode:
    return make_episode()


@pytest.fixture
def written(tmp_path: Path, episode: Episode) -> Path:
    path = tmp_path / "val_000042.mcap"
    write_episode(path, episode)
    return path


def _classes_from_embedded_schemas(path: Path) -> dict[str, type]:
    """Message classes built only from the FileDescriptorSets inside the file."""
    classes: dict[str, type] = {}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    for schema in summary.schemas.values():
        assert schema.encoding == "protobuf"
        pool = descriptor_pool.DescriptorPool()
        for fd in FileDescriptorSet.FromString(schema.data).file:
            pool.Add(fd)
        classes[schema.name] = message_factory.GetMessageClass(
            pool.FindMessageTypeByName(schema.name)
        )
    return classes


def _decoded(path: Path) -> dict[str, list[tuple[int, object]]]:
    classes = _classes_from_embedded_schemas(path)
    out: dict[str, list[tuple[int, object]]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert channel.message_encoding == "protobuf"
            msg = classes[schema.name].FromString(message.data)
            out.setdefault(channel.topic, []).append((message.log_time, msg))
    return out


# --------------------------------------------------------------------------- round trip


def test_round_trip_is_exact(written: Path, episode: Episode) -> None:
    back = read_episode(written)
    assert back == episode
    for f in dataclasses.fields(Episode):
        a, b = getattr(back, f.name), getattr(episode, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == np.float64 and np.array_equal(a, b), f.name
        else:
            assert a == b, f.name
    assert back.certificate == episode.certificate
    assert [c.rotation_xyzw for c in back.cameras] == [c.rotation_xyzw for c in episode.cameras]
    assert back.images["cam1"].format == "jpeg"
    assert len(back.stream) == 3 * (HORIZON // STRIDE)


def test_equality_sees_a_one_ulp_change(episode: Episode) -> None:
    traj = episode.trajectory.copy()
    traj[5, 1] = np.nextafter(traj[5, 1], np.inf)
    other = dataclasses.replace(episode, trajectory=traj)
    assert other != episode
    assert dataclasses.replace(episode) == episode


def test_read_without_stream_leaves_the_stream_out(written: Path, episode: Episode) -> None:
    back = read_episode(written, stream=False)
    assert back.stream == []
    assert back == dataclasses.replace(episode, stream=[])


def test_a_geometry_only_episode_round_trips_without_images(
    tmp_path: Path, episode: Episode
) -> None:
    geometry = dataclasses.replace(episode, images={}, stream=[])
    assert geometry.geometry_only and not episode.geometry_only
    path = tmp_path / "val_000042.mcap"
    write_episode(path, geometry)
    back = read_episode(path)
    assert back == geometry and back.images == {} and back.cameras == episode.cameras
    with open(path, "rb") as f:
        assert not any(t.endswith("/image") for t in read_summary(f).channels)
    check_index(path)


def test_a_geometry_only_episode_has_all_images_or_none(episode: Episode) -> None:
    with pytest.raises(ValueError, match="one image per camera"):
        dataclasses.replace(episode, images={"cam0": episode.images["cam0"]}, stream=[])
    with pytest.raises(ValueError, match="geometry-only episode .* has no stream"):
        dataclasses.replace(episode, images={})


def test_read_metadata(written: Path, episode: Episode) -> None:
    meta = read_metadata(written)
    assert list(meta) == list(METADATA_KEYS)
    assert all(isinstance(v, str) for v in meta.values())
    assert meta["format_version"] == "4"
    assert meta["episode_id"] == "val_000042"
    assert meta["formula"] == episode.formula
    assert int(meta["seed"]) == episode.seed and int(meta["horizon"]) == HORIZON
    assert float(meta["dt"]) == episode.dt


def test_camera_pose_is_normalised_to_its_quaternion() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        pose = np.eye(4)
        pose[:3, :3] = episode_model._rotation_from_quaternion(tuple(q))
        pose[:3, 3] = rng.normal(size=3)
        cam = Camera(name="c", width=4, height=3, K=np.eye(3), world_from_camera=pose)
        assert np.allclose(cam.world_from_camera, pose, atol=1e-12)
        again = Camera(
            name="c",
            width=4,
            height=3,
            K=np.eye(3),
            world_from_camera=cam.world_from_camera,
            rotation_xyzw=cam.rotation_xyzw,
        )
        assert again == cam


# --------------------------------------------------------------------------- file contract


def test_topics_types_and_log_times(written: Path, episode: Episode) -> None:
    with open(written, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    expected = {
        "/task": "warehouse_stl.v1.Task",
        "/map": "warehouse_stl.v1.Layout",
        "/map/scene": "foxglove.SceneUpdate",
        "/tf_static": "foxglove.FrameTransforms",
        "/expert/trajectory": "foxglove.PosesInFrame",
        "/expert/state": "warehouse_stl.v1.EgoState",
        "/tf": "foxglove.FrameTransform",
        "/expert/certificate": "warehouse_stl.v1.Certificate",
        "/map/obstacles": "foxglove.PointCloud",
        "/map/zones": "foxglove.PointCloud",
        "/expert/path": "foxglove.PointCloud",
        "/robot/footprint": "foxglove.PointCloud",
    }
    for cam in ("cam0", "cam1", "cam2"):
        expected[f"/cameras/{cam}/calibration"] = "foxglove.CameraCalibration"
        expected[f"/cameras/{cam}/image"] = "foxglove.CompressedImage"
    assert types == expected
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert all(c.message_index_offsets for c in summary.chunk_indexes)
    assert summary.statistics is not None and summary.statistics.message_count > 0

    msgs = _decoded(written)
    for topic in (
        "/task",
        "/map",
        "/map/scene",
        "/tf_static",
        "/expert/trajectory",
        "/expert/certificate",
        "/cameras/cam0/calibration",
        "/map/obstacles",
        "/map/zones",
        "/expert/path",
    ):
        assert [t for t, _ in msgs[topic]] == [0], topic
    ns = [t * 1_000_000_000 for t in range(HORIZON + 1)]
    assert [t for t, _ in msgs["/expert/state"]] == ns
    assert [t for t, _ in msgs["/tf"]] == ns
    assert [t for t, _ in msgs["/robot/footprint"]] == ns
    image_times = [t for t, _ in msgs["/cameras/cam1/image"]]
    assert image_times == [0] + [t * 1_000_000_000 for t in range(STRIDE, HORIZON + 1, STRIDE)]


def test_decodes_from_embedded_schemas_alone(written: Path, episode: Episode) -> None:
    msgs = _decoded(written)
    task = msgs["/task"][0][1]
    assert type(task).__module__ != "schemas.proto.warehouse_stl_pb2"
    assert task.formula == episode.formula and task.horizon == HORIZON
    assert (task.start_pose.x, task.start_pose.y, task.start_pose.yaw) == episode.start_pose
    tokens = stl.structural_tokens(stl.parse(episode.formula, regions=None))
    assert [(n.op, n.a, n.b, n.region, n.depth, n.arity) for n in task.nodes] == [
        (t.op, t.a, t.b, t.region, t.depth, t.arity) for t in tokens
    ]
    layout = msgs["/map"][0][1]
    assert layout.layout_id == "id-0007" and layout.family == "id"
    assert [r.name for r in layout.regions] == ["A", "B", "C"]
    circle = layout.regions[0]
    assert circle.shape == 1 and circle.radius == 1.0 and len(circle.polygon) >= 32
    assert layout.regions[1].shape == 2 and (
        layout.regions[1].size.x,
        layout.regions[1].size.y,
    ) == (
        2.0,
        1.5,
    )
    assert [len(o.polygon) for o in layout.obstacles] == [4, 5]
    states = [m for _, m in msgs["/expert/state"]]
    assert [s.t for s in states] == list(range(HORIZON + 1))
    assert np.array_equal([[s.x, s.y, s.yaw] for s in states], episode.trajectory)
    assert np.array_equal([s.v for s in states], episode.v)
    cert = msgs["/expert/certificate"][0][1]
    assert cert.robustness == episode.certificate.robustness
    assert cert.planner == "test" and cert.stl_ok == episode.certificate.stl_ok


def test_frames_and_transforms(written: Path, episode: Episode) -> None:
    msgs = _decoded(written)
    tfs = msgs["/tf_static"][0][1].transforms
    assert [t.child_frame_id for t in tfs] == ["cam0", "cam1", "cam2"]
    point_in_camera = np.array([0.3, -0.2, 5.0])
    for tf, cam in zip(tfs, episode.cameras, strict=True):
        assert tf.parent_frame_id == "world"
        q = (tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w)
        r = episode_model._rotation_from_quaternion(q)
        t = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
        # FrameTransform gives the child's pose in the parent: p_world = R p_camera + t
        expected = cam.world_from_camera @ np.append(point_in_camera, 1.0)
        assert np.allclose(r @ point_in_camera + t, expected[:3], atol=1e-12)
        # the optical axis points down at the floor
        assert (r @ [0.0, 0.0, 1.0])[2] < -0.99
    for cam in episode.cameras:
        calib = msgs[f"/cameras/{cam.name}/calibration"][0][1]
        assert calib.frame_id == cam.name
        assert (calib.width, calib.height, calib.distortion_model) == (32, 24, "plumb_bob")
        assert np.array_equal(np.reshape(calib.K, (3, 3)), cam.K)
        assert np.array_equal(np.reshape(calib.R, (3, 3)), np.eye(3))
        p = np.reshape(calib.P, (3, 4))
        assert np.array_equal(p[:, :3], cam.K) and not p[:, 3].any()
        assert list(calib.D) == [0.0] * 5
        images = msgs[f"/cameras/{cam.name}/image"]
        assert all(m.frame_id == cam.name for _, m in images)
        assert images[0][1].data == episode.images[cam.name].data
        assert images[0][1].format == episode.images[cam.name].format
    tf = [m for _, m in msgs["/tf"]]
    assert {(m.parent_frame_id, m.child_frame_id) for m in tf} == {("world", "base_link")}
    yaw5 = episode.trajectory[5, 2]
    assert math.isclose(2 * math.atan2(tf[5].rotation.z, tf[5].rotation.w), yaw5, abs_tol=1e-12)
    assert tf[5].timestamp.seconds == 5
    poses = msgs["/expert/trajectory"][0][1]
    assert poses.frame_id == "world" and len(poses.poses) == HORIZON + 1
    assert poses.poses[3].position.x == episode.trajectory[3, 0]


def test_scene_has_extruded_obstacles_and_flat_regions(written: Path, episode: Episode) -> None:
    scene = _decoded(written)["/map/scene"][0][1]
    by_id = {e.id: e for e in scene.entities}
    assert {"obstacle/000", "obstacle/001", "region/A", "region/B", "region/C"} <= set(by_id)
    assert all(e.frame_id == "world" for e in scene.entities)
    for i, ob in enumerate(episode.obstacles):
        tri = by_id[f"obstacle/{i:03d}"].triangles[0]
        z = {round(p.z, 9) for p in tri.points}
        assert z == {0.0, ob.height}
        n = len(ob.vertices)
        # n side quads (2 triangles each) and an (n - 2)-triangle cap
        assert len(tri.indices) == 3 * (2 * n + n - 2)
        assert max(tri.indices) < len(tri.points)
    for region in episode.regions:
        tri = by_id[f"region/{region.name}"].triangles[0]
        assert max(p.z for p in tri.points) < 0.05
        assert (tri.color.r, tri.color.g, tri.color.b) == region.color[:3]
        # the triangles cover exactly the region's area (the concave C included)
        pts = np.array([(p.x, p.y) for p in tri.points])
        idx = np.reshape(tri.indices, (-1, 3))
        a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
        u, v = b - a, c - a
        area = 0.5 * np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]).sum()
        poly = region.as_polygon()
        x, y = poly[:, 0], poly[:, 1]
        expected = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        assert math.isclose(area, expected, rel_tol=1e-9)


def _rerun() -> str:
    candidate = Path(sys.executable).with_name("rerun")
    found = str(candidate) if candidate.exists() else shutil.which("rerun")
    if not found:
        pytest.skip("the rerun CLI is not installed")
    return found


def test_rerun_converts_and_checks_the_file(written: Path, tmp_path: Path) -> None:
    rerun = _rerun()
    out = tmp_path / "episode.rrd"
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    run = subprocess.run(
        [rerun, "mcap", "convert", str(written), "-o", str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert out.stat().st_size > 10_000
    check = subprocess.run(
        [rerun, "mcap", "check", str(written)], capture_output=True, text=True, env=env, timeout=120
    )
    assert check.returncode == 0, check.stderr
    rows = [line.split() for line in check.stdout.splitlines()]
    statuses = {row[-2]: row[0] for row in rows if len(row) >= 5 and row[-2].startswith("/")}
    assert "/expert/state" in statuses and set(statuses.values()) == {"ok"}, check.stdout
    verify = subprocess.run(
        [rerun, "rrd", "verify", str(out)], capture_output=True, text=True, env=env, timeout=120
    )
    assert verify.returncode == 0, verify.stderr
    # Rerun's importer draws the viewers' clouds natively, as points in 3-D.
    printed = subprocess.run(
        [rerun, "rrd", "print", str(out)], capture_output=True, text=True, env=env, timeout=120
    )
    assert printed.returncode == 0, printed.stderr
    columns = {}
    for line in printed.stdout.splitlines():
        if " - data columns: [" in line:
            entity, cols = line.split(" - ", 1)[1].split(" - data columns: [")
            columns.setdefault(entity, set()).update(cols.rstrip("]").split())
    for topic in ("/map/obstacles", "/map/zones", "/expert/path", "/robot/footprint"):
        assert {"Points3D:positions", "Points3D:colors"} <= columns[topic], topic


# --------------------------------------------------------------------------- integrity


@pytest.fixture(scope="module")
def small_file(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("small") / "small.mcap"
    write_episode(path, make_episode(seed=1, horizon=8))
    return path.read_bytes()


def _damaged(tmp_path: Path, data: bytes) -> Path:
    path = tmp_path / "damaged.mcap"
    path.write_bytes(data)
    return path


def test_truncated_files_are_corrupt(tmp_path: Path, small_file: bytes) -> None:
    n = len(small_file)
    for cut in sorted({0, 1, 7, 8, 40, n // 3, n // 2, n - 100, n - 38, n - 9, n - 1}):
        path = _damaged(tmp_path, small_file[:cut])
        for read in (read_episode, lambda p: read_episode(p, stream=False), read_metadata):
            with pytest.raises(CorruptEpisodeError) as err:
                read(path)
            assert str(path) in str(err.value)


def test_summary_equals_what_the_mcap_reader_parses(tmp_path: Path, episode: Episode) -> None:
    path = tmp_path / "ep.mcap"
    write_episode(path, episode)
    with open(path, "rb") as f:
        got = read_summary(f)
        f.seek(0)
        reader = make_reader(f)
        want = reader.get_summary()
        metadata = [dict(m.metadata) for m in reader.iter_metadata() if m.name == "episode"]
    assert want is not None
    assert got.channels == {c.topic: c.id for c in want.channels.values() if c.schema_id}
    assert list(got.chunks) == list(want.chunk_indexes) and len(got.chunks) > 1
    assert got.metadata == metadata[0] == read_metadata(path)


def test_summary_damage_is_refused(tmp_path: Path, small_file: bytes) -> None:
    n = len(small_file)
    footer = n - 37  # opcode, length, summary start, summary offset start, CRC; end magic
    start = int.from_bytes(small_file[footer + 9 : footer + 17], "little")
    with open(_damaged(tmp_path, small_file), "rb") as f:
        assert read_summary(f).chunks
    # Every byte of the summary section and footer is covered by its CRC (or the magic).
    for pos in range(start, n, max(1, (n - start) // 97)):
        data = bytearray(small_file)
        data[pos] ^= 0x01
        with open(_damaged(tmp_path, bytes(data)), "rb") as f, pytest.raises(ValueError):
            read_summary(f)
    # A metadata record that is not one (the index is intact, the record damaged).
    with open(_damaged(tmp_path, small_file), "rb") as f:
        reader = make_reader(f)
        index = next(i for i in reader.get_summary().metadata_indexes if i.name == "episode")
    data = bytearray(small_file)
    data[index.offset] = 0x03
    with open(_damaged(tmp_path, bytes(data)), "rb") as f, pytest.raises(ValueError, match="meta"):
        read_summary(f)


def test_every_flipped_byte_is_detected(tmp_path: Path, small_file: bytes) -> None:
    n = len(small_file)
    rng = np.random.default_rng(2024)
    positions = set(range(16)) | set(range(n - 80, n)) | set(rng.integers(0, n, 250).tolist())
    for pos in sorted(positions):
        data = bytearray(small_file)
        data[pos] ^= 0x10
        path = _damaged(tmp_path, bytes(data))
        with pytest.raises(CorruptEpisodeError):
            read_episode(path)


def test_flip_inside_a_chunk_is_caught_by_its_crc(tmp_path: Path, small_file: bytes) -> None:
    path = _damaged(tmp_path, small_file)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    first = min(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(small_file)
    data[first.chunk_start_offset + first.chunk_length - 5] ^= 0x01  # inside the zstd data
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptEpisodeError):
        read_episode(path, stream=False)


def test_stream_chunks_are_skipped_without_stream(tmp_path: Path, small_file: bytes) -> None:
    path = _damaged(tmp_path, small_file)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    images = {c.id for c in summary.channels.values() if c.topic.endswith("/image")}
    stream_chunks = [
        c
        for c in summary.chunk_indexes
        if set(c.message_index_offsets) <= images and c.message_start_time > 0
    ]
    assert stream_chunks, "stream images must have chunks of their own"
    chunk = stream_chunks[0]
    data = bytearray(small_file)
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    # The data section's CRC (which also covers the metadata record) is always checked.
    for stream in (True, False):
        with pytest.raises(CorruptEpisodeError, match="data section CRC"):
            read_episode(path, stream=stream)
    # With that CRC recomputed only the chunk's own CRC tells: the chunk is not even
    # decompressed without the stream.
    path.write_bytes(fuzz_kit.fix_crcs(bytes(data)))
    assert read_episode(path, stream=False).stream == []
    with pytest.raises(CorruptEpisodeError, match="crc|CRC"):
        read_episode(path)


def _rewrite(src: Path, dst: Path, drop_topic: str) -> None:
    """Copy an episode file record by record, leaving one topic out."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        messages = list(reader.iter_messages())
    with open(dst, "wb") as out:
        writer = McapWriter(out, enable_data_crcs=True)
        writer.start()
        for name, values in metadata:
            writer.add_metadata(name, values)
        schemas, channels = {}, {}
        for schema, channel, message in messages:
            if channel.topic == drop_topic:
                continue
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id]
                )
            writer.add_message(
                channels[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
        writer.finish()


def test_copy_without_dropping_reads_back(written: Path, tmp_path: Path, episode: Episode) -> None:
    copy = tmp_path / "copy.mcap"
    _rewrite(written, copy, drop_topic="")
    assert read_episode(copy) == episode


@pytest.mark.parametrize(
    "topic",
    [
        "/task",
        "/map",
        "/map/scene",
        "/tf_static",
        "/expert/trajectory",
        "/expert/state",
        "/tf",
        "/expert/certificate",
        "/cameras/cam1/calibration",
        "/cameras/cam2/image",
        "/map/obstacles",
        "/map/zones",
        "/expert/path",
        "/robot/footprint",
    ],
)
def test_missing_topics_are_corrupt(written: Path, tmp_path: Path, topic: str) -> None:
    broken = tmp_path / "broken.mcap"
    _rewrite(written, broken, drop_topic=topic)
    with pytest.raises(CorruptEpisodeError, match=f"missing topic {re.escape(topic)}$"):
        read_episode(broken)


def test_wrong_format_version_is_refused(
    tmp_path: Path, episode: Episode, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "future.mcap"
    future = episode_module.FORMAT_VERSION + 1
    monkeypatch.setattr(episode_messages, "FORMAT_VERSION", future)  # what the writer stamps
    write_episode(path, episode)
    monkeypatch.undo()
    for read in (read_episode, read_metadata):
        with pytest.raises(CorruptEpisodeError, match=f"format_version '{future}'"):
            read(path)


def test_a_file_that_is_not_mcap(tmp_path: Path) -> None:
    path = _damaged(tmp_path, b"hello, this is not an episode file at all" * 4)
    with pytest.raises(CorruptEpisodeError, match="magic"):
        read_episode(path)
    with pytest.raises(FileNotFoundError):
        read_episode(tmp_path / "absent.mcap")


# --------------------------------------------------------------------------- forged indexes

# Chunk index fields a reader takes sizes and offsets from, forged with every CRC recomputed.
_FORGED_CHUNK_INDEX = [
    (name, value)
    for name in ("uncompressed_size", "compressed_size", "chunk_length", "chunk_start_offset")
    for value in (1 << 40, 1 << 62)
] + [("message_index_length", 1 << 40), ("message_index_offsets[0].offset", 1 << 62)]


def _forged(small_file: bytes, name: str, value: int, record: str = "chunk_index[0]") -> bytes:
    field = next(f for f in fuzz_kit.int_fields(small_file) if f.name == f"{record}.{name}")
    return fuzz_kit.forge(small_file, field, value)


@pytest.mark.parametrize(("name", "value"), _FORGED_CHUNK_INDEX)
def test_forged_chunk_index_sizes_are_corrupt(
    tmp_path: Path, small_file: bytes, name: str, value: int
) -> None:
    path = _damaged(tmp_path, _forged(small_file, name, value))
    for read in (read_episode, lambda p: read_episode(p, stream=False), read_metadata, check_index):
        with pytest.raises(CorruptEpisodeError, match="chunk") as err:
            read(path)
        assert str(path) in str(err.value)


@pytest.mark.parametrize(
    ("record", "name"),
    [
        ("chunk[0]", "records_length"),
        ("chunk[0]", "compression.length"),
        ("chunk[0]", "uncompressed_size"),
        ("metadata_index[0]", "offset"),
        ("metadata_index[0]", "record_length"),
    ],
)
def test_forged_record_lengths_are_corrupt(
    tmp_path: Path, small_file: bytes, record: str, name: str
) -> None:
    for value in (0, 1 << 32, 1 << 40, 1 << 62):
        path = _damaged(tmp_path, _forged(small_file, name, value, record))
        with pytest.raises(CorruptEpisodeError):
            read_episode(path, stream=False)


def test_check_index_finds_forged_message_indexes_and_statistics(
    tmp_path: Path, small_file: bytes
) -> None:
    """What read_episode never follows (message indexes, statistics) the index check does."""
    check_index(_damaged(tmp_path, small_file))
    forged = [
        ("message_index[0]", "records_bytes", 0),
        ("message_index[1]", "[0].offset", 1 << 40),
        ("message_index[2]", "[0].log_time", 12345),
        ("statistics[0]", "message_count", 3),
        ("statistics[0]", "chunk_count", 99),
        ("chunk_index[0]", "message_index_offsets[0].channel", 77),
        ("summary_offset[0]", "group_start", 8),
    ]
    for record, name, value in forged:
        key = f"{record}.{name}" if not name.startswith("[") else f"{record}{name}"
        field = next(f for f in fuzz_kit.int_fields(small_file) if f.name == key)
        path = _damaged(tmp_path, fuzz_kit.forge(small_file, field, value))
        read_episode(path)  # the episode itself still reads: only its indexes are wrong
        with pytest.raises(CorruptEpisodeError, match=str(path)):
            check_index(path)


@pytest.mark.parametrize("horizon", ["1000000000000", "-1", "x"])
def test_a_bad_horizon_in_the_metadata_is_corrupt_not_a_memory_error(
    tmp_path: Path, small_file: bytes, horizon: str
) -> None:
    forged = fuzz_kit.rewrite_metadata(small_file, lambda meta: {**meta, "horizon": horizon})
    path = _damaged(tmp_path, forged)
    assert read_metadata(path)["horizon"] == horizon  # every CRC and index holds
    with pytest.raises(CorruptEpisodeError):
        read_episode(path)


# --------------------------------------------------------------------------- writing


def test_same_episode_gives_the_same_bytes(tmp_path: Path, episode: Episode) -> None:
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    write_episode(a, episode)
    write_episode(b, make_episode())
    write_episode(c, read_episode(a))
    assert a.read_bytes() == b.read_bytes() == c.read_bytes()
    write_episode(c, make_episode(seed=5))
    assert c.read_bytes() != a.read_bytes()


def test_write_leaves_no_temporary_files(tmp_path: Path, episode: Episode) -> None:
    path = tmp_path / "ep.mcap"
    write_episode(path, episode)
    write_episode(path, episode)  # overwriting works too
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.mcap"]


def test_interrupted_write_leaves_nothing_behind(
    tmp_path: Path, episode: Episode, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = {"n": 0}
    original = McapWriter.add_message

    def failing(self: McapWriter, *args: object, **kwargs: object) -> None:
        calls["n"] += 1
        if calls["n"] == 20:
            raise OSError("disk full")
        original(self, *args, **kwargs)  # type: ignore[arg-type]

    path = tmp_path / "ep.mcap"
    monkeypatch.setattr(McapWriter, "add_message", failing)
    with pytest.raises(OSError, match="disk full"):
        write_episode(path, episode)
    assert list(tmp_path.iterdir()) == []
    # an existing file survives a failed overwrite untouched
    monkeypatch.undo()
    write_episode(path, episode)
    before = path.read_bytes()
    calls["n"] = 0
    monkeypatch.setattr(McapWriter, "add_message", failing)
    with pytest.raises(OSError, match="disk full"):
        write_episode(path, make_episode(seed=3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.mcap"]
    assert path.read_bytes() == before


def test_missing_folder_is_a_clear_error(tmp_path: Path, episode: Episode) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write_episode(tmp_path / "nope" / "ep.mcap", episode)


# --------------------------------------------------------------------------- bad input


def test_non_canonical_formula_is_refused_at_write(tmp_path: Path, episode: Episode) -> None:
    ep = dataclasses.replace(episode, formula=episode.formula.replace(" and ", " AND "))
    with pytest.raises(ValueError, match="canonical"):
        write_episode(tmp_path / "ep.mcap", ep)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"split": "training"}, "split"),
        ({"subset": "only-NOT"}, "subset"),
        ({"horizon": 0}, "horizon"),
        ({"dt": -1.0}, "dt"),
        ({"d_max": float("nan")}, "d_max"),
        ({"frame_stride": 0}, "frame_stride"),
        ({"trajectory": np.zeros((5, 3))}, "trajectory"),
        ({"v": np.zeros(HORIZON)}, "v must"),
        ({"start_pose": (9.0, 9.0, 0.0)}, "start pose"),
        ({"images": {}}, "geometry-only episode .* has no stream"),
        ({"episode_id": "a/b"}, "episode_id"),
    ],
)
def test_bad_episode_fields(episode: Episode, change: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(episode, **change)


def test_bad_stream_frames(episode: Episode) -> None:
    frames = list(episode.stream)
    with pytest.raises(ValueError, match="sorted"):
        dataclasses.replace(episode, stream=frames[::-1])
    with pytest.raises(ValueError, match="unknown camera"):
        dataclasses.replace(episode, stream=[dataclasses.replace(frames[0], camera="cam9")])
    with pytest.raises(ValueError, match="multiple of frame_stride"):
        dataclasses.replace(episode, stream=[dataclasses.replace(frames[0], t=3)])
    with pytest.raises(ValueError, match="not a jpeg file"):
        StreamFrame(t=4, camera="cam0", data=episode.images["cam0"].data, format="jpeg")
    with pytest.raises(ValueError, match="format must be one of"):
        EncodedImage(data=episode.images["cam0"].data, format="bmp")


def test_bad_cameras() -> None:
    k = np.array([[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="camera name"):
        Camera(name="cam 0", width=4, height=3, K=k, world_from_camera=np.eye(4))
    with pytest.raises(ValueError, match="reserved"):
        Camera(name="world", width=4, height=3, K=k, world_from_camera=np.eye(4))
    with pytest.raises(ValueError, match="width"):
        Camera(name="c", width=0, height=3, K=k, world_from_camera=np.eye(4))
    with pytest.raises(ValueError, match="pinhole"):
        Camera(name="c", width=4, height=3, K=np.ones((3, 3)), world_from_camera=np.eye(4))
    skewed = np.eye(4)
    skewed[0, 1] = 0.5
    with pytest.raises(ValueError, match="rigid"):
        Camera(name="c", width=4, height=3, K=k, world_from_camera=skewed)
    with pytest.raises(ValueError, match="disagrees"):
        Camera(
            name="c",
            width=4,
            height=3,
            K=k,
            world_from_camera=np.eye(4),
            rotation_xyzw=(1.0, 0.0, 0.0, 0.0),
        )


def test_error_names_the_file_and_survives_pickling(tmp_path: Path) -> None:
    import pickle

    path = _damaged(tmp_path, b"\x89MCAP0\r\n")
    with pytest.raises(CorruptEpisodeError) as err:
        read_episode(path)
    again = pickle.loads(pickle.dumps(err.value))
    assert isinstance(again, CorruptEpisodeError)
    assert again.path == str(path) and str(again) == str(err.value)


def test_reading_needs_no_simulator_planner_or_torch() -> None:
    code = (
        "import sys, schemas.episode\n"
        "heavy = [m for m in ('torch', 'pybullet', 'ompl', 'cv2', 'trimesh') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def _decompressed_sizes(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The sizes of the chunks decompressed from now on (in this process)."""
    from schemas import mcap_index

    sizes: list[int] = []
    real = mcap_index.decompress_chunk

    def spy(data, compression, size, *args, **kwargs):  # type: ignore[no-untyped-def]
        sizes.append(size)
        return real(data, compression, size, *args, **kwargs)

    monkeypatch.setattr(mcap_index, "decompress_chunk", spy)
    return sizes


def test_a_padded_frame_is_refused_from_its_declared_size(
    tmp_path: Path, episode: Episode, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stream JPEG padded with 40 MiB of zeros (every CRC right, a file of a few KiB more)
    once passed every reader, which decompressed and kept it: refused from the chunk index,
    before its chunk is read, by every reader."""
    path = tmp_path / "val_000042.mcap"
    fuzz_kit.write_padded(path, episode, {0: 40 << 20})
    assert path.stat().st_size < 1 << 20
    sizes = _decompressed_sizes(monkeypatch)
    for read in (read_episode, check_index, read_metadata):
        with pytest.raises(CorruptEpisodeError, match=r"declares \d+ bytes for 1 message"):
            read(path)
    assert max(sizes, default=0) < episode_model.MAX_IMAGE_BYTES


def test_a_padded_frame_among_others_is_refused_before_it_is_decoded(
    tmp_path: Path, episode: Episode
) -> None:
    """A frame under its chunk's budget (its chunk holds three) is refused from its message's
    declared length, before protobuf copies it."""
    path = tmp_path / "val_000042.mcap"
    fuzz_kit.write_padded(path, episode, {2: 10 << 20})
    with pytest.raises(CorruptEpisodeError, match=r"/cameras/cam2/image at log time \d+ has"):
        read_episode(path)


def test_the_images_of_a_file_have_a_budget(
    tmp_path: Path, episode: Episode, monkeypatch: pytest.MonkeyPatch
) -> None:
    from schemas import episode_reader

    path = tmp_path / "val_000042.mcap"
    fuzz_kit.write_padded(path, episode, {0: 2 << 20, 3: 2 << 20})
    read_episode(path)  # within the limits
    monkeypatch.setattr(episode_reader, "MAX_FILE_IMAGE_BYTES", 3 << 20)
    with pytest.raises(CorruptEpisodeError, match="chunks holding images declare more than"):
        read_episode(path, stream=False)


def test_the_writer_keeps_within_the_image_limits(
    episode: Episode, monkeypatch: pytest.MonkeyPatch
) -> None:
    big = episode.stream[0].data + bytes(episode_model.MAX_IMAGE_BYTES)
    with pytest.raises(ValueError, match="an image holds at most"):
        StreamFrame(t=STRIDE, camera="cam0", data=big, format="png")
    monkeypatch.setattr(episode_model, "MAX_FILE_IMAGE_BYTES", episode_model.FILE_IMAGE_HEADROOM)
    with pytest.raises(ValueError, match="an episode holds at most 0"):
        dataclasses.replace(episode)


def test_a_corrupt_episode_error_is_made_again_from_its_message() -> None:
    """As a DataLoader re-raises a worker's error: from one message, its last line the error."""
    import pickle

    first = CorruptEpisodeError("train/train_000001.mcap", "chunk CRC: expected 1, got 2")
    text = (
        "Caught CorruptEpisodeError in DataLoader worker process 0.\n"
        "Original Traceback (most recent call last):\n"
        '  File "x.py", line 1, in f\n'
        f"{type(first).__module__}.CorruptEpisodeError: {first}\n"
    )
    again = CorruptEpisodeError(text)
    assert (again.path, again.reason) == (first.path, first.reason)
    assert str(again) == text
    assert (first.path, first.reason) == ("train/train_000001.mcap", "chunk CRC: expected 1, got 2")
    copy = pickle.loads(pickle.dumps(again))
    assert (type(copy), copy.path, copy.reason) == (CorruptEpisodeError, first.path, first.reason)
    plain = CorruptEpisodeError("no class name here")
    assert (plain.path, plain.reason) == ("", "no class name here")
