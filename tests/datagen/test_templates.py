"""STL task templates: pools, drawing rules, held-out disjointness, task specs, start poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from datagen.templates import (
    EVEN,
    HELDOUT_POOL,
    ODD,
    POOLS,
    TRAIN_POOL,
    TaskSpec,
    Template,
    TemplateError,
    Window,
    drawn_problems,
    find_template,
    make_task,
    sample_start_pose,
    sample_task,
    training_length_range,
    window_lengths,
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


def _windows(task: TaskSpec) -> list[tuple[str, int]]:
    return [
        ("G" if isinstance(n, stl.Always) else "F", n.b - n.a)
        for n in task.formula.walk()
        if isinstance(n, stl.Temporal)
    ]


def test_training_windows_have_one_parity_per_operator() -> None:
    for task in _sample_many("train", 40, seed=2):
        for op, n in _windows(task):
            assert n % 2 == (0 if op == "G" else 1), task.canonical


def test_shared_skeletons_draw_the_other_parity_in_the_held_out_pool() -> None:
    shared = {
        "heldout/single-F/00",
        "heldout/single-G/00",
        "heldout/only-AND/00",
        "heldout/only-OR/02",
    }
    skeletons = {t.skeleton for t in TRAIN_POOL}
    assert {t.template_id for t in HELDOUT_POOL if t.skeleton in skeletons} == shared
    for task in _sample_many("heldout", 40, seed=2):
        if task.template_id in shared:
            for op, n in _windows(task):
                assert n % 2 == (1 if op == "G" else 0), task.canonical


def test_held_out_window_lengths_lie_inside_the_training_range() -> None:
    train, held = window_lengths("train"), window_lengths("heldout")
    assert set(held) <= set(train)
    for key, lengths in held.items():
        assert min(train[key]) <= min(lengths) and max(lengths) <= max(train[key]), key
    # What the old pools did: held-out single-F 3-9 under training's 10+, G 1-4 under 5-8.
    assert min(held[("single-F", "F")]) > min(train[("single-F", "F")])
    assert training_length_range("single-G", "G") == (0, 8)
    for task in _sample_many("heldout", 40, seed=5):
        for op, n in _windows(task):
            lo, hi = training_length_range(task.subset, op)  # type: ignore[misc]
            assert lo < n < hi or n in window_lengths("train")[(task.subset, op)], task.canonical
            assert lo <= n <= hi


def test_drawn_problems_accepts_draws_and_names_what_is_wrong() -> None:
    for pool in POOLS:
        for task in _sample_many(pool, 20, seed=6):
            assert drawn_problems(task.template_id, task.formula) == [], task.canonical
    odd = stl.parse("F[30,35](agent in A)")  # a training single-F length
    assert drawn_problems("train/single-F/01", odd) == []
    problems = drawn_problems("heldout/single-F/00", odd)
    assert problems and "not one that template heldout/single-F/00 draws" in problems[0]
    assert any("train/single-F/01 of the train pool" in p for p in problems)
    long = stl.parse("F[10,60](agent in A)")  # length 50: beyond every training F window
    assert any(
        "outside the training lengths of single-F F windows (3..45)" in p
        for p in (drawn_problems("heldout/single-F/00", long))
    )
    assert drawn_problems("nope/single-F/00", odd) == ["unknown template id 'nope/single-F/00'"]


def test_window_parity_rules_are_checked() -> None:
    assert Window((0, 0), (3, 9), parity=ODD).lengths == (3, 5, 7, 9)
    assert Window((0, 0), (3, 9), parity=EVEN).lengths == (4, 6, 8)
    with pytest.raises(TemplateError, match="parity"):
        Window((0, 0), (3, 3), parity=EVEN)
    with pytest.raises(TemplateError, match="parity"):
        Window((0, 0), (3, 9), parity=2)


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
