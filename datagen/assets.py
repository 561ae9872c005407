"""3-D assets of a layout built with trimesh: racks, shelving, pallets, walls, zone markings,
the robot and procedural floor textures.

Every asset is a list of :class:`Part` (one mesh with one colour); the renderer merges parts of
equal colour. Random details (goods on shelves, floor noise) come from a Generator seeded by the
layout's ``style.texture_seed`` so that a layout always looks the same.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh
from PIL import Image

from datagen.layout_types import Layout, Style, box_frame
from schemas.geometry import Arena, Obstacle, Region, Shape
from schemas.manifest import write_atomic

RGBA = tuple[float, float, float, float]

#: Floor texture resolution (pixels per metre).
FLOOR_PX_PER_M = 40
ZONE_THICKNESS = 0.012  # height of the painted zone markings above the floor (m)
ROBOT_BODY_COLOR: RGBA = (0.95, 0.45, 0.05, 1.0)
ROBOT_MARKER_COLOR: RGBA = (0.08, 0.08, 0.35, 1.0)
ROBOT_HEIGHT = 0.36  # top of the heading marker (m)
GROUND_COLOR: RGBA = (0.18, 0.18, 0.20, 1.0)


@dataclass(frozen=True)
class Part:
    """One mesh of a scene with a single colour (and optionally a texture)."""

    name: str  # what it is: "rack", "zone_A", "floor", ...
    mesh: trimesh.Trimesh  # geometry in world (or robot) coordinates, metres
    color: RGBA  # RGBA in 0..1
    uv: np.ndarray | None = None  # per-vertex texture coordinates [V, 2] (textured parts)
    texture: np.ndarray | None = None  # RGB uint8 [H, W, 3]


def _rgba(rgb: tuple[float, ...]) -> RGBA:
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]), 1.0)


def _box(
    extents: tuple[float, float, float], center: tuple[float, float, float]
) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    return m


def _placed(
    meshes: list[trimesh.Trimesh], center: tuple[float, float], yaw: float
) -> trimesh.Trimesh:
    m = trimesh.util.concatenate(meshes)
    tf = trimesh.transformations.rotation_matrix(yaw, (0, 0, 1))
    tf[:2, 3] = center
    m.apply_transform(tf)
    return m


def _frame(ob: Obstacle) -> tuple[tuple[float, float], float, float, float]:
    f = box_frame(ob)
    return f.center, f.length, f.depth, f.yaw


def pallet_rack_parts(ob: Obstacle, style: Style, rng: np.random.Generator) -> list[Part]:
    """A selective pallet rack: blue uprights, orange beams, decks and goods on every level."""
    center, length, depth, yaw = _frame(ob)
    h = ob.height
    post = 0.09
    bays = max(1, round(length / 2.7))
    levels = 4 if h >= 2.3 else 3
    posts, beams, decks = [], [], []
    goods: dict[int, list[trimesh.Trimesh]] = {}
    xs = np.linspace(-length / 2 + post / 2, length / 2 - post / 2, bays + 1)
    for x in xs:
        for y in (-depth / 2 + post / 2, depth / 2 - post / 2):
            posts.append(_box((post, post, h), (x, y, h / 2)))
    spacing = (h - 0.1) / levels
    for k in range(levels):
        z = 0.1 + k * spacing
        for y in (-depth / 2 + 0.03, depth / 2 - 0.03):
            beams.append(_box((length - 0.02, 0.06, 0.1), (0.0, y, z + 0.05)))
        decks.append(_box((length - 0.1, depth - 0.1, 0.03), (0.0, 0.0, z + 0.085)))
        for b in range(bays):
            x0, x1 = xs[b] + post, xs[b + 1] - post
            n = int(rng.integers(0, 4))
            if n == 0:
                continue
            w = (x1 - x0) / n
            for i in range(n):
                bh = float(rng.uniform(0.45, 0.8)) * spacing
                bw = w * float(rng.uniform(0.75, 0.95))
                bd = (depth - 0.2) * float(rng.uniform(0.7, 1.0))
                c = int(rng.integers(0, len(style.box_colors)))
                goods.setdefault(c, []).append(
                    _box((bw, bd, bh), (x0 + (i + 0.5) * w, 0.0, z + 0.1 + bh / 2))
                )
    parts = [
        Part("rack_frame", _placed(posts, center, yaw), _rgba(style.rack_frame_color)),
        Part("rack_beam", _placed(beams, center, yaw), _rgba(style.rack_beam_color)),
        Part("rack_deck", _placed(decks, center, yaw), _rgba(style.rack_deck_color)),
    ]
    for c, ms in goods.items():
        parts.append(Part("goods", _placed(ms, center, yaw), _rgba(style.box_colors[c])))
    return parts


def gondola_parts(ob: Obstacle, style: Style, rng: np.random.Generator) -> list[Part]:
    """A shelving island: plinth, central back panel, end panels, shelves with bins both sides."""
    center, length, depth, yaw = _frame(ob)
    h = ob.height
    frame = [
        _box((length, depth, 0.1), (0.0, 0.0, 0.05)),
        _box((length - 0.08, 0.05, h), (0.0, 0.0, h / 2)),
        _box((0.04, depth, h), (-length / 2 + 0.02, 0.0, h / 2)),
        _box((0.04, depth, h), (length / 2 - 0.02, 0.0, h / 2)),
    ]
    shelves, bins = [], {}
    levels = 3
    spacing = (h - 0.1) / levels
    for k in range(levels):
        z = 0.1 + k * spacing
        for side in (-1, 1):
            y = side * depth / 4
            shelves.append(_box((length - 0.1, depth / 2 - 0.05, 0.025), (0.0, y, z + 0.02)))
            n = int(rng.integers(3, 7))
            w = (length - 0.2) / n
            for i in range(n):
                if rng.random() < 0.25:
                    continue
                bh = float(rng.uniform(0.3, 0.6)) * spacing
                c = int(rng.integers(0, len(style.box_colors)))
                bins.setdefault(c, []).append(
                    _box(
                        (w * 0.85, depth / 2 - 0.15, bh),
                        (-length / 2 + 0.1 + (i + 0.5) * w, y, z + 0.035 + bh / 2),
                    )
                )
    parts = [
        Part("shelf_frame", _placed(frame, center, yaw), _rgba(style.rack_frame_color)),
        Part("shelf_deck", _placed(shelves, center, yaw), _rgba(style.rack_beam_color)),
    ]
    for c, ms in bins.items():
        parts.append(Part("goods", _placed(ms, center, yaw), _rgba(style.box_colors[c])))
    return parts


def pallet_parts(ob: Obstacle, style: Style, rng: np.random.Generator) -> list[Part]:
    """A wooden pallet (blocks and deck boards), loaded with wrapped cartons if it is tall."""
    center, length, depth, yaw = _frame(ob)
    wood = []
    for x in (-length / 2 + 0.07, 0.0, length / 2 - 0.07):
        for y in (-depth / 2 + 0.07, 0.0, depth / 2 - 0.07):
            wood.append(_box((0.14, 0.14, 0.1), (x, y, 0.05)))
    for i in range(5):
        y = -depth / 2 + 0.05 + i * (depth - 0.1) / 4
        wood.append(_box((length, 0.1, 0.05), (0.0, y, 0.125)))
    parts = [Part("pallet", _placed(wood, center, yaw), _rgba(style.pallet_color))]
    if ob.height > 0.3:
        load_h = ob.height - 0.15
        c = style.box_colors[int(rng.integers(0, len(style.box_colors)))]
        cartons = [
            _box(
                (length / 2 - 0.04, depth / 2 - 0.04, load_h),
                (sx * length / 4, sy * depth / 4, 0.15 + load_h / 2),
            )
            for sx in (-1, 1)
            for sy in (-1, 1)
        ]
        parts.append(Part("goods", _placed(cartons, center, yaw), _rgba(c)))
    return parts


def wall_parts(
    arena: Arena, style: Style | None, height: float = 1.2, thickness: float = 0.2
) -> list[Part]:
    """The four arena walls, standing just outside the arena rectangle."""
    x0, x1, y0, y1 = arena.x_min, arena.x_max, arena.y_min, arena.y_max
    t = thickness
    w = x1 - x0 + 2 * t
    walls = [
        _box((w, t, height), ((x0 + x1) / 2, y0 - t / 2, height / 2)),
        _box((w, t, height), ((x0 + x1) / 2, y1 + t / 2, height / 2)),
        _box((t, y1 - y0, height), (x0 - t / 2, (y0 + y1) / 2, height / 2)),
        _box((t, y1 - y0, height), (x1 + t / 2, (y0 + y1) / 2, height / 2)),
    ]
    color = _rgba(style.wall_color) if style else (0.75, 0.75, 0.75, 1.0)
    return [Part("wall", trimesh.util.concatenate(walls), color)]


def zone_parts(regions: tuple[Region, ...] | list[Region]) -> list[Part]:
    """Painted floor markings: thin discs (circles) and slabs (rectangles, polygons)."""
    parts = []
    for r in regions:
        if r.shape is Shape.CIRCLE:
            m = trimesh.creation.cylinder(radius=r.radius, height=ZONE_THICKNESS, sections=64)
            m.apply_translation((r.center[0], r.center[1], ZONE_THICKNESS / 2))
        elif r.shape is Shape.RECT:
            m = _box(
                (r.size[0], r.size[1], ZONE_THICKNESS),
                (r.center[0], r.center[1], ZONE_THICKNESS / 2),
            )
        else:
            poly = trimesh.path.polygons.Polygon(r.as_polygon())
            m = trimesh.creation.extrude_polygon(poly, ZONE_THICKNESS)
        parts.append(Part(f"zone_{r.name}", m, tuple(float(c) for c in r.color)))  # type: ignore[arg-type]
    return parts


def robot_parts() -> list[Part]:
    """The robot in its own frame (x forward): an orange disc base and a dark heading bar."""
    base = trimesh.creation.cylinder(radius=0.3, height=0.3, sections=32)
    base.apply_translation((0.0, 0.0, 0.17))
    marker = trimesh.util.concatenate(
        [
            _box((0.3, 0.1, 0.04), (0.14, 0.0, 0.34)),
            _box((0.08, 0.26, 0.04), (0.25, 0.0, 0.34)),
        ]
    )
    return [
        Part("robot_base", base, ROBOT_BODY_COLOR),
        Part("robot_marker", marker, ROBOT_MARKER_COLOR),
    ]


def floor_texture(style: Style, arena: Arena, px_per_m: int = FLOOR_PX_PER_M) -> np.ndarray:
    """Procedural floor image (RGB uint8, row 0 = north edge) for the arena."""
    rng = np.random.default_rng([style.texture_seed, 1])
    w = int(round((arena.x_max - arena.x_min) * px_per_m))
    h = int(round((arena.y_max - arena.y_min) * px_per_m))
    coarse = cv2.resize(
        rng.normal(0.0, 1.0, (h // 160 + 2, w // 160 + 2)), (w, h), interpolation=cv2.INTER_CUBIC
    )
    medium = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)), (0, 0), 3.0) * 3.0
    fine = rng.normal(0.0, 0.5, (h, w))
    shade = 1.0 + style.floor_noise * (0.6 * coarse + 0.25 * medium + 0.15 * fine)
    img = np.clip(np.asarray(style.floor_color)[None, None, :] * shade[..., None], 0.0, 1.0)
    yy, xx = np.mgrid[0:h, 0:w] / px_per_m
    if style.floor_pattern == "tiles":
        tile = ((np.floor(xx) + np.floor(yy)) % 2)[..., None]
        img = img * (0.92 + 0.08 * tile)
        grout = (np.mod(xx, 1.0) < 0.03) | (np.mod(yy, 1.0) < 0.03)
        img[grout] *= 0.75
    else:
        joints = (np.mod(xx, 5.0) < 0.02) | (np.mod(yy, 5.0) < 0.02)
        img[joints] *= 0.8
    # Lane lines: a painted band 0.5 m inside the walls.
    d = np.minimum.reduce([xx, yy, w / px_per_m - xx, h / px_per_m - yy])
    img[(d > 0.45) & (d < 0.55)] = style.lane_color
    return np.round(img * 255.0).astype(np.uint8)


def floor_part(arena: Arena, style: Style | None) -> Part:
    """The arena floor: a textured quad at z = 0."""
    x0, x1, y0, y1 = arena.x_min, arena.x_max, arena.y_min, arena.y_max
    v = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    m = trimesh.Trimesh(vertices=v, faces=[[0, 1, 2], [0, 2, 3]], process=False)
    if style is None:
        return Part("floor", m, (0.55, 0.55, 0.55, 1.0))
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    return Part("floor", m, (1.0, 1.0, 1.0, 1.0), uv=uv, texture=floor_texture(style, arena))


def ground_part(arena: Arena, margin: float = 30.0) -> Part:
    """A dark ground plane around the arena, slightly below the floor."""
    x0, x1 = arena.x_min - margin, arena.x_max + margin
    y0, y1 = arena.y_min - margin, arena.y_max + margin
    v = np.array([[x0, y0, -0.02], [x1, y0, -0.02], [x1, y1, -0.02], [x0, y1, -0.02]])
    m = trimesh.Trimesh(vertices=v, faces=[[0, 1, 2], [0, 2, 3]], process=False)
    return Part("ground", m, GROUND_COLOR)


def obstacle_parts(ob: Obstacle, style: Style, rng: np.random.Generator) -> list[Part]:
    """The 3-D model of one obstacle, chosen by its kind and the layout's rack style."""
    if ob.kind == "pallet":
        return pallet_parts(ob, style, rng)
    if ob.kind == "shelf" or style.rack_style == "gondola":
        return gondola_parts(ob, style, rng)
    if ob.kind == "rack":
        return pallet_rack_parts(ob, style, rng)
    poly = trimesh.path.polygons.Polygon(ob.polygon)
    m = trimesh.creation.extrude_polygon(poly, ob.height)
    return [Part(ob.kind, m, _rgba(style.wall_color))]


