"""Rendering: calibration, determinism, coverage on rendered depth, robot compositing, GLB."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from datagen.assets import ROBOT_BODY_COLOR, ZONE_THICKNESS, export_glb
from datagen.cameras import CameraModel, intrinsics
from datagen.layout_checks import (
    free_grid,
    geometric_coverage,
)
from datagen.layout_types import box_frame
from datagen.layouts import (
    FAMILIES,
    LayoutConfig,
    generate_layout,
)
from datagen.render import SceneRenderer, View, render_static, visible_in_views


@pytest.fixture(scope="module")
def scene() -> tuple:
    layout = generate_layout("id", 5)
    renderer = SceneRenderer(layout)
    views = renderer.render_static()
    yield layout, renderer, views
    renderer.close()


def _sample(view: View, point: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    uv, z = view.camera.project(point[None, :])
    u, v = np.round(uv[0]).astype(int)
    if not (0 <= u < view.camera.width and 0 <= v < view.camera.height):
        return None
    return view.rgb[v, u].astype(float), float(view.depth[v, u]), float(z[0])


def test_views_have_expected_shapes(scene: tuple) -> None:
    layout, _, views = scene
    assert len(views) == 4
    for i, v in enumerate(views):
        assert v.camera.name == f"cam{i}"
        assert v.rgb.shape == (480, 720, 3) and v.rgb.dtype == np.uint8
        assert v.depth.shape == (480, 720)
        # Straight-down cameras at about 10 m: floor depth between ~9 and ~15 m.
        assert 8.0 < float(np.median(v.depth)) < 16.0


def test_zone_centres_land_on_zone_colour_at_zone_depth(scene: tuple) -> None:
    layout, _, views = scene
    checked = 0
    for r in layout.regions:
        centre = np.array([r.center[0], r.center[1], ZONE_THICKNESS])
        for v in views:
            s = _sample(v, centre)
            clear = geometric_coverage([v.camera], layout.obstacles, centre[None, :2])[0]
            if s is None or not clear:
                continue
            rgb, depth, expected = s
            assert depth == pytest.approx(expected, abs=0.02)
            if r.name in ("A", "B"):  # white: bright and grey
                assert rgb.min() > 170 and rgb.max() - rgb.min() < 30
            else:  # green
                assert rgb[1] > rgb[0] + 60 and rgb[1] > rgb[2] + 60
            checked += 1
    assert checked >= 8


def test_rack_post_tops_land_at_rack_height_depth(scene: tuple) -> None:
    layout, _, views = scene
    checked = 0
    for ob in layout.obstacles:
        if ob.kind != "rack":
            continue
        f = box_frame(ob)
        c, s = np.cos(f.yaw), np.sin(f.yaw)
        for sx in (-1, 1):
            for sy in (-1, 1):
                lx, ly = sx * (f.length / 2 - 0.045), sy * (f.depth / 2 - 0.045)
                top = np.array(
                    [f.center[0] + c * lx - s * ly, f.center[1] + s * lx + c * ly, ob.height]
                )
                for v in views:
                    smp = _sample(v, top)
                    if smp is None:
                        continue
                    _, depth, expected = smp
                    assert depth == pytest.approx(expected, abs=0.03)
                    checked += 1
    assert checked >= 12


def test_same_seed_identical_pixels(scene: tuple) -> None:
    layout, _, views = scene
    again = render_static(generate_layout("id", 5))
    for a, b in zip(views, again, strict=True):
        assert a.camera == b.camera
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)
    other = render_static(generate_layout("id", 6))
    assert not np.array_equal(views[0].rgb, other[0].rgb)


@pytest.mark.parametrize("family", FAMILIES)
def test_rendered_coverage_holds_for_accepted_layouts(family: str) -> None:
    cfg = LayoutConfig()
    for seed in (0, 1):
        layout = generate_layout(family, seed, cfg)
        views = render_static(layout)
        pts = free_grid(
            layout.arena, layout.obstacles, cfg.robot_radius, cfg.coverage_cell
        ).points()
        seen = visible_in_views(views, pts)
        assert seen.all(), f"{layout.layout_id}: {(~seen).sum()} cells unseen"


def test_rendered_coverage_detects_hidden_floor(scene: tuple) -> None:
    layout, _, views = scene
    rack = next(o for o in layout.obstacles if o.kind == "rack")
    under = rack.polygon.mean(axis=0)[None, :]  # floor under a rack: never visible
    assert not visible_in_views(views, under).any()


def test_generation_with_rendered_coverage() -> None:
    layout = generate_layout("ood3", 2, LayoutConfig(coverage="rendered"))
    assert layout.family == "ood3"


def test_robot_composite_matches_full_render(scene: tuple) -> None:
    layout, renderer, views = scene
    poses = [(*layout.region("A").center, 0.3), (*layout.region("D").center, -2.0)]
    body = np.array(ROBOT_BODY_COLOR[:3]) * 255
    for pose in poses:
        comp = renderer.render_robot_frame(views, pose, composite=True)
        full = renderer.render_robot_frame(views, pose, composite=False)
        for c, f in zip(comp, full, strict=True):
            diff = np.any(c.rgb != f.rgb, axis=-1).mean()
            assert diff < 1e-4
            assert np.allclose(c.depth, f.depth, atol=1e-3)
        # The robot shows up where the calibration says it is.
        base = np.array([pose[0] - 0.2 * np.cos(pose[2]), pose[1] - 0.2 * np.sin(pose[2]), 0.32])
        hits = 0
        for c, s in zip(comp, views, strict=True):
            smp = _sample(c, base)
            clear = geometric_coverage([c.camera], layout.obstacles, base[None, :2])[0]
            if smp is None or not clear:
                continue
            rgb, depth, expected = smp
            assert depth == pytest.approx(expected, abs=0.05)
            assert np.abs(rgb - body).max() < 110 and rgb[0] > rgb[2] + 80
            assert _sample(s, base)[1] > depth + 0.2  # the static view has floor there
            hits += 1
        assert hits >= 1
    # Static views are not modified by compositing.
    assert np.array_equal(views[0].rgb, render_static(layout)[0].rgb)


def test_robot_outside_every_view_leaves_images_unchanged(scene: tuple) -> None:
    _, renderer, views = scene
    out = renderer.render_robot_frame(views, (500.0, 500.0, 0.0))
    for a, b in zip(out, views, strict=True):
        assert np.array_equal(a.rgb, b.rgb)
    with pytest.raises(ValueError, match="pose"):
        renderer.render_robot_frame(views, (0.0, float("nan"), 0.0))


def test_camera_model_projection_and_validation() -> None:
    k = intrinsics(720, 480, 90.0)
    assert k[1, 1] == pytest.approx(240.0) and k[0, 2] == pytest.approx(359.5)
    t = np.eye(4)
    t[:3, :3] = np.diag([1.0, -1.0, -1.0])
    t[:3, 3] = (1.0, 2.0, 10.0)
    cam = CameraModel("cam0", 720, 480, k, t)
    uv, z = cam.project(np.array([[1.0, 2.0, 0.0], [2.0, 2.0, 0.0], [1.0, 3.0, 5.0]]))
    assert np.allclose(uv[0], (359.5, 239.5)) and z[0] == pytest.approx(10.0)
    assert uv[1, 0] > 359.5  # +x world is image right
    assert uv[2, 1] < 239.5 and z[2] == pytest.approx(5.0)  # +y world (north) is image up
    with pytest.raises(ValueError, match="3×3"):
        CameraModel("cam0", 720, 480, np.eye(2), t)
    with pytest.raises(ValueError, match="shape"):
        cam.project(np.zeros((3, 2)))


def test_export_glb_roundtrip(tmp_path) -> None:
    layout = generate_layout("ood2", 1)
    path = export_glb(layout, tmp_path / "scene.glb")
    loaded = trimesh.load(path)
    assert len(loaded.geometry) > 5
    lo, hi = loaded.bounds
    assert lo[0] < layout.arena.x_min and hi[0] > layout.arena.x_max
    assert hi[2] == pytest.approx(max(o.height for o in layout.obstacles), abs=0.3) or hi[2] > 1.0
    with pytest.raises(FileNotFoundError):
        export_glb(layout, tmp_path / "missing" / "scene.glb")
