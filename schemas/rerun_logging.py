"""Rerun logging of episodes and trajectories, shared by ``datagen view`` and ``smsp rollout``.

The 3-D scene (arena, obstacles as extruded footprints, coloured zones), each ceiling camera
as a pinhole with its image, trajectories with a moving robot on the ``t`` time line, the
formula and certificate as text, and the robustness of each subformula over time. Rerun is
imported only when a function here is called (the ``viz`` extra).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from schemas import mesh, stl
from schemas.episode_model import (
    TOPIC_FOOTPRINT,
    TOPIC_MAP_OBSTACLES,
    TOPIC_MAP_ZONES,
    TOPIC_PATH,
    TOPIC_TRAJECTORY,
    Episode,
    camera_image_topic,
)
from schemas.errors import WarehouseSTLError
from schemas.geometry import Arena, Obstacle, Region

TIMELINE = "t"
ROBOT_HEIGHT = 0.4
_OBSTACLE_COLORS = {
    "rack": (230, 120, 40, 170),
    "shelf": (80, 140, 220, 170),
    "pallet": (170, 120, 70, 200),
    "wall": (150, 150, 150, 170),
}


class ViewerUnavailableError(WarehouseSTLError, RuntimeError):
    """No viewer can open: Rerun (the ``viz`` extra) is not installed, there is no display,
    or the viewer did not start."""


def rerun_module() -> Any:
    """The ``rerun`` module, with a clear error when the ``viz`` extra is missing."""
    try:
        import rerun as rr  # rerun-sdk is the [viz] extra
    except ImportError:
        raise ViewerUnavailableError(
            "viewing needs Rerun: pip install 'warehouse-stl[viz]'"
        ) from None
    return rr


#: Port a spawned Rerun viewer listens on for recordings (Rerun's default).
VIEWER_PORT = 9876
#: Seconds a spawned viewer has to start listening, then to stay up once it listens (a viewer
#: that cannot open its window exits right after it starts listening).
SPAWN_TIMEOUT_S = 30.0
SPAWN_SETTLE_S = 1.5
_RELAY_SCHEMES = ("rerun", "rerun+http", "rerun+https")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_RUST_SOURCE = re.compile(r" at \S+\.rs:\d+:")


def display_problem(
    env: Mapping[str, str] | None = None, platform: str | None = None
) -> str | None:
    """Why no viewer window can open here, or None when one may.

    On Linux a window needs an X or Wayland display (``DISPLAY``, ``WAYLAND_DISPLAY`` or
    ``WAYLAND_SOCKET``); other systems are not checked here.
    """
    env = os.environ if env is None else env
    platform = sys.platform if platform is None else platform
    if not platform.startswith("linux"):
        return None
    if any(env.get(name) for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")):
        return None
    return "there is no display (DISPLAY and WAYLAND_DISPLAY are unset)"


def relay_url(target: str) -> tuple[str, str, int]:
    """A ``--connect`` target as ``(url, host, port)``: a port number (``9876``), or a URL
    ``rerun+http://HOST:PORT/relay`` as ``rerun --serve-web`` or a viewer prints it."""
    text = target.strip()
    if text.isdigit():
        text = f"rerun+http://127.0.0.1:{text}/relay"
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError:
        parts, port = None, None
    if parts is None or parts.scheme not in _RELAY_SCHEMES or not parts.hostname:
        raise ViewerUnavailableError(
            f"--connect wants a port or a URL rerun+http://HOST:PORT/relay, got {target!r}"
        )
    if port is None:
        port = 443 if parts.scheme == "rerun+https" else VIEWER_PORT
    return text, parts.hostname, port