def scene_parts(layout: Layout) -> list[Part]:
    """Every static part of a layout: ground, floor, walls, obstacles and zone markings."""
    if layout.style is None:
        raise ValueError(f"layout {layout.layout_id} has no style; it cannot be rendered")
    rng = np.random.default_rng([layout.style.texture_seed, 2])
    parts = [ground_part(layout.arena), floor_part(layout.arena, layout.style)]
    parts += wall_parts(layout.arena, layout.style)
    for ob in layout.obstacles:
        parts += obstacle_parts(ob, layout.style, rng)
    parts += zone_parts(layout.regions)
    return parts


def export_glb(layout: Layout, path: str | os.PathLike[str]) -> Path:
    """Write the static scene of ``layout`` as a binary glTF file (atomically)."""
    out = Path(path)
    if not out.parent.is_dir():
        raise FileNotFoundError(f"directory {out.parent} does not exist")
    scene = trimesh.Scene()
    for i, part in enumerate(scene_parts(layout)):
        mesh = part.mesh.copy()
        if part.texture is not None and part.uv is not None:
            material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(part.texture))
            mesh.visual = trimesh.visual.TextureVisuals(uv=part.uv, material=material)
        else:
            rgba = np.round(np.asarray(part.color) * 255).astype(np.uint8)
            mesh.visual = trimesh.visual.ColorVisuals(
                mesh, vertex_colors=np.tile(rgba, (len(mesh.vertices), 1))
            )
        scene.add_geometry(mesh, node_name=f"{part.name}_{i}", geom_name=f"{part.name}_{i}")
    write_atomic(out, scene.export(file_type="glb"))
    return out
