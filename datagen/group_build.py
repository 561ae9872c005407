"""Generation of one layout group: layout, static render, tasks, experts, stream, MCAP files.

:func:`run_group` is what the builder's executors run; it only depends on its
:class:`GroupJob`, so it gives the same bytes in any process.
"""

from __future__ import annotations

import contextlib
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from datagen.cameras import CameraRigConfig
from datagen.expert import planner_for
from datagen.seeding import Purpose, derive_int, derive_rng
from datagen.templates import DEFAULT_ROBOT_RADIUS, sample_task
from schemas import __version__ as GENERATOR_VERSION
from schemas.episode import Camera, EncodedImage, Episode, StreamFrame, write_episode
from schemas.geometry import wrap_angle
from schemas.manifest import sha256_file
from schemas.splits import split_spec
from schemas.stl import SUBSETS

#: Seconds per time step of every episode.
DT = 1.0

#: Called by :func:`run_group` with ``(split, index, written)`` after each episode it
#: finishes (the builder's progress bar); set with :func:`set_episode_hook`.
_episode_hook: Callable[[str, int, bool], None] | None = None


def set_episode_hook(hook: Callable[[str, int, bool], None] | None) -> None:
    """Have :func:`run_group` call ``hook(split, index, written)`` after each episode of this
    process (None: no call)."""
    global _episode_hook
    _episode_hook = hook


def _episode_done(split: str, index: int, written: bool) -> None:
    if _episode_hook is not None:
        _episode_hook(split, index, written)


def episode_id(split: str, index: int) -> str:
    """``<split>_<index:06d>``."""
    return f"{split}_{index:06d}"


def episode_path(root: Path, split: str, index: int) -> Path:
    return root / split / f"{episode_id(split, index)}.mcap"


@dataclass(frozen=True)
class GroupJob:
    """One unit of work: the episodes of one split on one layout."""

    split: str  # split name
    group: int  # layout group (BuildConfig.layout_group): training layout or block index
    indices: tuple[int, ...]  # episode indices still to build
    content: dict[str, Any] = field(hash=False)  # BuildConfig.content()
    config_hash: str = ""  # recorded in every episode
    root: str = ""  # corpus root


@dataclass
class GroupResult:
    """What a group produced."""

    split: str
    group: int
    written: list[tuple[int, str]] = field(default_factory=list)  # (index, sha256)
    failed: list[tuple[int, str]] = field(default_factory=list)  # (index, last rejection reason)
    rejections: Counter[str] = field(default_factory=Counter)  # rejected task draws by reason
    stage_seconds: Counter[str] = field(default_factory=Counter)  # time per stage


def subset_of(index: int) -> str:
    """Subsets cycle with the episode index, so every split is balanced."""
    return SUBSETS[index % len(SUBSETS)]


def encode_image(rgb: np.ndarray, image_format: str, jpeg_quality: int) -> bytes:
    """JPEG or PNG bytes of an RGB uint8 image (deterministic for the same pixels)."""
    import cv2  # the [gen] extra

    bgr = np.ascontiguousarray(rgb[..., ::-1])
    if image_format == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError(f"could not encode a {image_format} image")
    return buf.tobytes()


