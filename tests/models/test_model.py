"""S-MSP and baseline: buckets, causality, KV caching, feasibility by construction."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from loaders.collate import collate_episodes
from models.config import ModelConfig, get_config
from models.moe import FREE_BUCKET, HKVMoE, compute_buckets, moe_regularizers
from models.smsp import build_model, parameter_count
from schemas.geometry import Region, oriented_box
from schemas.stl import PAPER_EXAMPLES, parse, structural_tokens

torch.set_num_threads(1)

FORMULAS = (
    "F[11,15](agent in C)",
    "G[19,22](agent in B)",
    "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)",
    "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)"
    " and F[32,77](agent in A)",
)
REGIONS = (
    Region.circle("A", (-6.0, 6.0), 1.0),
    Region.rect("B", (6.0, 6.0), (2.0, 2.0)),
    Region.circle("C", (6.0, -6.0), 1.0, (0.0, 1.0, 0.0, 1.0)),
    Region.rect("D", (-6.0, -6.0), (2.0, 3.0), (0.0, 1.0, 0.0, 1.0)),
)


def small_config(**overrides) -> ModelConfig:
    """A very small model for unit tests (fast on one CPU thread)."""
    base = dict(
        horizon=80,
        image_size=(32, 48),
        d_model=32,
        num_heads=2,
        cnn_widths=(8, 8, 16, 16),
        num_latents=8,
        latent_layers=1,
        max_text_len=128,
        decoder_layers=2,
        ffn_dim=32,
        moe_layers=1,
        router_dim=8,
        decoding="autoregressive",  # the paper's decoder; parallel decoding is tested apart
        head="bounded",
    )
    base.update(overrides)
    return ModelConfig(**base)


def _trajectory(start: np.ndarray, plan: list[tuple[str, int]], horizon: int) -> np.ndarray:
    """An expert-like path: steps of ≤ 1 m to each region of ``plan`` in turn, leaving a
    region only after its time, dwelling at the last."""
    centers = {r.name: np.asarray(r.center) for r in REGIONS}
    poses, p, yaw, k = [], start[:2].astype(np.float64), float(start[2]), 0
    for t in range(1, horizon + 1):
        if k + 1 < len(plan) and t > plan[k][1]:
            k += 1
        d = centers[plan[k][0]] - p
        n = float(np.hypot(*d))
        if n > 1e-6:
            yaw = math.atan2(d[1], d[0])
            p = p + d / n * min(1.0, n)
        poses.append((p[0], p[1], yaw))
    return np.asarray(poses, dtype=np.float32)


#: Region visits that satisfy each of :data:`FORMULAS` (region, leave after t).
PLANS = ([("C", 80)], [("B", 80)], [("B", 80)], [("B", 29), ("A", 80)])


def make_items(n: int, seed: int = 0, views: int = 2, size=(32, 48), formulas=FORMULAS):
    """``n`` hand-made episode items in the dataset's item format."""
    rng = np.random.default_rng(seed)
    items = []
    for i in range(n):
        text = str(parse(formulas[i % len(formulas)]))
        formula = parse(text)
        start = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-3, 3)], np.float32)
        plan = PLANS[i % len(PLANS)] if formulas is FORMULAS else [(formula.regions[0], 80)]
        boxes = [oriented_box((0.0, 4.0 + i % 2), (3.0, 1.0), 0.3), oriented_box((-4, 0), (1, 4))]
        poly = np.zeros((2, 5, 2), np.float32)
        vmask = np.zeros((2, 5), bool)
        for j, box in enumerate(boxes):
            poly[j, :4] = box
            vmask[j, :4] = True
        items.append(
            {
                "images": torch.from_numpy(rng.integers(0, 256, (views, 3, *size), dtype=np.uint8)),
                "start_pose": torch.from_numpy(start),
                "trajectory": torch.from_numpy(_trajectory(start, plan, 80)),
                "arena": torch.tensor([-10.0, -10.0, 10.0, 10.0]),
                "limits": torch.tensor([1.5, 0.6, 0.3]),
                "obstacles": torch.from_numpy(poly),
                "obstacle_mask": torch.tensor([True, True]),
                "vertex_mask": torch.from_numpy(vmask),
                "formula": text,
                "stl_tokens": structural_tokens(formula),
                "regions": list(REGIONS),
                "subset": "single-F",
                "episode_id": f"train_{i:06d}",
                "horizon": 80,
            }
        )
    return items


