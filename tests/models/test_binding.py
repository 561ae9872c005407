"""The formula encoding knows order and place; K candidates train and are chosen exactly."""

from __future__ import annotations

import pytest
import torch

from loaders.collate import collate_episodes
from models.candidates import choose_candidates
from models.config import LossConfig
from models.losses import composite_loss, obstacle_loss, swept_points
from models.smsp import build_model
from models.zones import (
    NUM_ZONE_ROWS,
    predicted_regions,
    token_zone_weights,
    zone_error_m,
    zone_index,
    zone_table,
)
from schemas.geometry import Region
from schemas.stl import parse, structural_tokens
from tests.models.test_model import REGIONS, make_items, small_config

torch.set_num_threads(1)

SWAPPABLE = "F[10,20](agent in A) and F[50,60](agent in B)"
SWAPPED = "F[10,20](agent in B) and F[50,60](agent in A)"


def _batch_of(text: str, **kw) -> dict:
    items = make_items(1, seed=3, formulas=(text,), **kw)
    return collate_episodes(items)


def _encoding(config, text: str) -> tuple[torch.Tensor, torch.Tensor]:
    model = build_model("smsp", config, seed=0).eval()
    with torch.no_grad():
        mem = model.encode(_batch_of(text))
    return mem.formula_embedding, mem.buckets


def test_eq7_alone_cannot_tell_which_window_goes_with_which_zone():
    cls_a, buckets_a = _encoding(small_config(), SWAPPABLE)
    cls_b, buckets_b = _encoding(small_config(), SWAPPED)
    assert torch.allclose(cls_a, cls_b, atol=1e-5)
    assert torch.equal(buckets_a, buckets_b)


@pytest.mark.parametrize(
    "flags",
    [
        {"tree_positions": True},
        {"bind_zones": True, "encoder": "geometry"},
    ],
)
def test_swapping_the_zones_of_two_windows_changes_the_encoding(flags):
    cls_a, _ = _encoding(small_config(**flags), SWAPPABLE)
    cls_b, _ = _encoding(small_config(**flags), SWAPPED)
    assert not torch.allclose(cls_a, cls_b, atol=1e-4)


def test_window_bounds_on_the_step_basis_tell_windows_apart():
    config = small_config(window_steps=True)
    a, _ = _encoding(config, "F[10,20](agent in A)")
    b, _ = _encoding(config, "F[10,21](agent in A)")
    assert not torch.allclose(a, b, atol=1e-4)


def test_bound_zones_follow_the_map_not_the_name():
    """The geometry model given the same formula on a map with zone A moved: the formula's
    encoding moves with it."""
    config = small_config(bind_zones=True, encoder="geometry")
    model = build_model("smsp", config, seed=0).eval()
    batch = _batch_of("F[10,20](agent in A)")
    moved = dict(batch)
    moved["regions"] = [
        [Region.circle("A", (4.0, -3.0), 1.0) if r.name == "A" else r for r in REGIONS]
    ]
    with torch.no_grad():
        a = model.encode(batch).formula_embedding
        b = model.encode(moved).formula_embedding
    assert not torch.allclose(a, b, atol=1e-4)


def test_token_zone_weights_bind_atoms_and_their_temporal_operators():
    tokens = structural_tokens(
        parse("(F[1,5](agent in A) or G[2,4](agent in B)) and F[3,9](agent in A or agent in C)")
    )
    weights = token_zone_weights([tokens], len(tokens))[0]
    ops = [t.op for t in tokens]
    assert ops[0] == "and" and weights[0].sum() == 0
    for j, tok in enumerate(tokens):
        if tok.op == "atom":
            assert weights[j, zone_index(tok.region)] == 1.0
    last_f = max(j for j, t in enumerate(tokens) if t.op == "F")
    assert torch.allclose(weights[last_f, zone_index("A")], torch.tensor(0.5))
    assert torch.allclose(weights[last_f, zone_index("C")], torch.tensor(0.5))


def test_zone_table_round_trips_through_predicted_regions():
    arena = torch.tensor([[-10.0, -10.0, 10.0, 10.0]])
    table, present = zone_table([list(REGIONS)], arena)
    assert table.shape == (1, NUM_ZONE_ROWS, 5) and present[0, :4].all() and not present[0, 4]
    raw = torch.cat([table[..., :4], torch.where(table[..., 4:] > 0, 10.0, -10.0)], dim=-1)
    back = predicted_regions(raw, [("A", "B")], arena)[0]
    assert back[0].name == "A" and back[0].radius == pytest.approx(1.0, abs=1e-6)
    assert back[1].bounds == pytest.approx(REGIONS[1].bounds, abs=1e-6)
    assert float(zone_error_m(raw, [list(REGIONS)], arena)) == pytest.approx(0.0, abs=1e-6)


