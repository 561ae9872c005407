"""STL task templates: pools, drawing rules, held-out disjointness, task specs, start poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from datagen.templates import (
    HELDOUT_POOL,
    POOLS,
    TRAIN_POOL,
    TaskSpec,
    Template,
    TemplateError,
    Window,
    find_template,
    make_task,
    sample_start_pose,
    sample_task,
)
from schemas import stl
from schemas.geometry import Arena, Obstacle, ObstacleField, Region

FIG3 = [
    "F[11,15](agent in C)",
    "G[19,22](agent in B)",
    "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)",
    "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)"
    " and F[32,77](agent in A)",
    "(F[2,19](agent in C) or G[15,18](agent in B))"
    " and (G[53,54](agent in D) or G[50,53](agent in D))",
    "(F[18,26](agent in D) or G[25,26](agent in C))"
    " and (F[34,76](agent in B) or G[67,71](agent in D)) and F[14,27](agent in C)",
    "F[13,19](agent in B) and G[71,72](agent in D)",
]


@dataclass(frozen=True)
class HandLayout:
    arena: Arena
    obstacles: tuple[Obstacle, ...]
    regions: tuple[Region, ...]


@pytest.fixture(scope="module")
def layout() -> HandLayout:
    return HandLayout(
        Arena(),
        tuple(Obstacle.box("rack", (0.0, y), (14.0, 1.2), 2.0) for y in (-5.0, 0.0, 5.0)),
        (
            Region.circle("A", (-6, -7.5), 0.9),
            Region.rect("B", (6, -2.5), (1.6, 1.6)),
            Region.circle("C", (-2, 2.5), 0.9),
            Region.rect("D", (5, 7.5), (2.0, 1.4)),
        ),
    )


def _sample_many(pool: str, n: int, seed: int) -> list[TaskSpec]:
    rng = np.random.default_rng(seed)
    return [sample_task(pool, subset, rng) for subset in stl.SUBSETS for _ in range(n)]


def test_pools_cover_every_subset_with_distinct_ids() -> None:
    ids = [t.template_id for pool in POOLS.values() for t in pool]
    assert len(ids) == len(set(ids))
    for name, pool in POOLS.items():
        assert {t.subset for t in pool} == set(stl.SUBSETS)
        for t in pool:
            assert t.template_id.startswith(f"{name}/{t.subset}/")
            assert find_template(t.template_id) is t


def test_sampled_tasks_are_well_formed_and_admitted_by_their_template() -> None:
    for pool in POOLS:
        for task in _sample_many(pool, 40, seed=1):
            f = task.formula
            assert stl.classify_subset(f) == task.subset
            assert task.canonical == str(stl.canonical(f))
            assert stl.parse(task.canonical) == stl.canonical(f)
            for node in f.walk():
                if isinstance(node, stl.Temporal):
                    assert 0 <= node.a <= node.b <= 80
            assert set(f.regions) <= set("ABCD")
            template = find_template(task.template_id)
            assert template.pool == pool and template.subset == task.subset
            assert template.admits(f)


def test_g_windows_are_short_and_pools_use_disjoint_lengths() -> None:
    for pool, (lo, hi) in (("train", (5, 8)), ("heldout", (1, 4))):
        for task in _sample_many(pool, 30, seed=2):
            for node in task.formula.walk():
                if isinstance(node, stl.Always):
                    assert lo <= node.b - node.a <= hi, (pool, task.canonical)


def test_paper_fig3_formulas_are_held_out_only() -> None:
    for text in FIG3:
        f = stl.parse(text)
        assert any(t.admits(f) for t in HELDOUT_POOL), text
        assert not any(t.admits(f) for t in TRAIN_POOL), text


def test_no_sampled_formula_is_admitted_by_the_other_pool() -> None:
    train = _sample_many("train", 60, seed=3)
    held = _sample_many("heldout", 60, seed=4)
    assert not {t.canonical for t in train} & {t.canonical for t in held}
    for task in train:
        assert not any(t.admits(task.formula) for t in HELDOUT_POOL), task.canonical
    for task in held:
        assert not any(t.admits(task.formula) for t in TRAIN_POOL), task.canonical


def test_sampling_is_reproducible_from_the_generator(layout: HandLayout) -> None:
    a = [sample_task("heldout", "and-or", np.random.default_rng(7), layout) for _ in range(3)]
    b = [sample_task("heldout", "and-or", np.random.default_rng(7), layout) for _ in range(3)]
    assert a == b
    c = sample_task("heldout", "and-or", np.random.default_rng(8), layout)
    assert c.canonical != a[0].canonical or c.start_pose != a[0].start_pose


def test_exclude_skips_formulas_and_fails_clearly_when_all_are_excluded() -> None:
    narrow = (
        Template(
            "x/single-F/00", "single-F", "F[{a0},{b0}](agent in {R1})", (Window((5, 5), (3, 3)),)
        ),
    )
    every = {f"F[5,8](agent in {z})" for z in "ABCD"}
    rng = np.random.default_rng(0)
    for _ in range(10):
        task = sample_task(narrow, "single-F", rng, exclude=every - {"F[5,8](agent in C)"})
        assert task.canonical == "F[5,8](agent in C)"
    with pytest.raises(TemplateError, match="excluded"):
        sample_task(narrow, "single-F", rng, exclude=every, max_tries=50)


def test_bad_requests_and_templates_raise_clear_errors() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(TemplateError, match="unknown template pool"):
        sample_task("nope", "single-F", rng)
    with pytest.raises(TemplateError, match="unknown subset"):
        sample_task("train", "single-X", rng)
    with pytest.raises(TemplateError, match="window rules"):
        Template("x/single-F/00", "single-F", "F[{a0},{b0}](agent in {R1})", ())
    with pytest.raises(TemplateError, match="must be"):
        Template(
            "single-F/00", "single-F", "F[{a0},{b0}](agent in {R1})", (Window((0, 1), (1, 2)),)
        )
    with pytest.raises(TemplateError, match="lo <= hi"):
        Window((5, 1), (1, 2))


def test_task_spec_validates_its_fields() -> None:
    f = stl.parse("F[1,5](agent in A) or G[3,4](agent in B)")
    task = make_task(f, (1.0, 2.0, 4.0))
    assert task.subset == "only-OR" and task.canonical == str(stl.canonical(f))
    assert -np.pi < task.start_pose[2] <= np.pi  # yaw wrapped
    with pytest.raises(TemplateError, match="subset"):
        TaskSpec("manual", "single-F", f, task.canonical)
    with pytest.raises(TemplateError, match="canonical"):
        TaskSpec("manual", "only-OR", f, "F[1,5](agent in A)")
    with pytest.raises(TemplateError, match="horizon"):
        make_task(f, horizon=4)
    with pytest.raises(TemplateError, match="positive"):
        make_task(f, d_max=0.0)
    assert task.with_start_pose((0, 0, 0)).start_pose == (0.0, 0.0, 0.0)


def test_start_poses_are_free_outside_zones_and_reproducible(layout: HandLayout) -> None:
    field = ObstacleField(layout.obstacles)
    rng = np.random.default_rng(5)
    poses = [sample_start_pose(layout, rng) for _ in range(200)]
    xy = np.array([p[:2] for p in poses])
    assert np.all(field.clearance(xy) >= 0.5 - 1e-9)
    assert np.all(layout.arena.signed_distance(xy) >= 0.5 - 1e-9)
    for region in layout.regions:
        assert np.all(region.signed_distance(xy) < -0.3)
    yaws = np.array([p[2] for p in poses])
    assert yaws.min() < -2.0 and yaws.max() > 2.0  # yaw spans the circle
    again = np.random.default_rng(5)
    assert [sample_start_pose(layout, again) for _ in range(200)] == poses


def test_start_pose_fails_clearly_in_a_full_arena() -> None:
    full = HandLayout(
        Arena(-2, 2, -2, 2),
        (Obstacle.box("wall", (0, 0), (4, 4), 1.0),),
        (Region.circle("A", (0, 0), 0.5),),
    )
    with pytest.raises(TemplateError, match="no free start pose"):
        sample_start_pose(full, np.random.default_rng(0), max_tries=512)