def make_batch(n: int, seed: int = 0, **kw):
    """A collated batch of :func:`make_items`."""
    return collate_episodes(make_items(n, seed, **kw))


# -- buckets ---------------------------------------------------------------------------------


def _expected(horizon: int, spans: list[tuple[int, int, int]]) -> torch.Tensor:
    out = torch.full((horizon,), FREE_BUCKET)
    for lo, hi, bucket in spans:
        out[lo - 1 : hi] = bucket
    return out


def test_buckets_of_fig3_formulas_match_hand_computation():
    k = 3  # F bands -> buckets 1, 2, 3; G bands -> 4, 5, 6
    toks = [structural_tokens(f) for f in PAPER_EXAMPLES]
    # F[11,15]: 5 steps, band = (t-11)*3//5 -> 11,12: 0; 13,14: 1; 15: 2
    first = [(11, 12, 1), (13, 14, 2), (15, 15, 3)]
    assert torch.equal(compute_buckets(toks[0], 80, k), _expected(80, first))
    # G[19,22]: 4 steps, band = (t-19)*3//4 -> 19,20: 0; 21: 1; 22: 2
    second = [(19, 20, 4), (21, 21, 5), (22, 22, 6)]
    assert torch.equal(compute_buckets(toks[1], 80, k), _expected(80, second))
    # F[18,28] (11) or G[19,22] (4), and F[14,28] (15): the shortest covering window wins.
    third = [
        (14, 17, 1),
        (18, 18, 1),
        (19, 20, 4),
        (21, 21, 5),
        (22, 22, 6),
        (23, 25, 2),
        (26, 28, 3),
    ]
    assert torch.equal(compute_buckets(toks[2], 80, k), _expected(80, third))
    # ... and F[32,77] (46 steps): (t-32)*3//46 -> 32..47: 0; 48..62: 1; 63..77: 2
    fourth = third + [(32, 47, 1), (48, 62, 2), (63, 77, 3)]
    assert torch.equal(compute_buckets(toks[3], 80, k), _expected(80, fourth))


def test_bucket_ties_go_to_first_operator_in_preorder():
    toks = structural_tokens(parse("G[10,19](agent in A) or F[10,19](agent in B)"))
    b = compute_buckets(toks, 30, 2)
    assert b[9:14].tolist() == [3] * 5 and b[14:19].tolist() == [4] * 5  # G bands 0, 1
    assert compute_buckets(toks, 30, 2)[:9].eq(FREE_BUCKET).all()
    with pytest.raises(ValueError, match="num_bands"):
        compute_buckets(toks, 30, 0)


# -- model -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def models():
    cfg = small_config()
    return {name: build_model(name, cfg, seed=1).eval() for name in ("smsp", "baseline")}


def test_build_model_is_seeded_and_leaves_global_rng_alone(models):
    state = torch.get_rng_state()
    again = build_model("smsp", small_config(), seed=1)
    assert torch.equal(torch.get_rng_state(), state)
    for (n1, p1), (_, p2) in zip(
        models["smsp"].state_dict().items(), again.state_dict().items(), strict=True
    ):
        assert torch.equal(p1, p2), n1
    assert parameter_count(models["smsp"]) > parameter_count(models["baseline"])
    with pytest.raises(ValueError, match="unknown model"):
        build_model("transformer", small_config())


@pytest.mark.parametrize("name", ["smsp", "baseline"])
def test_predictions_do_not_depend_on_future_ground_truth(models, name):
    model = models[name]
    batch = make_batch(2)
    with torch.no_grad():
        ref = model(batch, teacher_forcing=1.0).trajectory
        t = 30  # outputs 1..t may use ground truth up to t-1 only
        pert = dict(batch)
        pert["trajectory"] = batch["trajectory"].clone()
        pert["trajectory"][:, t - 1 :] += torch.randn_like(pert["trajectory"][:, t - 1 :]) * 3
        out = model(pert, teacher_forcing=1.0).trajectory
    assert torch.allclose(out[:, :t], ref[:, :t], atol=1e-6)
    assert not torch.allclose(out[:, t:], ref[:, t:], atol=1e-3)


