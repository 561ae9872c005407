"""Calibrated multi-view rendering of layouts with pybullet's CPU tiny renderer.

Cameras follow the optical convention (z forward, x right, y down); ``K`` uses pixel-centre
coordinates (pixel ``(u, v)`` has its centre at integer ``u, v``) and is exactly the pinhole
model behind the OpenGL projection handed to pybullet, so projecting a world point with
``K`` and ``world_from_camera`` lands on the pixel that shows it.

The static scene of a layout is rendered once; stream frames with the robot are composited
from a small robot-only render, depth-tested against the static depth
(:meth:`SceneRenderer.render_robot_frame`), with a full re-render path for comparison.
"""

from __future__ import annotations

import math
import os
import pkgutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import trimesh

from datagen import assets
from datagen.cameras import CameraModel
from schemas.errors import ConfigError
from schemas.manifest import write_atomic

if TYPE_CHECKING:
    from types import ModuleType

    from datagen.layout_types import Layout

_PARKED = (0.0, 0.0, -100.0)  # where the robot waits, far behind every camera's far plane


def _pybullet() -> ModuleType:
    """pybullet, imported on first use so that geometry-only users never load it."""
    import pybullet  # the [gen] extra, never loaded by geometry-only builds

    return pybullet


@dataclass(frozen=True, eq=False)
class View:
    """One rendered camera image."""

    camera: CameraModel  # the calibration it was rendered with
    rgb: np.ndarray = field(repr=False)  # uint8 [H, W, 3]
    depth: np.ndarray = field(repr=False)  # float32 [H, W], metres along the optical axis


@dataclass(frozen=True)
class RenderConfig:
    """Renderer options."""

    shadows: bool = False  # pybullet shadow mapping (slower)
    use_egl: bool = False  # try the EGL hardware plugin; falls back to the CPU tiny renderer
    light_distance: float = 30.0  # distance of the light source along its direction (m)

    def __post_init__(self) -> None:
        if not self.light_distance > 0:
            raise ConfigError("light_distance must be positive")


