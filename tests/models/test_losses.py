"""The composite loss: each term against a reference, and real gradients in every term."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_model import make_batch, small_config

from models.config import LossConfig, TrainConfig
from models.losses import (
    clearance_torch,
    composite_loss,
    feasibility_loss,
    obstacle_loss,
    polygon_signed_distance_torch,
    schedule,
    smooth_robustness,
)
from models.smsp import build_model
from models.stl_torch import approximation_bound
from models.train import make_optimizer
from schemas.geometry import polygon_signed_distance
from schemas.stl import parse, predicate_signals, robustness

torch.set_num_threads(1)


def test_polygon_signed_distance_matches_numpy_reference_with_padding():
    rng = np.random.default_rng(0)
    tri = np.array([[0.0, 0.0], [3.0, 0.0], [1.0, 2.0]])
    hexa = np.array([[2 * math.cos(a) + 5, 2 * math.sin(a)] for a in np.arange(6) * math.pi / 3])
    polys = torch.zeros(1, 3, 7, 2, dtype=torch.float64)
    polys[0, 0, :3] = torch.from_numpy(tri)
    polys[0, 1, :6] = torch.from_numpy(hexa)
    vmask = torch.zeros(1, 3, 7, dtype=torch.bool)
    vmask[0, 0, :3] = True
    vmask[0, 1, :6] = True
    omask = torch.tensor([[True, True, False]])
    pts = rng.uniform(-3, 8, (1, 200, 2))
    sd = polygon_signed_distance_torch(torch.from_numpy(pts), polys, omask, vmask)
    assert np.allclose(sd[0, :, 0].numpy(), -polygon_signed_distance(pts[0], tri), atol=1e-9)
    assert np.allclose(sd[0, :, 1].numpy(), -polygon_signed_distance(pts[0], hexa), atol=1e-9)
    assert (sd[0, :, 2] >= 1e3).all()  # padded obstacle never the nearest


def test_clearance_counts_robot_radius_and_walls():
    batch = make_batch(1)
    box_center = batch["obstacles"][0, 1, :4].mean(0)  # box around (-4, 0), 1 × 4
    pts = torch.stack([box_center, torch.tensor([0.0, -9.9]), torch.tensor([0.0, -2.0])])[None]
    c = clearance_torch(pts, batch)[0]
    assert c[0] == pytest.approx(-0.5 - 0.3, abs=1e-5)  # inside: −(half width) − radius
    assert c[1] == pytest.approx(0.1 - 0.3, abs=1e-5)  # near the south wall
    assert c[2] > 0


def test_obstacle_term_has_gradient_towards_free_space():
    batch = make_batch(2)
    pred = batch["trajectory"].clone()
    pred[:, :10, :2] = batch["obstacles"][:, 1, :4].mean(1)[:, None] + 0.2  # inside the box
    pred.requires_grad_(True)
    loss = obstacle_loss(pred, batch, LossConfig())
    loss.backward()
    g = pred.grad[:, :10, 0]
    assert loss > 0 and (g.abs() > 0).all()
    # Descending the gradient increases clearance.
    after = clearance_torch((pred - 0.1 * pred.grad / pred.grad.norm())[..., :2].detach(), batch)
    before = clearance_torch(pred[..., :2].detach(), batch)
    assert (after[:, :10] > before[:, :10]).all()


def test_feasibility_hinges():
    start = torch.zeros(1, 3)
    limits = torch.tensor([[1.5, 0.6, 0.3]])
    ok = torch.tensor([[[1.0, 0.0, 0.5], [2.0, 0.0, 0.9]]])
    assert feasibility_loss(ok, start, limits, 1.0) == 0
    bad = torch.tensor([[[2.0, 0.0, 0.0], [2.0, 0.0, math.pi - 0.05]]], requires_grad=True)
    loss = feasibility_loss(bad, start, limits, 1.0)
    expected = ((2.0 - 1.5) + (math.pi - 0.05 - 0.6)) / 2
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    loss.backward()
    assert bad.grad.abs().sum() > 0
    # Heading change across ±π is wrapped: 3.1 → −3.1 is a 0.08 rad turn.
    wrap = torch.tensor([[[0.5, 0.0, 3.1], [1.0, 0.0, -3.1]]])
    assert feasibility_loss(wrap, torch.tensor([[0.0, 0.0, 3.1]]), limits, 1.0) == 0


def test_smooth_robustness_groups_formulas_and_tracks_exact_value():
    batch = make_batch(4, seed=1)
    pred = batch["trajectory"].clone().double().requires_grad_(True)
    rho = smooth_robustness(pred, batch, k=300.0)
    full = np.concatenate(
        [batch["start_pose"][:, None, :2].numpy(), batch["trajectory"][..., :2].numpy()], axis=1
    )
    for i, text in enumerate(batch["formula"]):
        f = parse(text)
        exact = robustness(f, predicate_signals(full[i], batch["regions"][i]))
        assert abs(rho[i].item() - exact) <= approximation_bound(f, 300.0) + 1e-6
    (-rho.sum()).backward()
    assert pred.grad.abs().sum() > 0


def _robustness_group_by_group(pred, batch, k):
    """The smooth robustness as it was computed before the batch's signals were shared:
    the signals of each formula's rows computed apart."""
    from models.losses import parsed_formula
    from models.stl_torch import predicate_signals_torch
    from models.stl_torch import robustness as smooth

    full = torch.cat([batch["start_pose"][:, None, :2], pred[..., :2]], dim=1)
    groups: dict[str, list[int]] = {}
    for i, text in enumerate(batch["formula"]):
        groups.setdefault(text, []).append(i)
    rho = pred.new_zeros(pred.shape[0])
    for text, rows in groups.items():
        index = torch.tensor(rows)
        signals = predicate_signals_torch(full[index], [batch["regions"][i] for i in rows])
        formula = parsed_formula(text, int(batch["horizon"]))
        rho = rho.index_put((index,), smooth(formula, signals, k=k))
    return rho


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shared_signals_give_the_same_robustness_and_gradients(dtype):
    from schemas.geometry import Region

    batch = make_batch(8, seed=4)
    # Region A in three shapes across the items, so signals are computed shape by shape.
    regions = [list(r) for r in batch["regions"]]
    for i in (1, 5):
        regions[i][0] = Region.rect("A", (-6.0, 6.0), (2.0, 1.5))
    regions[3][0] = Region.polygon("A", [(-7.0, 5.0), (-5.0, 5.0), (-5.5, 7.0), (-6.5, 7.5)])
    batch["regions"] = regions
    noise = torch.randn(batch["trajectory"].shape, generator=torch.Generator().manual_seed(0))
    results = []
    for fn in (smooth_robustness, _robustness_group_by_group):
        pred = (batch["trajectory"].to(dtype) + 0.5 * noise.to(dtype)).requires_grad_(True)
        rho = fn(pred, batch, 300.0)
        (rho * torch.arange(1.0, 9.0, dtype=dtype)).sum().backward()
        results.append((rho.detach(), pred.grad))
    assert len(set(batch["formula"])) > 1
    assert torch.equal(results[0][0], results[1][0])
    assert torch.equal(results[0][1], results[1][1])
    # Items naming different regions take the group-by-group path, with the same values.
    batch["regions"] = [r[:3] if i == 2 else r for i, r in enumerate(regions)]
    batch["formula"] = [
        ("F[1,5](agent in A)" if i == 2 else f) for i, f in enumerate(batch["formula"])
    ]
    pred = batch["trajectory"].to(dtype)
    assert torch.equal(
        smooth_robustness(pred, batch, 300.0), _robustness_group_by_group(pred, batch, 300.0)
    )