@pytest.mark.parametrize("name", ["smsp", "baseline"])
def test_cached_decoding_equals_full_decoding(models, name):
    model = models[name]
    batch = make_batch(3, seed=2)
    with torch.no_grad():
        mem = model.encode(batch)
        # Teacher-forced: one parallel pass vs step-by-step through the cache.
        full = model(batch, teacher_forcing=1.0, memory=mem).trajectory
        use_gt = torch.ones(batch["trajectory"].shape[:2], dtype=torch.bool)
        stepped = model._autoregressive(batch, mem, batch["trajectory"], use_gt).trajectory
    assert torch.allclose(full, stepped, atol=1e-5)
    # Under autograd (scheduled-sampling training) the cache grows instead of being written.
    with torch.enable_grad():
        grown = model._autoregressive(batch, mem, batch["trajectory"], use_gt).trajectory
    assert grown.requires_grad and torch.allclose(full, grown.detach(), atol=1e-5)
    cached = model.generate(batch, use_cache=True).trajectory
    naive = model.generate(batch, use_cache=False).trajectory
    assert torch.allclose(cached, naive, atol=1e-4)


@pytest.mark.parametrize("name", ["smsp", "baseline"])
def test_cached_decoding_of_an_unpadded_batch_equals_full_decoding(models, name):
    batch = make_batch(2, seed=5, formulas=(FORMULAS[0],))  # same formula: no memory padding
    assert batch["stl_mask"].all()
    cached = models[name].generate(batch, use_cache=True)
    naive = models[name].generate(batch, use_cache=False)
    assert torch.allclose(cached.trajectory, naive.trajectory, atol=1e-4)
    for a, b in zip(cached.routing, naive.routing, strict=True):
        assert torch.equal(a.buckets, b.buckets) and torch.allclose(a.probs, b.probs, atol=1e-5)


def test_rollout_is_feasible_by_construction_and_yaw_wrapped(models):
    model = models["smsp"]
    batch = make_batch(2, seed=3)
    with torch.no_grad():
        # Large head weights push the tanh bounds to their limits.
        model.head.weight.mul_(1000.0)
        try:
            traj = model.generate(batch).trajectory
        finally:
            model.head.weight.div_(1000.0)
    full = torch.cat([batch["start_pose"][:, None], traj], dim=1)
    step = (full[:, 1:, :2] - full[:, :-1, :2]).norm(dim=-1)
    dpsi = torch.atan2(
        torch.sin(full[:, 1:, 2] - full[:, :-1, 2]), torch.cos(full[:, 1:, 2] - full[:, :-1, 2])
    ).abs()
    assert step.max() <= 1.5 + 1e-4 and step.max() > 1.0
    assert dpsi.max() <= 0.6 + 1e-4
    assert traj[..., 2].abs().max() <= math.pi + 1e-6


def test_scheduled_sampling_mixes_ground_truth_and_predictions(models):
    model = models["smsp"]
    batch = make_batch(2, seed=4)
    with torch.no_grad():
        tf = model(batch, teacher_forcing=1.0).trajectory
        free = model(batch, teacher_forcing=0.0, generator=torch.Generator().manual_seed(0))
        gen = model.generate(batch).trajectory
        g1 = torch.Generator().manual_seed(5)
        g2 = torch.Generator().manual_seed(5)
        half_a = model(batch, teacher_forcing=0.5, generator=g1).trajectory
        half_b = model(batch, teacher_forcing=0.5, generator=g2).trajectory
    assert torch.allclose(free.trajectory, gen, atol=1e-5)
    assert torch.equal(half_a, half_b)
    assert not torch.allclose(half_a, tf, atol=1e-4) and not torch.allclose(half_a, gen, atol=1e-4)
    with pytest.raises(ValueError, match="teacher_forcing"):
        model(batch, teacher_forcing=1.5)