def velocities(trajectory: np.ndarray, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """Speed and turn rate per step (``v[0] = w[0] = 0``; ``v[t]`` covers step t−1 → t)."""
    v = np.zeros(len(trajectory))
    w = np.zeros(len(trajectory))
    steps = np.diff(trajectory[:, :2], axis=0)
    v[1:] = np.hypot(steps[:, 0], steps[:, 1]) / dt
    w[1:] = wrap_angle(np.diff(trajectory[:, 2])) / dt
    return v, w


def _layout_config(content: dict[str, Any]) -> Any:
    # datagen.layouts needs the [gen] extra (cv2), and ``datagen --help`` loads this module.
    from datagen.layouts import LayoutConfig

    rig = CameraRigConfig(
        num_cameras=content["views"], width=content["width"], height=content["height"]
    )
    return LayoutConfig(cameras=rig)


def _cameras(layout: Any) -> list[Camera]:
    return [
        Camera(
            name=c.name,
            width=c.width,
            height=c.height,
            K=c.K,
            world_from_camera=c.world_from_camera,
        )
        for c in layout.cameras
    ]


def _stream_times(horizon: int, stride: int) -> Sequence[int]:
    return range(stride, horizon + 1, stride)


def run_group(job: GroupJob) -> GroupResult:
    """Build and write the episodes ``job.indices`` of one layout of one split.

    With ``render`` false in the content config, the episodes are geometry-only: the same
    layout, camera calibrations, tasks and experts (no random choice depends on rendering),
    no static views and no stream.
    """
    from datagen.layouts import generate_layout  # the [gen] extra (cv2), as above

    content = job.content
    spec = split_spec(job.split)
    result = GroupResult(job.split, job.group)
    stages = result.stage_seconds
    root = Path(job.root)
    fmt, quality = content["image_format"], content["jpeg_quality"]

    t0 = time.perf_counter()
    # Splits on the training layouts draw them from the train split's layout streams.
    layout_split = "train" if spec.layouts == "train" else job.split
    layout_seed = derive_int(content["seed"], layout_split, Purpose.LAYOUT, job.group)
    layout = generate_layout(spec.family, layout_seed, _layout_config(content))
    stages["layout"] += time.perf_counter() - t0

    render = content.get("render", True)
    with contextlib.ExitStack() as stack:
        renderer: Any = None
        static: Any = None
        images: dict[str, EncodedImage] = {}
        if render:  # a geometry-only build never starts pybullet
            from datagen.render import SceneRenderer  # the [gen] extra (pybullet, trimesh)

            renderer = stack.enter_context(SceneRenderer(layout))
            t0 = time.perf_counter()
            static = renderer.render_static()
            stages["render"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            images = {
                v.camera.name: EncodedImage(encode_image(v.rgb, fmt, quality), fmt) for v in static
            }
            stages["encode"] += time.perf_counter() - t0
        cameras = _cameras(layout)
        planner = planner_for(layout, DEFAULT_ROBOT_RADIUS)  # one roadmap for the layout

        for index in job.indices:
            subset = subset_of(index)
            rng = derive_rng(content["seed"], job.split, Purpose.EPISODE, index)
            expert, task, episode_seed = None, None, 0
            t0 = time.perf_counter()
            last_reason = ""
            for _ in range(content["max_attempts"]):
                task = sample_task(
                    spec.template_pool, subset, rng, layout, admit=spec.admits_formula
                )
                episode_seed = int(rng.integers(0, 2**31))
                expert = planner.plan(task, episode_seed)
                if expert.accepted:
                    break
                result.rejections[expert.category or "unknown"] += 1
                last_reason = expert.reason
            stages["plan"] += time.perf_counter() - t0
            if expert is None or task is None or not expert.accepted:
                result.failed.append((index, last_reason or "no task drawn"))
                _episode_done(job.split, index, False)
                continue
            trajectory = np.asarray(expert.trajectory, dtype=np.float64)

            t0 = time.perf_counter()
            stream: list[StreamFrame] = []
            for t in _stream_times(task.horizon, content["frame_stride"]) if render else ():
                for view in renderer.render_robot_frame(static, trajectory[t]):
                    stream.append(
                        StreamFrame(t, view.camera.name, encode_image(view.rgb, fmt, quality), fmt)
                    )
            stages["stream"] += time.perf_counter() - t0

            t0 = time.perf_counter()
            v, w = velocities(trajectory)
            certificate = expert.certificate
            assert certificate is not None
            episode = Episode(
                episode_id=episode_id(job.split, index),
                split=job.split,
                subset=subset,
                layout_family=layout.family,
                layout_id=layout.layout_id,
                template_id=task.template_id,
                formula=task.canonical,
                seed=episode_seed,
                generator_version=GENERATOR_VERSION,
                config_hash=job.config_hash,
                horizon=task.horizon,
                dt=DT,
                start_pose=tuple(trajectory[0]),
                d_max=task.d_max,
                dpsi_max=task.dpsi_max,
                robot_radius=task.robot_radius,
                arena=layout.arena,
                obstacles=list(layout.obstacles),
                regions=list(layout.regions),
                cameras=cameras,
                images=images,
                stream=stream,
                frame_stride=content["frame_stride"],
                trajectory=trajectory,
                v=v,
                w=w,
                certificate=_stable_certificate(certificate),
            )
            path = episode_path(root, job.split, index)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_episode(path, episode)
            stages["write"] += time.perf_counter() - t0
            result.written.append((index, sha256_file(path)))
            _episode_done(job.split, index, True)
    return result


def _stable_certificate(cert: Any) -> Any:
    """The certificate without wall-clock plan time, so that files are byte-identical.

    Plan time depends on the machine; the builder reports it per stage instead.
    """

    return replace(cert, plan_time_s=0.0)
