"""Calibrated ceiling cameras: the pinhole model and the randomised rig over an arena.

Cameras follow the optical convention (z forward, x right, y down); ``K`` uses pixel-centre
coordinates (pixel ``(u, v)`` has its centre at integer ``u, v``) and is exactly the pinhole
model behind the OpenGL projection the renderer hands to pybullet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from schemas.errors import ConfigError

if TYPE_CHECKING:
    from schemas.geometry import Arena

#: Optical camera axes expressed in OpenGL's (x right, y up, z backward) and back.
_GL_FROM_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A calibrated pinhole camera (optical frame: z forward, x right, y down)."""

    name: str  # frame id, "cam0", "cam1", ...
    width: int  # image width in pixels
    height: int  # image height in pixels
    K: np.ndarray  # 3×3 intrinsics, pixel-centre convention
    world_from_camera: np.ndarray  # 4×4 pose of the camera in the world
    near: float = 0.3  # near clipping plane (m)
    far: float = 40.0  # far clipping plane (m)

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError(f"camera {self.name}: image must be at least 8×8 pixels")
        k = np.asarray(self.K, dtype=np.float64)
        t = np.asarray(self.world_from_camera, dtype=np.float64)
        if k.shape != (3, 3) or t.shape != (4, 4):
            raise ValueError(f"camera {self.name}: K must be 3×3 and world_from_camera 4×4")
        if not 0.0 < self.near < self.far:
            raise ValueError(f"camera {self.name}: need 0 < near < far")
        object.__setattr__(self, "K", k)
        object.__setattr__(self, "world_from_camera", t)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return (
            (self.name, self.width, self.height, self.near, self.far)
            == (other.name, other.width, other.height, other.near, other.far)
            and np.array_equal(self.K, other.K)
            and np.array_equal(self.world_from_camera, other.world_from_camera)
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def camera_from_world(self) -> np.ndarray:
        """The 4×4 world→camera extrinsics."""
        return np.linalg.inv(self.world_from_camera)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates ``uv [N, 2]`` and depth along the optical axis ``[N]``."""
        pts = np.asarray(points_world, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_world must have shape [N, 3], got {pts.shape}")
        cam = pts @ self.camera_from_world[:3, :3].T + self.camera_from_world[:3, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ self.K.T)[:, :2] / z[:, None]
        return uv, z

    def view_matrix(self) -> list[float]:
        """pybullet's view matrix (column-major OpenGL world→eye)."""
        gl = _GL_FROM_OPTICAL @ self.camera_from_world
        return [float(x) for x in gl.T.reshape(-1)]

    def projection_matrix(self, window: tuple[int, int, int, int] | None = None) -> list[float]:
        """pybullet's projection matrix for the whole image or a pixel ``window``
        ``(u0, v0, u1, v1)`` (exclusive ends), column-major."""
        u0, v0, u1, v1 = window or (0, 0, self.width, self.height)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        n, f = self.near, self.far
        # Image edges in pixel-centre coordinates sit at -0.5 and size - 0.5.
        left = (u0 - 0.5 - cx) / fx * n
        right = (u1 - 0.5 - cx) / fx * n
        top = (cy - (v0 - 0.5)) / fy * n
        bottom = (cy - (v1 - 0.5)) / fy * n
        m = np.zeros((4, 4))
        m[0, 0] = 2 * n / (right - left)
        m[0, 2] = (right + left) / (right - left)
        m[1, 1] = 2 * n / (top - bottom)
        m[1, 2] = (top + bottom) / (top - bottom)
        m[2, 2] = -(f + n) / (f - n)
        m[2, 3] = -2 * f * n / (f - n)
        m[3, 2] = -1.0
        return [float(x) for x in m.T.reshape(-1)]

    def linear_depth(self, buffer: np.ndarray) -> np.ndarray:
        """Metric depth along the optical axis from pybullet's [0, 1] depth buffer."""
        n, f = self.near, self.far
        return f * n / (f - (f - n) * np.asarray(buffer, dtype=np.float64))

    def floor_footprint(self) -> np.ndarray:
        """Where the image corners' rays meet the floor z = 0 (``[4, 2]``; rays that never
        reach the floor are cut at the far plane)."""
        corners = np.array(
            [
                [-0.5, -0.5],
                [self.width - 0.5, -0.5],
                [self.width - 0.5, self.height - 0.5],
                [-0.5, self.height - 0.5],
            ]
        )
        rays = np.linalg.solve(self.K, np.c_[corners, np.ones(4)].T).T
        world_rays = rays @ self.world_from_camera[:3, :3].T
        eye = self.world_from_camera[:3, 3]
        s = np.where(
            world_rays[:, 2] < -1e-9, -eye[2] / np.minimum(world_rays[:, 2], -1e-9), self.far
        )
        return (eye + s[:, None] * world_rays)[:, :2]


@dataclass(frozen=True)
class CameraRigConfig:
    """The ceiling camera rig: a grid of downward cameras with randomised placement."""

    num_cameras: int = 4  # V; placed on a ceil(sqrt(V))-column grid over the arena
    spread: tuple[float, float] = (0.65, 0.55)  # outer grid columns/rows at ± spread × half-size
    width: int = 720  # image width (pixels)
    height: int = 480  # image height (pixels)
    fov_v_deg: float = 90.0  # vertical field of view (degrees)
    mount_height: float = 10.0  # camera height above the floor (m)
    position_jitter: float = 0.3  # uniform ± jitter of x, y, z (m)
    angle_jitter_deg: float = 2.0  # uniform ± jitter of yaw, pitch, roll (degrees)
    near: float = 0.3  # near clipping plane (m)
    far: float = 40.0  # far clipping plane (m)

    def __post_init__(self) -> None:
        if not 1 <= self.num_cameras <= 16:
            raise ConfigError(f"num_cameras must be in 1..16, got {self.num_cameras}")
        if self.width < 8 or self.height < 8:
            raise ConfigError("image width and height must be at least 8 pixels")
        if not 10.0 <= self.fov_v_deg <= 120.0:
            raise ConfigError(f"fov_v_deg must be in [10, 120], got {self.fov_v_deg}")
        if not 3.0 <= self.mount_height < self.far:
            raise ConfigError("mount_height must be at least 3 m and below the far plane")
        if not all(0.0 <= f <= 1.0 for f in self.spread) or len(self.spread) != 2:
            raise ConfigError(f"spread must be two fractions in [0, 1], got {self.spread}")
        if self.position_jitter < 0 or not 0 <= self.angle_jitter_deg <= 15:
            raise ConfigError("jitters must be non-negative (angles at most 15°)")
        if not 0 < self.near < self.mount_height - 3.0:
            raise ConfigError("near must be positive and well below the mount height")


def intrinsics(width: int, height: int, fov_v_deg: float) -> np.ndarray:
    """Square-pixel K with the principal point at the image centre (pixel-centre convention)."""
    fy = (height / 2.0) / math.tan(math.radians(fov_v_deg) / 2.0)
    return np.array([[fy, 0.0, width / 2.0 - 0.5], [0.0, fy, height / 2.0 - 0.5], [0, 0, 1.0]])


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def make_camera_rig(
    arena: Arena, config: CameraRigConfig, rng: np.random.Generator
) -> list[CameraModel]:
    """Ceiling cameras on a grid spanning ``spread`` of the arena, looking down with image x
    along world x (image up = north), placement jittered from ``rng``; the result is the true
    calibration."""
    v = config.num_cameras
    cols = math.ceil(math.sqrt(v))
    rows = math.ceil(v / cols)
    hw, hh = (arena.x_max - arena.x_min) / 2, (arena.y_max - arena.y_min) / 2
    mx, my = (arena.x_max + arena.x_min) / 2, (arena.y_max + arena.y_min) / 2
    k = intrinsics(config.width, config.height, config.fov_v_deg)
    down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    cams = []
    for i in range(v):
        r, c = divmod(i, cols)
        n_in_row = min(cols, v - r * cols)
        jit = rng.uniform(-1.0, 1.0, 6)
        fx = 0.0 if n_in_row == 1 else 2.0 * c / (n_in_row - 1) - 1.0
        fy = 0.0 if rows == 1 else 1.0 - 2.0 * r / (rows - 1)
        pos = (
            np.array(
                [
                    mx + fx * config.spread[0] * hw,
                    my + fy * config.spread[1] * hh,
                    config.mount_height,
                ]
            )
            + config.position_jitter * jit[:3]
        )
        yaw, pitch, roll = np.radians(config.angle_jitter_deg) * jit[3:]
        t = np.eye(4)
        t[:3, :3] = _rot(2, yaw) @ _rot(1, pitch) @ _rot(0, roll) @ down
        t[:3, 3] = pos
        cams.append(
            CameraModel(f"cam{i}", config.width, config.height, k, t, config.near, config.far)
        )
    return cams