def _flat(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-face vertices, indices and normals (flat shading)."""
    verts = mesh.vertices[mesh.faces].reshape(-1, 3)
    normals = np.repeat(mesh.face_normals, 3, axis=0)
    return verts, np.arange(len(verts), dtype=np.int64), normals


class SceneRenderer:
    """Renders one layout: static views once, then stream frames with the robot.

    Holds two pybullet DIRECT clients (the full scene and a robot-only scene); close it, or
    use it as a context manager.
    """

    def __init__(
        self,
        layout: Layout,
        cameras: Sequence[CameraModel] | None = None,
        config: RenderConfig | None = None,
    ) -> None:
        p = _pybullet()
        if layout.style is None:
            raise ValueError(f"layout {layout.layout_id} has no style; it cannot be rendered")
        self.layout = layout
        self.cameras: tuple[CameraModel, ...] = tuple(
            cameras if cameras is not None else layout.cameras
        )
        if not self.cameras:
            raise ValueError(f"layout {layout.layout_id}: no cameras to render")
        self.config = config or RenderConfig()
        self._tmp = tempfile.TemporaryDirectory(prefix="warehouse_render_")
        self._scene = p.connect(p.DIRECT)
        self._robot_scene = p.connect(p.DIRECT)
        self._renderer = p.ER_TINY_RENDERER
        if self.config.use_egl:
            self._try_egl()
        style = layout.style
        self._light = dict(
            lightDirection=list(style.light_direction),
            lightColor=list(style.light_color),
            lightDistance=self.config.light_distance,
            lightAmbientCoeff=style.ambient,
            lightDiffuseCoeff=style.diffuse,
            lightSpecularCoeff=style.specular,
            shadow=int(self.config.shadows),
        )
        for part in assets.scene_parts(layout):
            self._add_part(self._scene, part)
        self._robot_in_scene = self._add_robot(self._scene)
        self._robot_alone = self._add_robot(self._robot_scene)

    def _try_egl(self) -> None:
        p = _pybullet()
        try:
            egl = pkgutil.get_loader("eglRenderer")
            if egl is None:
                return
            for client in (self._scene, self._robot_scene):
                p.loadPlugin(egl.get_filename(), "_eglRendererPlugin", physicsClientId=client)
            self._renderer = p.ER_BULLET_HARDWARE_OPENGL
        except Exception:  # noqa: BLE001 - any plugin failure means: stay on the CPU renderer
            self._renderer = p.ER_TINY_RENDERER

    def _add_part(self, client: int, part: assets.Part) -> int:
        p = _pybullet()
        if part.texture is not None and part.uv is not None:
            verts = part.mesh.vertices
            kw = dict(
                vertices=verts.tolist(),
                indices=part.mesh.faces.reshape(-1).tolist(),
                uvs=part.uv.tolist(),
                normals=np.tile([0.0, 0.0, 1.0], (len(verts), 1)).tolist(),
            )
        else:
            verts, idx, normals = _flat(part.mesh)
            kw = dict(vertices=verts.tolist(), indices=idx.tolist(), normals=normals.tolist())
        shape = p.createVisualShape(
            p.GEOM_MESH, rgbaColor=list(part.color), physicsClientId=client, **kw
        )
        body = p.createMultiBody(
            baseMass=0,
            baseVisualShapeIndex=shape,
            baseCollisionShapeIndex=-1,
            physicsClientId=client,
        )
        if part.texture is not None:
            path = Path(self._tmp.name) / f"{part.name}_{client}_{body}.png"
            cv2.imwrite(str(path), cv2.cvtColor(part.texture, cv2.COLOR_RGB2BGR))
            tex = p.loadTexture(str(path), physicsClientId=client)
            p.changeVisualShape(body, -1, textureUniqueId=tex, physicsClientId=client)
        return body

    def _add_robot(self, client: int) -> list[int]:
        p = _pybullet()
        bodies = [self._add_part(client, part) for part in assets.robot_parts()]
        for b in bodies:
            p.resetBasePositionAndOrientation(b, _PARKED, (0, 0, 0, 1), physicsClientId=client)
        return bodies

    @staticmethod
    def _place(client: int, bodies: list[int], pose: Sequence[float] | None) -> None:
        p = _pybullet()
        if pose is None:
            pos, quat = _PARKED, (0.0, 0.0, 0.0, 1.0)
        else:
            x, y, yaw = (float(pose[0]), float(pose[1]), float(pose[2]))
            pos, quat = (x, y, 0.0), (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        for b in bodies:
            p.resetBasePositionAndOrientation(b, pos, quat, physicsClientId=client)

    def _render(
        self,
        client: int,
        cam: CameraModel,
        window: tuple[int, int, int, int] | None = None,
        seg: bool = False,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        p = _pybullet()
        u0, v0, u1, v1 = window or (0, 0, cam.width, cam.height)
        w, h = u1 - u0, v1 - v0
        flags = 0 if seg else p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, depth, mask = p.getCameraImage(
            w,
            h,
            cam.view_matrix(),
            cam.projection_matrix((u0, v0, u1, v1)),
            renderer=self._renderer,
            flags=flags,
            physicsClientId=client,
            **self._light,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()
        lin = cam.linear_depth(np.asarray(depth, dtype=np.float64).reshape(h, w))
        m = np.asarray(mask, dtype=np.int32).reshape(h, w) if seg else None
        return rgb, lin.astype(np.float32), m

    def render_static(self) -> list[View]:
        """RGB and metric depth of the scene without the robot, one view per camera."""
        self._place(self._scene, self._robot_in_scene, None)
        views = []
        for cam in self.cameras:
            rgb, depth, _ = self._render(self._scene, cam)
            views.append(View(cam, rgb, depth))
        return views

    def robot_window(
        self, cam: CameraModel, pose: Sequence[float], pad: int = 2
    ) -> tuple[int, int, int, int] | None:
        """Pixel window ``(u0, v0, u1, v1)`` that contains the robot at ``pose`` (None if the
        robot is outside the image)."""
        ang = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
        ring = np.stack([pose[0] + 0.32 * np.cos(ang), pose[1] + 0.32 * np.sin(ang)], -1)
        pts = np.concatenate([np.c_[ring, np.zeros(24)], np.c_[ring, np.full(24, 0.4)]])
        uv, z = cam.project(pts)
        if np.any(z <= cam.near):
            return (0, 0, cam.width, cam.height)
        u0 = max(0, int(math.floor(uv[:, 0].min())) - pad)
        v0 = max(0, int(math.floor(uv[:, 1].min())) - pad)
        u1 = min(cam.width, int(math.ceil(uv[:, 0].max())) + pad + 1)
        v1 = min(cam.height, int(math.ceil(uv[:, 1].max())) + pad + 1)
        if u1 <= u0 or v1 <= v0:
            return None
        return (u0, v0, u1, v1)

    def render_robot_frame(
        self, static_views: Sequence[View], pose: Sequence[float], composite: bool = True
    ) -> list[View]:
        """The views with the robot at ``pose = (x, y, yaw)``.

        ``composite=True`` renders only the robot, in the pixel window it covers, and merges
        it into ``static_views`` by depth test; ``composite=False`` re-renders the full scene.
        """
        if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
            raise ValueError(f"pose must be finite (x, y, yaw), got {pose!r}")
        if not composite:
            self._place(self._scene, self._robot_in_scene, pose)
            try:
                return [
                    View(v.camera, *self._render(self._scene, v.camera)[:2]) for v in static_views
                ]
            finally:
                self._place(self._scene, self._robot_in_scene, None)
        self._place(self._robot_scene, self._robot_alone, pose)
        out = []
        for v in static_views:
            win = self.robot_window(v.camera, pose)
            rgb, depth = v.rgb.copy(), v.depth.copy()
            if win is not None:
                r_rgb, r_depth, mask = self._render(self._robot_scene, v.camera, win, seg=True)
                u0, v0, u1, v1 = win
                sub_depth = depth[v0:v1, u0:u1]
                hit = (mask >= 0) & (r_depth < sub_depth)
                rgb[v0:v1, u0:u1][hit] = r_rgb[hit]
                sub_depth[hit] = r_depth[hit]
            out.append(View(v.camera, rgb, depth))
        return out

    def close(self) -> None:
        """Disconnect both pybullet clients and remove temporary files."""
        p = _pybullet()
        for client in (self._scene, self._robot_scene):
            if p.isConnected(physicsClientId=client):
                p.disconnect(physicsClientId=client)
        self._tmp.cleanup()

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def render_static(
    layout: Layout, cameras: Sequence[CameraModel] | None = None, config: RenderConfig | None = None
) -> list[View]:
    """Render the static views of ``layout`` (its own cameras unless ``cameras`` is given)."""
    with SceneRenderer(layout, cameras, config) as r:
        return r.render_static()


def visible_in_views(views: Sequence[View], points: np.ndarray, tol: float = 0.05) -> np.ndarray:
    """Per floor point ``[N, 2]`` (z = 0), whether some view shows it: it projects inside the
    image and the rendered depth there matches the point's depth within ``tol`` metres."""
    pts = np.asarray(points, dtype=np.float64)
    floor = np.c_[pts, np.zeros(len(pts))]
    seen = np.zeros(len(pts), dtype=bool)
    for v in views:
        uv, z = v.camera.project(floor)
        px = np.round(uv).astype(np.int64)
        ok = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < v.camera.width)
        ok &= (px[:, 1] >= 0) & (px[:, 1] < v.camera.height)
        idx = np.nonzero(ok)[0]
        d = v.depth[px[idx, 1], px[idx, 0]]
        seen[idx[np.abs(d - z[idx]) <= tol]] = True
    return seen