def test_reconstruction_wraps_yaw():
    batch = make_batch(1)
    pred = batch["trajectory"].clone()
    batch["trajectory"][..., 2] = math.pi - 0.01
    pred[..., 2] = -math.pi + 0.01
    out = composite_loss(pred, batch, [], LossConfig(), 7)
    assert out.terms["rec"].item() == pytest.approx(0.02**2, rel=1e-3)


@pytest.mark.parametrize("term", ["stl", "obs", "rec", "end", "feas", "moe"])
def test_every_term_alone_reaches_the_parameters(term):
    cfg = small_config(head="free")  # unbounded deltas so that the feasibility hinge is active
    model = build_model("smsp", cfg, seed=0)
    batch = make_batch(2, seed=3)
    with torch.no_grad():
        model.head.weight.mul_(300.0)  # large, partly infeasible, colliding steps
    out = model(batch, teacher_forcing=1.0)
    weights = {f"w_{t}": 0.0 for t in ("rec", "end", "obs", "feas", "stl", "moe")}
    weights[f"w_{term}"] = 1.0
    loss = composite_loss(out.trajectory, batch, out.routing, LossConfig(**weights), 7)
    assert loss.terms[term] > 0
    loss.total.backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    if term == "moe":
        assert grads["decoder.blocks.1.ffn.router_query.weight"].abs().sum() > 0
        assert grads["decoder.blocks.1.ffn.expert_keys"].abs().sum() > 0
    else:
        for name in (
            "head.weight",
            "image_encoder.latents",
            "structural_encoder.tok.weight",
            "text_encoder.embed.weight",
            "decoder.blocks.1.ffn.w1",
            "decoder.blocks.1.ffn.alpha_logit",
        ):
            assert grads[name] is not None and grads[name].abs().sum() > 0, name


def test_full_loss_gives_every_parameter_group_a_gradient():
    cfg = small_config()
    model = build_model("smsp", cfg, seed=0)
    from models.config import RunConfig

    opt = make_optimizer(model, RunConfig(model=cfg))
    assert [g["name"] for g in opt.param_groups] == ["decay", "no_decay", "router"]
    router = opt.param_groups[2]
    assert router["lr"] == pytest.approx(2 * opt.param_groups[0]["lr"])
    batch = make_batch(2, seed=4)
    out = model(batch, teacher_forcing=0.5, generator=torch.Generator().manual_seed(0))
    composite_loss(out.trajectory, batch, out.routing, LossConfig(), 7).total.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    # The structural encoder is trained: its CLS and token embeddings receive gradient too.
    assert missing == [], missing
    for group in opt.param_groups:
        assert all(p.grad is not None for p in group["params"]), group["name"]


def test_schedules_are_fractions_of_the_run():
    cfg = TrainConfig(tf_free_from=0.5, loss_warmup=0.2, loss_warmup_min=0.2)
    assert schedule(0, cfg) == (1.0, pytest.approx(0.2))
    tf, warm = schedule(0.1, cfg)
    assert tf == pytest.approx(0.8) and warm == pytest.approx(0.6)
    assert schedule(0.5, cfg) == (0.0, 1.0)
    assert schedule(1.0, cfg) == (0.0, 1.0)
    assert schedule(0.3, TrainConfig(tf_free_from=0.0, loss_warmup=0.0)) == (0.0, 1.0)
    with pytest.raises(ValueError, match="fraction of the run"):
        TrainConfig(tf_free_from=12)