def test_image_models_predict_the_zones_and_train_the_head():
    config = small_config(bind_zones=True)
    model = build_model("smsp", config, seed=0)
    batch = collate_episodes(make_items(2, seed=1))
    out = model(batch, teacher_forcing=1.0)
    assert out.zones is not None and out.zones.shape == (2, NUM_ZONE_ROWS, 5)
    loss = composite_loss(
        out.trajectory, batch, out.routing, LossConfig(), config.num_buckets, zones=out.zones
    )
    assert float(loss.terms["zone"].detach()) > 0
    loss.total.backward()
    assert model.zone_head.readout.queries.grad is not None
    assert model.image_encoder.latents.grad.abs().sum() > 0


def test_candidates_train_winner_takes_all_and_inference_chooses_exactly():
    config = small_config(decoding="parallel", head="waypoints", candidates=3, encoder="geometry")
    model = build_model("baseline", config, seed=0)
    batch = collate_episodes(make_items(2, seed=1))
    out = model(batch)
    assert out.candidates is not None and out.candidates.shape == (2, 3, 80, 3)
    loss = composite_loss(
        out.trajectory,
        batch,
        out.routing,
        LossConfig(),
        config.num_buckets,
        candidates=out.candidates,
    )
    loss.total.backward()
    assert model.head.weight.grad is not None
    # Make candidate 2 of item 0 the expert path: the exact ranking must pick it.
    cands = out.candidates.detach().clone()
    cands[0, 2] = batch["trajectory"][0]
    pick = choose_candidates(cands, batch)
    assert int(pick[0]) == 2


def test_swept_barrier_sees_a_segment_through_an_obstacle_between_two_clear_poses():
    box = torch.tensor([[[-0.2, -1.0], [0.2, -1.0], [0.2, 1.0], [-0.2, 1.0]]])
    batch = {
        "start_pose": torch.tensor([[-1.2, 0.0, 0.0]]),
        "obstacles": box[None],
        "obstacle_mask": torch.tensor([[True]]),
        "vertex_mask": torch.ones(1, 1, 4, dtype=torch.bool),
        "arena": torch.tensor([[-10.0, -10.0, 10.0, 10.0]]),
        "limits": torch.tensor([[3.0, 1.0, 0.3]]),
    }
    pred = torch.tensor([[[1.2, 0.0, 0.0]]])  # both poses 0.7 m clear of the box
    assert swept_points(pred, batch["start_pose"], 4).shape == (1, 1, 4, 2)
    poses_only = obstacle_loss(pred, batch, LossConfig(obs_samples=1))
    swept = obstacle_loss(pred, batch, LossConfig(obs_samples=8))
    assert float(poses_only) < 1e-3 < float(swept)


def test_image_models_predict_occupancy_and_choose_candidates_on_it():
    from models.losses import occupancy_target
    from models.occupancy import path_occupancy

    config = small_config(decoding="parallel", head="waypoints", candidates=2, occupancy_grid=8)
    model = build_model("smsp", config, seed=0)
    batch = collate_episodes(make_items(2, seed=1))
    target = occupancy_target(batch, 8)
    assert target.shape == (2, 8, 8) and 0 < float(target.mean()) < 1  # racks and walls
    out = model(batch)
    assert out.occupancy is not None and out.occupancy.shape == (2, 8, 8)
    loss = composite_loss(
        out.trajectory,
        batch,
        out.routing,
        LossConfig(),
        config.num_buckets,
        candidates=out.candidates,
        occupancy=out.occupancy,
    )
    assert float(loss.terms["occ"].detach()) > 0
    loss.total.backward()
    assert model.occupancy_head.readout.queries.grad is not None
    # A grid that blocks everything but a path's cells: read along the paths, the blocked one
    # is the one through the blocked cells.
    logits = torch.full((1, 8, 8), -10.0)
    logits[0, 4:, :] = 10.0  # the northern half blocked
    arena = torch.tensor([[-10.0, -10.0, 10.0, 10.0]])
    south = torch.tensor([[-5.0, -5.0, 0.0]]).expand(80, 3)
    north = torch.tensor([[-5.0, 5.0, 0.0]]).expand(80, 3)
    paths = torch.stack([north, south])[None]
    read = path_occupancy(logits, paths, torch.tensor([[-5.0, -5.0, 0.0]]), arena)
    assert read[0, 0] > 0.5 > read[0, 1]


def test_best_candidate_terms_act_on_the_candidate_nearest_to_a_plan():
    batch = collate_episodes(make_items(2, seed=1))
    expert = batch["trajectory"]
    noise = torch.randn(2, 2, 80, 3, generator=torch.Generator().manual_seed(0)) * 3
    candidates = torch.cat([noise + expert[:, None], expert[:, None]], dim=1)  # expert last
    args = (expert, batch, [], None, 7)
    alone = composite_loss(expert, batch, [], LossConfig(), 7)
    best = composite_loss(*args[:3], LossConfig(candidate_terms="best"), 7, candidates=candidates)
    every = composite_loss(*args[:3], LossConfig(), 7, candidates=candidates)
    for term in ("obs", "stl", "feas"):
        assert torch.allclose(best.terms[term], alone.terms[term], atol=1e-6)
    assert float(every.terms["obs"]) > float(best.terms["obs"])