def rendered_coverage(
    layout: Layout, points: np.ndarray, views: Sequence[View] | None = None, tol: float = 0.05
) -> np.ndarray:
    """:func:`visible_in_views` on the layout's static views (rendered if not given)."""
    return visible_in_views(views if views is not None else render_static(layout), points, tol)


# --------------------------------------------------------------------------- previews

_KIND_BGR = {"rack": (150, 90, 40), "shelf": (170, 170, 170), "pallet": (60, 110, 160)}
_CAM_BGR = [(0, 0, 255), (0, 200, 255), (255, 0, 255), (255, 255, 0), (0, 128, 255), (255, 0, 128)]


def top_down_map(layout: Layout, size: int, cameras: Sequence[CameraModel] = ()) -> np.ndarray:
    """A top-down map (RGB) of obstacles, zones and camera footprints, north up."""
    a = layout.arena
    margin = 1.0
    scale = size / max(a.x_max - a.x_min + 2 * margin, a.y_max - a.y_min + 2 * margin)

    def px(xy: np.ndarray) -> np.ndarray:
        q = np.asarray(xy, dtype=np.float64)
        return (
            np.stack(
                [(q[..., 0] - a.x_min + margin) * scale, (a.y_max + margin - q[..., 1]) * scale], -1
            )
            .round()
            .astype(np.int32)
        )

    img = np.full((size, size, 3), 40, np.uint8)
    arena_poly = np.array(
        [[a.x_min, a.y_min], [a.x_max, a.y_min], [a.x_max, a.y_max], [a.x_min, a.y_max]]
    )
    cv2.fillPoly(img, [px(arena_poly)], (120, 120, 120))
    cv2.polylines(img, [px(arena_poly)], True, (220, 220, 220), 2)
    for ob in layout.obstacles:
        cv2.fillPoly(img, [px(ob.polygon)], _KIND_BGR.get(ob.kind, (90, 90, 90)))
        cv2.polylines(img, [px(ob.polygon)], True, (20, 20, 20), 1)
    for r in layout.regions:
        color = tuple(int(255 * c) for c in r.color[2::-1])
        cv2.fillPoly(img, [px(r.as_polygon())], color, lineType=cv2.LINE_AA)
        cv2.polylines(img, [px(r.as_polygon())], True, (0, 0, 0), 1, cv2.LINE_AA)
        c = px(np.asarray(r.center))
        cv2.putText(
            img,
            r.name,
            (int(c[0]) - 6, int(c[1]) + 6),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6,
            (0, 0, 0),
            2,
            cv2.LINE_AA,
        )
    for i, cam in enumerate(cameras):
        col = _CAM_BGR[i % len(_CAM_BGR)]
        cv2.polylines(img, [px(cam.floor_footprint())], True, col, 1, cv2.LINE_AA)
        e = px(cam.world_from_camera[:2, 3])
        cv2.circle(img, (int(e[0]), int(e[1])), 4, col, -1)
        cv2.putText(
            img,
            cam.name,
            (int(e[0]) + 5, int(e[1]) - 5),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            col,
            1,
            cv2.LINE_AA,
        )
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