def _listening(host: str, port: int, timeout: float = 0.5) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def _viewer_error(log: Any) -> str:
    """The last line a failed viewer printed, without colours and source locations."""
    log.seek(0)
    lines = [_ANSI.sub("", ln).strip() for ln in log.read().decode(errors="replace").splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines:
        return "it printed nothing"
    return _RUST_SOURCE.sub("", lines[-1]).removeprefix("Error: ")


def spawn_viewer(port: int = VIEWER_PORT, hint: str = "") -> str:
    """Start a Rerun viewer listening on ``port`` (or use the one already there) and return
    the URL to send recordings to.

    Raises:
        ViewerUnavailableError: the viewer exited or never listened; the message ends with
            ``hint``.
    """
    url = f"rerun+http://127.0.0.1:{port}/relay"
    if _listening("127.0.0.1", port):
        return url
    cmd = [sys.executable, "-m", "rerun_cli", "--port", str(port), "--expect-data-soon"]
    cmd += ["--memory-limit", "75%"]
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=log,
            start_new_session=True,  # the viewer outlives this command
        )
        deadline, since = time.monotonic() + SPAWN_TIMEOUT_S, None
        while True:
            if proc.poll() is not None:
                reason = f"it exited: {_viewer_error(log)}"
                break
            now = time.monotonic()
            if since is None and _listening("127.0.0.1", port):
                since = now
            if since is not None and now - since >= SPAWN_SETTLE_S:
                return url
            if now > deadline:
                reason = f"it did not listen on port {port} within {SPAWN_TIMEOUT_S:.0f} s"
                with contextlib.suppress(OSError):  # the viewer and the launcher before it
                    if hasattr(os, "killpg"):
                        os.killpg(proc.pid, signal.SIGTERM)
                    else:
                        proc.terminate()
                break
            time.sleep(0.1)
    raise ViewerUnavailableError(f"the Rerun viewer did not start: {reason}{hint}")


def open_viewer(rec: Any, connect: str | None = None, hint: str = "") -> None:
    """Send ``rec`` to a viewer: the relay or viewer at ``connect``, else a spawned one.

    Checked before anything is sent, so that a viewer that cannot open is an error, not a
    stream of log lines: ``connect`` must accept connections; without it there must be a
    display (:func:`display_problem`) and the spawned viewer must start.

    Raises:
        ViewerUnavailableError: no viewer can open; the message ends with ``hint``.
    """
    url = check_viewer(connect, hint)
    rec.connect_grpc(url if url is not None else spawn_viewer(hint=hint))


def check_viewer(connect: str | None = None, hint: str = "") -> str | None:
    """Check, without starting anything, that :func:`open_viewer` may succeed: something
    listens at ``connect``, or (without it) there is a display (:func:`display_problem`).

    Returns:
        The URL of ``connect``, or None when a viewer is to be spawned.

    Raises:
        ViewerUnavailableError: it cannot; the message ends with ``hint``.
    """
    if connect is not None:
        url, host, port = relay_url(connect)
        if not _listening(host, port, timeout=2.0):
            raise ViewerUnavailableError(f"no Rerun viewer or relay listens at {url}{hint}")
        return url
    problem = display_problem()
    if problem is not None:
        raise ViewerUnavailableError(f"cannot open the Rerun viewer: {problem}{hint}")
    return None


