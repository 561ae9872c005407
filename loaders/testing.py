"""Small, complete WarehouseSTL episode corpora for tests and benchmarks.

:func:`write_corpus` writes real MCAP episodes with :func:`schemas.episode.write_episode`, plus
their manifest: synthetic but complete, with rack rows and a pillar as obstacles, the four task
regions, ceiling cameras that really project the layout into their images (JPEG or PNG), a
kinematically limited expert trajectory with a real certificate, and optional stream frames.
:func:`damage_static_images` damages one file's t = 0 images in place, for tests of the
loader's error handling. Nothing here is needed to load a corpus.

    from loaders.testing import write_corpus
    root = write_corpus(Path("tiny"), {"train": 8, "val": 2}, seed=0)
    data = EpisodeDataset(root, "train")
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import make_reader

from schemas import stl
from schemas.certify import certify
from schemas.episode import Camera, EncodedImage, Episode, StreamFrame, write_episode
from schemas.geometry import Arena, Obstacle, Region, wrap_angle
from schemas.manifest import FileEntry, Manifest, save_manifest, sha256_file
from schemas.splits import split_spec

__all__ = ["FORMULAS", "damage_static_images", "make_episode", "write_corpus"]

FORMULAS = (
    "F[10,30](agent in A)",
    "G[0,5](agent in B)",
    "F[5,40](agent in C) and F[20,60](agent in D)",
    "F[5,40](agent in A) or G[50,60](agent in B)",
    "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)",
)


def _cameras(n: int, height: int, width: int, arena: Arena) -> list[Camera]:
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    cams = []
    for i in range(n):
        r, c = divmod(i, cols)
        x = arena.x_min + (c + 0.5) * arena.size[0] / cols
        y = arena.y_min + (r + 0.5) * arena.size[1] / rows
        f = 0.9 * width
        K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
        pose = np.eye(4)
        pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # optical z looks down, y points south
        pose[:3, 3] = (x, y, 12.0)
        cams.append(Camera(f"cam{i}", width, height, K, pose))
    return cams


def _project(cam: Camera, xy: np.ndarray) -> np.ndarray:
    t = cam.world_from_camera[:3, 3]
    K = cam.K
    u = K[0, 0] * (xy[:, 0] - t[0]) / t[2] + K[0, 2]
    v = K[1, 1] * (t[1] - xy[:, 1]) / t[2] + K[1, 2]
    return np.round(np.stack([u, v], axis=-1)).astype(np.int32)


def _render(
    cam: Camera,
    rng: np.random.Generator,
    obstacles: list[Obstacle],
    regions: list[Region],
    robot: tuple[float, float] | None,
) -> np.ndarray:
    """An RGB top-down view: textured floor, painted zones, racks, optionally the robot."""
    img = np.empty((cam.height, cam.width, 3), dtype=np.uint8)
    img[:] = (118, 112, 104)
    img = cv2.add(img, rng.integers(0, 24, img.shape, dtype=np.uint8))
    for reg in regions:
        color = tuple(int(255 * c) for c in reg.color[:3])
        cv2.fillPoly(img, [_project(cam, reg.as_polygon())], color)
    for ob in obstacles:
        cv2.fillPoly(img, [_project(cam, ob.polygon)], (200, 110, 40))
        cv2.polylines(img, [_project(cam, ob.polygon)], True, (60, 40, 20), 2)
    if robot is not None:
        centre = _project(cam, np.array([robot]))[0]
        radius = max(2, int(0.3 * cam.K[0, 0] / cam.world_from_camera[2, 3]))
        cv2.circle(img, (int(centre[0]), int(centre[1])), radius, (20, 20, 200), -1)
    return img


def _encode(img: np.ndarray, fmt: str) -> bytes:
    ext = ".jpg" if fmt == "jpeg" else ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, 90] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(img, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"cannot encode a {fmt} image")
    return buf.tobytes()


def _trajectory(rng: np.random.Generator, arena: Arena, horizon: int) -> np.ndarray:
    poses = np.zeros((horizon + 1, 3))
    poses[0] = (rng.uniform(-8, 8), rng.uniform(-8, 8), float(wrap_angle(rng.uniform(-3, 3))))
    for t in range(1, horizon + 1):
        x, y, yaw = poses[t - 1]
        yaw = float(wrap_angle(yaw + rng.uniform(-0.5, 0.5)))
        step = rng.uniform(0.2, 1.0)
        nx = float(np.clip(x + step * math.cos(yaw), arena.x_min + 1, arena.x_max - 1))
        ny = float(np.clip(y + step * math.sin(yaw), arena.y_min + 1, arena.y_max - 1))
        poses[t] = (nx, ny, yaw)
    return poses


def make_episode(
    rng: np.random.Generator,
    split: str,
    index: int,
    *,
    height: int = 96,
    width: int = 144,
    views: int = 4,
    horizon: int = 80,
    frame_stride: int = 0,
    image_format: str = "jpeg",
    formula: str | None = None,
) -> Episode:
    """A complete synthetic episode drawn from ``rng`` (stream frames every ``frame_stride``)."""
    arena = Arena()
    obstacles = [
        Obstacle.box("rack", (0.0, y + rng.uniform(-0.3, 0.3)), (12.0, 1.2), 2.2)
        for y in (-5.0, 0.0, 5.0)
    ]
    pillar = [
        (7.5 + 0.6 * math.cos(a), -7.5 + 0.6 * math.sin(a))
        for a in np.linspace(0, 2 * math.pi, 6, endpoint=False)
    ]
    obstacles.append(Obstacle("pallet", pillar, 1.0))
    for k in range(index % 3):  # layouts differ in obstacle count
        obstacles.append(Obstacle.box("pallet", (-8.0 + 1.5 * k, 8.5), (1.0, 1.0), 0.8, yaw=0.3))
    ys = rng.permutation([-7.5, -2.5, 2.5, 7.5])
    xs = rng.uniform(-6.0, 6.0, size=4)
    regions = [
        Region.circle("A", (xs[0], ys[0]), 1.0, (1.0, 1.0, 1.0, 1.0)),
        Region.rect("B", (xs[1], ys[1]), (2.0, 1.6), (1.0, 1.0, 1.0, 1.0)),
        Region.circle("C", (xs[2], ys[2]), 1.0, (0.1, 0.8, 0.2, 1.0)),
        Region.rect("D", (xs[3], ys[3]), (2.6, 1.4), (0.1, 0.8, 0.2, 1.0)),
    ]
    text = formula if formula is not None else FORMULAS[index % len(FORMULAS)]
    phi = stl.parse(text, horizon=horizon)
    traj = _trajectory(rng, arena, horizon)
    cameras = _cameras(views, height, width, arena)
    images = {}
    for c in cameras:
        pixels = _render(c, rng, obstacles, regions, None)
        images[c.name] = EncodedImage(_encode(pixels, image_format), image_format)
    stream = []
    if frame_stride:
        for t in range(frame_stride, horizon + 1, frame_stride):
            for c in cameras:
                img = _render(c, rng, obstacles, regions, (traj[t, 0], traj[t, 1]))
                stream.append(StreamFrame(t, c.name, _encode(img, image_format), image_format))
    limits = {"d_max": 1.5, "dpsi_max": 0.6, "robot_radius": 0.3}
    cert = certify(traj, phi, regions, obstacles, arena, planner="synthetic", **limits)
    steps = np.hypot(*np.diff(traj[:, :2], axis=0).T)
    turns = wrap_angle(np.diff(traj[:, 2]))
    return Episode(
        episode_id=f"{split}_{index:06d}",
        split=split,
        subset=stl.classify_subset(phi),
        layout_family=split_spec(split).family,
        layout_id=f"{split}-layout-{index // 2:04d}",
        template_id=f"tpl-{index % len(FORMULAS)}",
        formula=str(phi),
        seed=index,
        generator_version="0.1.0",
        config_hash="synthetic",
        horizon=horizon,
        dt=1.0,
        start_pose=tuple(traj[0].tolist()),
        d_max=1.5,
        dpsi_max=0.6,
        robot_radius=0.3,
        arena=arena,
        obstacles=obstacles,
        regions=regions,
        cameras=cameras,
        images=images,
        stream=stream,
        frame_stride=frame_stride or 1,
        trajectory=traj,
        v=np.concatenate([[0.0], steps]),
        w=np.concatenate([[0.0], turns]),
        certificate=cert,
    )


def write_corpus(
    root: Path,
    counts: Mapping[str, int],
    *,
    seed: int = 0,
    manifest: bool = True,
    per_split: Mapping[str, Mapping[str, object]] | None = None,
) -> Path:
    """Write ``counts[split]`` episodes per split under ``root`` (and its manifest).

    ``per_split[split]`` holds keyword arguments of :func:`make_episode` for that split.
    """
    rng = np.random.default_rng(seed)
    entries = []
    for split, n in counts.items():
        kw = dict((per_split or {}).get(split, {}))
        (root / split).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            ep = make_episode(rng, split, i, **kw)  # type: ignore[arg-type]
            path = root / split / f"{ep.episode_id}.mcap"
            write_episode(path, ep)
            rel = f"{split}/{path.name}"
            entries.append(FileEntry(rel, path.stat().st_size, sha256_file(path), split, ep.subset))
    if manifest:
        save_manifest(
            root, Manifest(generator_version="0.1.0", config={"seed": seed}, files=entries)
        )
    return root


def damage_static_images(path: Path) -> None:
    """Zero 64 bytes in the middle of the chunk that holds the t = 0 images of ``path``, in
    place (size, inode and the rest of the file unchanged)."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None:
        raise ValueError(f"{path} has no summary")
    images = {c.id for c in summary.channels.values() if c.topic.endswith("/image")}
    chunk = next(
        c
        for c in summary.chunk_indexes
        if c.message_start_time == 0 and images & set(c.message_index_offsets)
    )
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    with open(path, "r+b") as fh:
        fh.seek(middle)
        fh.write(bytes(64))