def test_moe_routes_only_inside_the_bucket():
    torch.manual_seed(0)
    moe = HKVMoE(16, 24, num_buckets=7, experts_per_bucket=3, top_k=2, router_dim=8)
    h = torch.randn(50, 16)
    buckets = torch.randint(0, 7, (50,))
    weights, info = moe.route(h, buckets)
    cols = torch.arange(21)[None] // 3
    assert (weights[cols != buckets[:, None]] == 0).all()
    assert ((weights > 0).sum(-1) == 2).all()
    assert torch.allclose(info.probs.sum(-1), torch.ones(50))
    # Sparse reference: loop over the chosen experts of each token.
    out, _ = moe(h, buckets)
    ref = moe.shared(h)
    w1 = moe.w1.view(16, 21, 24)
    b1 = moe.b1.view(21, 24)
    for n in range(50):
        acc = torch.zeros(16)
        for e in torch.nonzero(weights[n]).flatten().tolist():
            hidden = torch.nn.functional.gelu(h[n] @ w1[:, e] + b1[e])
            acc += weights[n, e] * (hidden @ moe.w2[e] + moe.b2[e])
        ref[n] += moe.alpha * acc
    assert torch.allclose(out, ref, atol=1e-5)
    assert moe.alpha.item() == pytest.approx(1 / (1 + math.exp(4)), rel=1e-5)
    reg = moe_regularizers([info], 7)
    assert reg["balance"].item() >= -1e-6 and 0 <= reg["entropy"].item() <= 1