def _prism(polygon: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a footprint extruded from the floor to ``height``, closed
    at both ends (:func:`schemas.mesh.prism`)."""
    verts, tris = mesh.prism(polygon, height, bottom=True)
    return verts, np.asarray(tris, dtype=np.uint32)


def _flat(polygon: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    verts, tris = mesh.flat(polygon, z)
    return verts, np.asarray(tris, dtype=np.uint32)


def _rgb(color: Sequence[float]) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in color[:3])  # type: ignore[return-value]


def log_scene(
    rr: Any, rec: Any, arena: Arena, obstacles: Sequence[Obstacle], regions: Sequence[Region]
) -> None:
    """Static 3-D scene under ``world``."""
    rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True, recording=rec)
    corners = [
        (arena.x_min, arena.y_min, 0.0),
        (arena.x_max, arena.y_min, 0.0),
        (arena.x_max, arena.y_max, 0.0),
        (arena.x_min, arena.y_max, 0.0),
        (arena.x_min, arena.y_min, 0.0),
    ]
    rr.log(
        "world/arena",
        rr.LineStrips3D([corners], colors=[(200, 200, 200)]),
        static=True,
        recording=rec,
    )
    by_kind: dict[str, list[Obstacle]] = {}
    for ob in obstacles:
        by_kind.setdefault(ob.kind, []).append(ob)
    for kind, items in by_kind.items():
        verts, tris, offset = [], [], 0
        for ob in items:
            v, t = _prism(ob.polygon, ob.height)
            verts.append(v)
            tris.append(t + offset)
            offset += len(v)
        rr.log(
            f"world/obstacles/{kind}",
            rr.Mesh3D(
                vertex_positions=np.vstack(verts),
                triangle_indices=np.vstack(tris),
                albedo_factor=_OBSTACLE_COLORS.get(kind, (180, 180, 180, 170)),
            ),
            static=True,
            recording=rec,
        )
    for region in regions:
        poly = region.as_polygon()
        v, t = _flat(poly, 0.02)
        rgb = _rgb(region.color)
        rr.log(
            f"world/zones/{region.name}",
            rr.Mesh3D(vertex_positions=v, triangle_indices=t, albedo_factor=rgb),
            static=True,
            recording=rec,
        )
        outline = mesh.outline(poly, 0.03, closed=True)
        rr.log(
            f"world/zones/{region.name}/outline",
            rr.LineStrips3D(
                [outline], colors=[(20, 20, 20)], radii=0.03, labels=[region.name], show_labels=True
            ),
            static=True,
            recording=rec,
        )


def _subformulas(formula: stl.Formula) -> list[stl.Formula]:
    """The temporal subformulas in preorder (the root when it has no temporal operator)."""
    return [f for f in formula.walk() if isinstance(f, stl.Temporal)] or [formula]


def log_robustness(
    rr: Any,
    rec: Any,
    formula: stl.Formula,
    trajectory: np.ndarray,
    regions: Sequence[Region],
    prefix: str = "robustness",
    predicates_prefix: str = "predicates",
) -> None:
    """Per subformula ``F[a,b] χ``/``G[a,b] χ``: ρ(χ, x, t) over t, and its window as text."""
    signals = stl.predicate_signals(trajectory, regions)
    horizon = len(trajectory) - 1
    for sub in _subformulas(formula):
        inner = sub.child if isinstance(sub, stl.Temporal) else sub
        label = str(sub)
        entity = f"{prefix}/{_entity_name(label)}"
        rr.log(entity, rr.SeriesLines(names=[label]), static=True, recording=rec)
        for t in range(horizon + 1):
            rr.set_time(TIMELINE, sequence=t, recording=rec)
            rr.log(entity, rr.Scalars([stl.robustness(inner, signals, t=t)]), recording=rec)
    for name, mu in signals.items():
        entity = f"{predicates_prefix}/{name}"
        rr.log(entity, rr.SeriesLines(names=[f"μ {name}"]), static=True, recording=rec)
        for t, value in enumerate(mu):
            rr.set_time(TIMELINE, sequence=t, recording=rec)
            rr.log(entity, rr.Scalars([float(value)]), recording=rec)


def _entity_name(text: str) -> str:
    keep = [c if c.isalnum() else "_" for c in text]
    return "".join(keep).strip("_")[:80] or "formula"


def log_trajectory(
    rr: Any,
    rec: Any,
    trajectory: np.ndarray,
    entity: str,
    color: tuple[int, int, int],
    *,
    robot: bool = True,
) -> None:
    """A trajectory as a static path, and (optionally) a moving robot on the time line."""
    path = np.column_stack([trajectory[:, :2], np.full(len(trajectory), 0.05)])
    rr.log(
        f"{entity}/path",
        rr.LineStrips3D([path], colors=[color], radii=0.04),
        static=True,
        recording=rec,
    )
    rr.log(
        f"{entity}/waypoints",
        rr.Points3D(path, colors=[color], radii=0.06),
        static=True,
        recording=rec,
    )
    if not robot:
        return
    rr.log(
        f"{entity}/robot/body",
        rr.Cylinders3D(
            lengths=[ROBOT_HEIGHT], radii=[0.3], centers=[(0, 0, ROBOT_HEIGHT / 2)], colors=[color]
        ),
        static=True,
        recording=rec,
    )
    rr.log(
        f"{entity}/robot/heading",
        rr.Arrows3D(origins=[(0, 0, ROBOT_HEIGHT)], vectors=[(0.6, 0, 0)], colors=[(0, 0, 0)]),
        static=True,
        recording=rec,
    )
    for t, (x, y, yaw) in enumerate(trajectory):
        rr.set_time(TIMELINE, sequence=t, recording=rec)
        rr.log(
            f"{entity}/robot",
            rr.Transform3D(
                translation=(x, y, 0.0),
                rotation=rr.RotationAxisAngle(axis=(0, 0, 1), radians=float(yaw)),
            ),
            recording=rec,
        )


def log_cameras(rr: Any, rec: Any, episode: Episode) -> None:
    """Each camera as a pinhole in the world with its t = 0 image and its stream."""
    for cam in episode.cameras:
        pose = np.asarray(cam.world_from_camera)
        base = f"world/cameras/{cam.name}"
        rr.log(
            base,
            rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]),
            static=True,
            recording=rec,
        )
        rr.log(
            base,
            rr.Pinhole(
                image_from_camera=np.asarray(cam.K),
                width=cam.width,
                height=cam.height,
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=1.0,
            ),
            static=True,
            recording=rec,
        )
        image = episode.images.get(cam.name)
        if image is None:  # a geometry-only episode
            continue
        rr.set_time(TIMELINE, sequence=0, recording=rec)
        rr.log(
            f"{base}/image",
            rr.EncodedImage(contents=image.data, media_type=f"image/{image.format}"),
            recording=rec,
        )
    for frame in episode.stream:
        rr.set_time(TIMELINE, sequence=frame.t, recording=rec)
        rr.log(
            f"world/cameras/{frame.camera}/image",
            rr.EncodedImage(contents=frame.data, media_type=f"image/{frame.format}"),
            recording=rec,
        )


def task_markdown(episode: Episode) -> str:
    c = episode.certificate
    return "\n".join(
        [
            f"# {episode.episode_id}",
            f"**formula** `{episode.formula}`",
            "",
            f"- split `{episode.split}`, subset `{episode.subset}`, "
            f"template `{episode.template_id}`",
            f"- layout `{episode.layout_id}` (family `{episode.layout_family}`)",
            f"- start pose ({episode.start_pose[0]:.2f}, {episode.start_pose[1]:.2f}, "
            f"{episode.start_pose[2]:.2f}), limits d_max {episode.d_max} m, "
            f"δ_max {episode.dpsi_max} rad, radius {episode.robot_radius} m",
            f"- certificate: robustness **{c.robustness:.3f}**, clearance {c.min_clearance:.3f} m, "
            f"max step {c.max_step:.2f} m, max turn {c.max_turn:.2f} rad, planner `{c.planner}` "
            f"({c.plan_time_s:.3f} s)",
        ]
    )


def scene_view(origin: str = "world", **kwargs: Any) -> Any:
    """The 3-D view of the world, looked at from a top-down eye above the arena's south side
    (``kwargs`` go to ``rerun.blueprint.Spatial3DView``)."""
    import rerun.blueprint as rrb  # rerun-sdk is the [viz] extra

    return rrb.Spatial3DView(
        origin=origin,
        name="scene",
        eye_controls=rrb.EyeControls3D(
            position=(0.0, -14.0, 24.0),
            look_target=(0.0, 0.0, 0.0),
            eye_up=(0.0, 0.0, 1.0),
        ),
        **kwargs,
    )


def camera_grid(episode: Episode) -> Any:
    """One 2-D view per ceiling camera of ``episode``, in a grid."""
    import rerun.blueprint as rrb  # rerun-sdk is the [viz] extra

    cams = [
        rrb.Spatial2DView(origin=f"world/cameras/{c.name}", name=c.name) for c in episode.cameras
    ]
    return rrb.Grid(*cams, name="cameras")


def blueprint(episode: Episode) -> Any:
    import rerun.blueprint as rrb  # rerun-sdk is the [viz] extra

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                scene_view(),
                rrb.TextDocumentView(origin="task", name="task"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                camera_grid(episode),
                rrb.TimeSeriesView(origin="robustness", name="robustness of subformulas"),
                rrb.TimeSeriesView(origin="predicates", name="zone signed distance"),
                row_shares=[3, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


#: Application id of :func:`mcap_blueprint`'s ``.rbl`` file; an episode converted with
#: ``rerun mcap convert --application-id warehouse_stl_mcap`` opens with it.
MCAP_APPLICATION_ID = "warehouse_stl_mcap"
#: Point radii (metres) that :func:`mcap_blueprint` gives the episode's clouds: as large as
#: their spacing needs to read solid when zoomed in (schemas.clouds).
MCAP_POINT_RADII: dict[str, float] = {
    TOPIC_MAP_OBSTACLES: 0.05,
    TOPIC_MAP_ZONES: 0.04,
    TOPIC_PATH: 0.05,
    TOPIC_FOOTPRINT: 0.03,
}


def mcap_blueprint(cameras: Sequence[str]) -> Any:
    """A Rerun blueprint for an episode file as Rerun's MCAP importer reads it (no package of
    ours needed): the 3-D scene from the clouds, the cameras and the robot on the left, one
    view per camera image on the right, the log-time line below.

    Args:
        cameras: Camera names of the corpus (``cam0``, ``cam1``, ...).

    Returns:
        A ``rerun.blueprint.Blueprint``; save it with ``.save(MCAP_APPLICATION_ID, path)``.
    """
    import rerun as rr  # rerun-sdk is the [viz] extra
    import rerun.blueprint as rrb

    overrides = {t: rr.Points3D.from_fields(radii=r) for t, r in MCAP_POINT_RADII.items()}
    hidden = [f"- {t}/**" for t in (TOPIC_TRAJECTORY, "/__mcap_metadata", "/__mcap_properties")]
    views = [rrb.Spatial2DView(origin=camera_image_topic(c), name=c) for c in cameras]
    return rrb.Blueprint(
        rrb.Horizontal(
            scene_view("/", contents=["+ /**", *hidden], overrides=overrides),
            rrb.Grid(*views, name="cameras"),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="message_log_time", state="collapsed"),
        collapse_panels=True,
    )


def log_episode(episode: Episode, rec: Any) -> None:
    """Log everything of an episode into a recording stream."""
    rr = rerun_module()
    rr.send_blueprint(blueprint(episode), recording=rec)
    log_scene(rr, rec, episode.arena, episode.obstacles, episode.regions)
    log_cameras(rr, rec, episode)
    trajectory = np.asarray(episode.trajectory)
    log_trajectory(rr, rec, trajectory, "world/expert", (30, 90, 230))
    rr.log(
        "task",
        rr.TextDocument(task_markdown(episode), media_type=rr.MediaType.MARKDOWN),
        static=True,
        recording=rec,
    )
    formula = stl.parse(episode.formula, horizon=episode.horizon, regions=None)
    log_robustness(rr, rec, formula, trajectory, episode.regions)