_PREVIEW_BACKGROUND = (238, 238, 238)
_PREVIEW_TEXT = (25, 25, 25)


def _label(canvas: np.ndarray, text: str, x: int, y: int, swatch: Sequence[int] | None) -> None:
    """``text`` with its baseline at ``y``, after a colour square when ``swatch`` is given."""
    if swatch is not None:
        cv2.rectangle(canvas, (x, y - 12), (x + 12, y), tuple(int(c) for c in swatch), -1)
        cv2.rectangle(canvas, (x, y - 12), (x + 12, y), _PREVIEW_TEXT, 1)
        x += 18
    cv2.putText(canvas, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, _PREVIEW_TEXT, 1, cv2.LINE_AA)


def preview_image(
    layout: Layout, views: Sequence[View], tile_width: int = 360, gap: int = 12
) -> np.ndarray:
    """All views in a two-column grid next to a top-down map (RGB uint8).

    The tiles stand apart by ``gap`` pixels, each labelled above its image with its camera
    name and the colour of its footprint on the map; the map is labelled with the layout id.
    """
    if not views:
        raise ValueError("preview needs at least one view")
    cam = views[0].camera
    tile_h = int(round(tile_width * cam.height / cam.width))
    cols = 1 if len(views) == 1 else 2
    rows = math.ceil(len(views) / cols)
    label_h = 24
    grid_w = cols * tile_width + (cols - 1) * gap
    grid_h = rows * (label_h + tile_h) + (rows - 1) * gap
    side = max(grid_h - label_h, 240)
    map_x = gap + grid_w + 2 * gap
    width = map_x + side + gap
    height = gap + max(grid_h, label_h + side) + gap
    canvas = np.empty((height, width, 3), np.uint8)
    canvas[:] = _PREVIEW_BACKGROUND
    for i, v in enumerate(views):
        r, c = divmod(i, cols)
        x = gap + c * (tile_width + gap)
        y = gap + r * (label_h + tile_h + gap)
        tile = cv2.resize(v.rgb, (tile_width, tile_h), interpolation=cv2.INTER_AREA)
        canvas[y + label_h : y + label_h + tile_h, x : x + tile_width] = tile
        _label(canvas, v.camera.name, x, y + label_h - 7, _CAM_BGR[i % len(_CAM_BGR)][::-1])
    panel = top_down_map(layout, side, [v.camera for v in views])
    canvas[gap + label_h : gap + label_h + side, map_x : map_x + side] = panel
    _label(canvas, f"{layout.layout_id} (family {layout.family})", map_x, gap + label_h - 7, None)
    return canvas


def write_png(path: str | os.PathLike[str], rgb: np.ndarray) -> Path:
    """Encode an RGB image as PNG and write it atomically."""
    out = Path(path)
    if not out.parent.is_dir():
        raise FileNotFoundError(f"directory {out.parent} does not exist")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"could not encode {out} as PNG")
    write_atomic(out, buf.tobytes())
    return out
