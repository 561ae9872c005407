"""Layout generation: validity, determinism, family predicates, validators."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from datagen.layout_checks import (
    free_grid,
    geometric_coverage,
    layout_family_of,
    zone_clearance,
    zones_gap,
)
from datagen.layouts import (
    FAMILIES,
    Layout,
    LayoutConfig,
    LayoutError,
    generate_layout,
    layout_problems,
)
from schemas.geometry import Obstacle, Region, Shape

CFG = LayoutConfig()


#: Layouts per family the tests draw (a layout takes about 0.1 s to generate).
PER_FAMILY = 25


@pytest.fixture(scope="module")
def corpus() -> dict[str, list[Layout]]:
    return {fam: [generate_layout(fam, s) for s in range(PER_FAMILY)] for fam in FAMILIES}


@pytest.mark.slow
def test_family_predicates_hold_over_many_layouts() -> None:
    for fam in FAMILIES:
        for s in range(PER_FAMILY, 100):
            lay = generate_layout(fam, s)
            stripped = Layout(lay.layout_id, "?", lay.arena, lay.obstacles, lay.regions)
            assert layout_family_of(stripped) == fam, lay.layout_id


def test_family_predicates_are_mutually_exclusive(corpus: dict[str, list[Layout]]) -> None:
    for fam, layouts in corpus.items():
        for lay in layouts:
            stripped = Layout(lay.layout_id, "?", lay.arena, lay.obstacles, lay.regions)
            assert layout_family_of(stripped) == fam, lay.layout_id


def test_every_accepted_layout_is_valid(corpus: dict[str, list[Layout]]) -> None:
    for layouts in corpus.values():
        for lay in layouts:
            assert layout_problems(lay, CFG) == []
            names = {r.name: r for r in lay.regions}
            assert names["A"].shape is Shape.CIRCLE and names["C"].shape is Shape.CIRCLE
            assert names["B"].shape is Shape.RECT and names["B"].size[0] == names["B"].size[1]
            assert names["D"].shape is Shape.RECT and names["D"].size[0] != names["D"].size[1]
            assert names["A"].color[:3] == names["B"].color[:3]
            assert names["C"].color[1] > names["C"].color[0]
            for r in lay.regions:
                assert zone_clearance(r, lay.obstacles, lay.arena) >= CFG.robot_radius


def test_layout_ids_unique_and_stable(corpus: dict[str, list[Layout]]) -> None:
    ids = [lay.layout_id for layouts in corpus.values() for lay in layouts]
    assert len(set(ids)) == len(ids)
    assert corpus["ood2"][7].layout_id == "ood2-000007"


def test_same_seed_same_layout() -> None:
    for fam in FAMILIES:
        assert generate_layout(fam, 11) == generate_layout(fam, 11)
        assert generate_layout(fam, 11) != generate_layout(fam, 12)
    a = generate_layout("id", np.random.default_rng(5))
    b = generate_layout("id", np.random.default_rng(5))
    assert a == b


def test_ood3_style_ranges_disjoint_from_id(corpus: dict[str, list[Layout]]) -> None:
    amb_id = [lay.style.ambient for lay in corpus["id"]]
    amb_ood3 = [lay.style.ambient for lay in corpus["ood3"]]
    assert max(amb_ood3) < min(amb_id)
    blue_id = [lay.style.light_color[2] for lay in corpus["id"]]
    blue_ood3 = [lay.style.light_color[2] for lay in corpus["ood3"]]
    assert max(blue_ood3) < min(blue_id)
    assert {lay.style.floor_pattern for lay in corpus["ood3"]}.isdisjoint(
        {lay.style.floor_pattern for lay in corpus["id"]}
    )


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="unknown layout family"):
        generate_layout("ood9", 0)
    with pytest.raises(ValueError, match="seed"):
        generate_layout("id", -1)
    with pytest.raises(ValueError, match="rect_short"):
        LayoutConfig(rect_short=(1.5, 2.5))
    with pytest.raises(ValueError, match="coverage"):
        LayoutConfig(coverage="none")


def test_impossible_config_raises_layout_error() -> None:
    # Aisles narrower than any zone: nothing can be placed.
    cfg = LayoutConfig(aisle_width=(1.0, 1.1), max_attempts=3, zone_attempts=5)
    with pytest.raises(LayoutError, match="3 attempts"):
        generate_layout("id", 0, cfg)


def test_validators_reject_broken_layouts() -> None:
    lay = generate_layout("id", 4)
    rack = next(o for o in lay.obstacles if o.kind == "rack")
    c = rack.polygon.mean(axis=0)
    # A zone on top of a rack.
    on_rack = dataclasses.replace(lay.region("A"), center=(float(c[0]), float(c[1])))
    bad = dataclasses.replace(lay, regions=(on_rack,) + lay.regions[1:])
    assert any("zone A" in p for p in layout_problems(bad, CFG))
    # Two zones overlapping.
    b = lay.region("B")
    twin = dataclasses.replace(lay.region("A"), center=b.center)
    bad = dataclasses.replace(lay, regions=(twin,) + lay.regions[1:])
    assert any("zones A and B" in p for p in layout_problems(bad, CFG))
    # A wall across the whole arena cuts the free space in two.
    racks = tuple(o for o in lay.obstacles if o.kind == "rack")
    fence = Obstacle.box("wall", (0.0, -8.0), (20.0, 0.3), 1.0)
    assert layout_problems(dataclasses.replace(lay, obstacles=racks), CFG) == []
    bad = dataclasses.replace(lay, obstacles=racks + (fence,))
    assert layout_problems(bad, CFG) == [
        "free space is not one connected component containing every zone"
    ]
    # No cameras: coverage cannot hold.
    assert any("camera" in p for p in layout_problems(dataclasses.replace(lay, cameras=()), CFG))
    # Cameras looking at a corner only.
    one = dataclasses.replace(lay, cameras=lay.cameras[:1])
    assert any("seen by no camera" in p for p in layout_problems(one, CFG))


def test_zone_geometry_helpers() -> None:
    a = Region.circle("A", (0.0, 0.0), 1.0)
    b = Region.rect("B", (3.0, 0.0), (2.0, 2.0))
    assert zones_gap(a, b) == pytest.approx(1.0, abs=0.02)
    assert zones_gap(a, Region.circle("C", (0.5, 0.0), 1.0)) < 0


def test_geometric_coverage_detects_occlusion() -> None:
    lay = generate_layout("id", 2)
    cam = lay.cameras[0]
    eye = cam.world_from_camera[:3, 3]
    target = np.array([[eye[0] + 3.0, eye[1] - 3.0]])
    assert geometric_coverage([cam], [], target).all()
    blocker = Obstacle.box("rack", (eye[0] + 2.0, eye[1] - 2.0), (0.6, 0.6), 5.0)
    assert not geometric_coverage([cam], [blocker], target).any()


def test_free_grid_respects_radius() -> None:
    lay = generate_layout("ood3", 1)
    grid = free_grid(lay.arena, lay.obstacles, 0.3, 0.1)
    pts = grid.points()
    from schemas.geometry import ObstacleField

    clearance = ObstacleField(lay.obstacles).clearance(pts)
    assert clearance.min() > 0.3 - 0.03
    assert lay.arena.signed_distance(pts).min() > 0.3 - 0.03


def test_too_few_cameras_fail_with_a_hint():
    from datagen.cameras import CameraRigConfig
    from datagen.layouts import LayoutConfig, LayoutError, generate_layout

    cfg = LayoutConfig(max_attempts=5, cameras=CameraRigConfig(num_cameras=1))
    with pytest.raises(LayoutError, match="use 4 or more"):
        generate_layout("id", 0, cfg)