@pytest.mark.parametrize("top_k", [1, 2])
def test_moe_long_sequences_grouped_by_bucket_equal_short_chunks(top_k):
    from models.moe import GROUPED_MIN_TOKENS

    gen = torch.Generator().manual_seed(4)
    moe = HKVMoE(16, 24, 7, 2, top_k, 8, alpha_init=0.0)
    n = 3 * GROUPED_MIN_TOKENS
    buckets = torch.randint(0, 7, (3, n // 3), generator=gen)
    buckets[buckets == 4] = 5  # one bucket has no token
    h = torch.randn(3, n // 3, 16, generator=gen, requires_grad=True)
    long, info = moe(h, buckets)  # one pass over every token: grouped by bucket
    chunks = [moe(h[:, i : i + 16], buckets[:, i : i + 16]) for i in range(0, n // 3, 16)]
    short = torch.cat([c[0] for c in chunks], dim=1)  # short passes: every expert, masked
    assert torch.allclose(long, short, atol=1e-5)
    probs = torch.cat([c[1].probs.view(3, -1, 2) for c in chunks], 1).flatten(0, 1)
    assert torch.allclose(info.probs, probs, atol=1e-6)
    params = [h, *moe.parameters()]
    g_long = torch.autograd.grad((long * long).sum(), params)
    g_short = torch.autograd.grad((short * short).sum(), params)
    for a, b in zip(g_long, g_short, strict=True):
        assert torch.allclose(a, b, atol=1e-4)


@pytest.mark.parametrize(
    ("experts", "top_k", "alpha_mode"), [(2, 2, "scalar"), (3, 2, "scalar"), (3, 1, "channel")]
)
def test_moe_step_plan_equals_forward_with_mixed_buckets(experts, top_k, alpha_mode):
    gen = torch.Generator().manual_seed(3)
    moe = HKVMoE(16, 24, 7, experts, top_k, 8, alpha_mode=alpha_mode, alpha_init=0.5)
    with torch.no_grad():
        moe.b1.normal_(generator=gen)  # distinct biases so that a wrong expert cannot pass
        moe.alpha_logit.normal_(generator=gen)
    # Rows share a bucket at some steps and mix up to five buckets at others.
    buckets = torch.randint(0, 7, (5, 12), generator=gen)
    buckets[:, :3] = 2
    buckets[:2, 3:6] = 0
    h = torch.randn(5, 12, 16, generator=gen, requires_grad=True)
    for grad in (False, True):
        with torch.set_grad_enabled(grad):
            plan = moe.prepare(buckets)
            stepped = torch.stack([moe.step(h[:, t], plan, t) for t in range(12)], dim=1)
            ref, info = moe(h, buckets)
            assert torch.allclose(stepped, ref, atol=1e-5)
            routed = moe.routing(plan)
            assert torch.equal(routed.buckets, info.buckets)
            assert torch.allclose(routed.probs, info.probs, atol=1e-6)
            assert torch.equal(routed.selected.sort(-1).values, info.selected.sort(-1).values)
    # Gradients through the plan (scheduled-sampling training) equal those of forward.
    params = [h, *moe.parameters()]
    loss = (stepped * torch.linspace(-1, 1, 16)).sum() + routed.probs.pow(2).sum()
    g_step = torch.autograd.grad(loss, params, allow_unused=True)
    ref_loss = (ref * torch.linspace(-1, 1, 16)).sum() + info.probs.pow(2).sum()
    g_ref = torch.autograd.grad(ref_loss, params, allow_unused=True)
    for a, b in zip(g_step, g_ref, strict=True):
        assert (a is None) == (b is None)
        assert a is None or torch.allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="buckets"):
        moe.prepare(buckets[0])


def test_moe_regularizers_vanish_for_uniform_gates():
    from models.moe import RoutingInfo

    uniform = RoutingInfo(torch.full((10, 2), 0.5), torch.arange(10) % 3, torch.zeros(10, 2))
    peaky = RoutingInfo(torch.tensor([[1.0, 0.0]] * 10), torch.arange(10) % 3, torch.zeros(10, 2))
    u, p = moe_regularizers([uniform], 3), moe_regularizers([peaky], 3)
    assert u["balance"].abs() < 1e-6 and u["entropy"].abs() < 1e-6
    assert p["balance"] > 0.9 and p["entropy"] > 0.9


def test_bad_inputs_raise_clear_errors(models):
    batch = make_batch(1)
    bad = dict(batch, trajectory=batch["trajectory"][:, :10])
    with pytest.raises(ValueError, match="steps"):
        models["smsp"](bad)
    with pytest.raises(ValueError, match="images"):
        models["smsp"](dict(batch, images=batch["images"][0]))
    with pytest.raises(ValueError, match="top_k"):
        small_config(top_k=3)
    with pytest.raises(ValueError, match="unknown config"):
        get_config("huge")


def test_paper_config_matches_published_numbers():
    cfg = get_config("paper")
    m = cfg.model
    assert (m.d_model, m.decoder_layers, m.num_heads, m.ffn_dim, m.moe_layers) == (
        512,
        4,
        4,
        128,
        2,
    )
    assert (m.experts_per_bucket, m.top_k, m.router_temperature, m.num_latents) == (2, 2, 1.0, 512)
    assert 2 * m.num_bands == 6  # op-band buckets, plus the free bucket
    assert cfg.loss.gamma == 0.2 and cfg.loss.stl_k == 300
    t = cfg.train
    assert (t.lr, t.weight_decay, t.router_lr_mult, t.betas) == (1e-5, 1e-2, 2.0, (0.9, 0.95))


def test_hand_made_expert_paths_satisfy_their_formulas():
    from schemas.stl import predicate_signals, robustness

    batch = make_batch(4)
    full = torch.cat([batch["start_pose"][:, None], batch["trajectory"]], 1).numpy()
    for i, text in enumerate(batch["formula"]):
        assert robustness(parse(text), predicate_signals(full[i], REGIONS)) > 0.2


def test_geometry_encoder_reads_the_map_and_not_the_images():
    model = build_model("smsp", small_config(encoder="geometry"), seed=0).eval()
    batch = make_batch(2, seed=1)
    base = model.generate(batch).trajectory
    blank = dict(batch, images=torch.zeros_like(batch["images"]))
    assert torch.equal(model.generate(blank).trajectory, base)
    moved = dict(batch, obstacles=batch["obstacles"] + torch.tensor([2.0, -1.0]))
    assert not torch.allclose(model.generate(moved).trajectory, base)
    zones = [
        [r if r.name != "A" else Region.circle("A", (5.0, 5.0), 1.0) for r in rs]
        for rs in batch["regions"]
    ]
    assert not torch.allclose(model.generate(dict(batch, regions=zones)).trajectory, base)
    # Padded obstacles are masked out: adding an all-padding obstacle changes nothing.
    pad = dict(
        batch,
        obstacles=torch.cat([batch["obstacles"], torch.zeros(2, 1, 5, 2)], 1),
        obstacle_mask=torch.cat([batch["obstacle_mask"], torch.zeros(2, 1, dtype=torch.bool)], 1),
        vertex_mask=torch.cat([batch["vertex_mask"], torch.zeros(2, 1, 5, dtype=torch.bool)], 1),
    )
    assert torch.allclose(model.generate(pad).trajectory, base, atol=1e-5)


def test_two_pass_scheduled_sampling_feeds_the_free_running_rollout():
    model = build_model("smsp", small_config(), seed=0)
    batch = make_batch(2, seed=2)
    forced = model(batch, teacher_forcing=1.0).trajectory
    rollout = model.generate(batch).trajectory
    assert not torch.allclose(rollout, forced)  # errors compound in the rollout
    gen = torch.Generator().manual_seed(0)
    almost = model(batch, teacher_forcing=1 - 1e-9, generator=gen, sampling="two_pass")
    assert torch.allclose(almost.trajectory, forced)  # every coin picks the ground truth
    gen = torch.Generator().manual_seed(0)
    mixed = model(batch, teacher_forcing=0.5, generator=gen, sampling="two_pass").trajectory
    gen = torch.Generator().manual_seed(0)
    use_gt = torch.rand(batch["trajectory"].shape[:2], generator=gen) < 0.5
    with torch.no_grad():
        fed = torch.where(use_gt[..., None], batch["trajectory"], rollout)
        expected = model._teacher_forced(batch, model.encode(batch), fed).trajectory
    assert torch.allclose(mixed, expected, atol=1e-6) and not torch.allclose(mixed, forced)
    mixed.sum().backward()
    assert model.image_encoder.latents.grad is not None
    with pytest.raises(ValueError, match="sampling"):
        model(batch, teacher_forcing=0.5, sampling="three_pass")


@pytest.mark.parametrize("head", ["bounded", "waypoints"])
@pytest.mark.parametrize("name", ["smsp", "baseline"])
def test_parallel_decoding_trains_on_exactly_what_it_infers(name, head):
    cfg = small_config(decoding="parallel", head=head, step_conditioning=True)
    model = build_model(name, cfg, seed=2).eval()
    batch = make_batch(3, seed=6)
    with torch.no_grad():
        model.head.weight.mul_(1000.0)  # deltas at their bounds
        try:
            tf = model(batch, teacher_forcing=1.0).trajectory
            mixed = model(batch, teacher_forcing=0.3, generator=torch.Generator()).trajectory
            gen = model.generate(batch)
        finally:
            model.head.weight.div_(1000.0)
    # No feedback: the ground truth and ρ change nothing, and training sees the rollout.
    assert torch.equal(tf, gen.trajectory) and torch.equal(mixed, gen.trajectory)
    full = torch.cat([batch["start_pose"][:, None], gen.trajectory], dim=1)
    step = (full[:, 1:, :2] - full[:, :-1, :2]).norm(dim=-1)
    dpsi = torch.atan2(
        torch.sin(full[:, 1:, 2] - full[:, :-1, 2]), torch.cos(full[:, 1:, 2] - full[:, :-1, 2])
    ).abs()
    assert 1.0 < step.max() <= 1.5 + 1e-4 and dpsi.max() <= 0.6 + 1e-4
    assert gen.trajectory[..., 2].abs().max() <= math.pi + 1e-6
    assert len(gen.routing) == sum(block.is_moe for block in model.decoder.blocks)
    # Every step attends to the whole plan: an end-point loss moves the first step.
    model.train()
    out = model(batch).trajectory
    grad = torch.autograd.grad(out[:, -1, :2].sum(), model.head.weight)[0]
    assert grad.abs().sum() > 0
    with pytest.raises(ValueError, match="decoding"):
        small_config(decoding="beam")
    with pytest.raises(ValueError, match="waypoints"):
        small_config(head="waypoints")  # autoregressive
