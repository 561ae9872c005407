"""Tests of smooth STL robustness and differentiable predicate signals in torch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from models.stl_torch import (
    CompiledFormula,
    approximation_bound,
    compile_formula,
    predicate_signals_torch,
    robustness,
    smooth_max,
    smooth_min,
)
from schemas import stl
from schemas.geometry import Region
from schemas.stl import PAPER_EXAMPLES, Always, And, Atom, Eventually, Formula, Or, parse

REGIONS = ("A", "B", "C", "D")
H = 12


def _nary(children: st.SearchStrategy[Formula]) -> st.SearchStrategy[Formula]:
    return st.tuples(st.sampled_from([And, Or]), st.lists(children, min_size=2, max_size=3)).map(
        lambda t: t[0](tuple(t[1]))
    )


_chis = st.recursive(st.sampled_from(REGIONS).map(Atom), _nary, max_leaves=4)
_temporals = st.builds(
    lambda op, ab, c: op(ab[0], ab[1], c),
    st.sampled_from([Eventually, Always]),
    st.tuples(st.integers(0, H), st.integers(0, H)).map(sorted),
    _chis,
)
formulas = st.recursive(st.one_of(_temporals, _temporals, _chis), _nary, max_leaves=6)


def _signals(seed: int, batch: int, length: int, scale: float = 1.0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {r: scale * rng.normal(size=(batch, length)) for r in REGIONS}


def _torch(sig: dict[str, np.ndarray], dtype: torch.dtype = torch.float64, grad: bool = False):
    return {r: torch.tensor(s, dtype=dtype, requires_grad=grad) for r, s in sig.items()}


WAREHOUSE = [
    Region.circle("A", (-4.0, 3.0), 1.2),
    Region.rect("B", (3.0, 3.0), (2.0, 2.0)),
    Region.circle("C", (0.0, -4.0), 1.0),
    Region.polygon("D", [(4.0, -6.0), (7.0, -6.0), (7.0, -3.0), (5.5, -2.0), (4.0, -3.0)]),
]


# ------------------------------------------------------------------------------------------
# smooth max / min


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-50, 50), min_size=1, max_size=30),
    st.sampled_from([1.0, 10.0, 300.0, 1e4]),
)
def test_smooth_max_min_bounds(values: list[float], k: float) -> None:
    x = torch.tensor(values, dtype=torch.float64)
    n = len(values)
    hi, lo = smooth_max(x, k), smooth_min(x, k)
    slack = 1e-9 * (1 + x.abs().max().item())
    assert x.max() - slack <= hi <= x.max() + math.log(n) / k + slack
    assert x.min() - math.log(n) / k - slack <= lo <= x.min() + slack


def test_smooth_max_dims_and_stability() -> None:
    x = torch.tensor([[1000.0, -1000.0, 999.0], [0.0, 0.0, 0.0]], dtype=torch.float32)
    out = smooth_max(x, 1e4, dim=1)
    assert out.shape == (2,)
    assert torch.isfinite(out).all()
    assert out[0].item() == pytest.approx(1000.0, abs=1e-3)
    assert out[1].item() == pytest.approx(math.log(3) / 1e4, abs=1e-6)
    assert smooth_min(x, 300.0, dim=0, keepdim=True).shape == (1, 3)


# ------------------------------------------------------------------------------------------
# smooth robustness


@settings(max_examples=150, deadline=None)
@given(formulas, st.integers(0, 2**32 - 1), st.integers(0, 2))
def test_smooth_converges_to_exact_within_bound(f: Formula, seed: int, t: int) -> None:
    sig = _signals(seed, 5, H + 3)
    exact = torch.tensor(stl.robustness(f, sig, t=t))
    errors = []
    for k in (1.0, 10.0, 300.0, 1e4):
        smooth = robustness(f, _torch(sig), k=k, t=t)
        errors.append((smooth - exact).abs().max().item())
        assert errors[-1] <= approximation_bound(f, k) + 1e-9
    assert errors[-1] < 1e-3
    assert errors[-1] <= errors[0] + 1e-9


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k", [1.0, 300.0, 1e4])
def test_finite_values_and_gradients(dtype: torch.dtype, k: float) -> None:
    sig = _torch(_signals(11, 32, 81, scale=30.0), dtype=dtype, grad=True)
    for f in PAPER_EXAMPLES:
        rho = robustness(f, sig, k=k)
        assert rho.shape == (32,) and rho.dtype == dtype
        assert torch.isfinite(rho).all()
        grads = torch.autograd.grad(rho.sum(), [sig[r] for r in f.regions])
        for g in grads:
            assert torch.isfinite(g).all()
        # the gradient is a sub-probability distribution over the signal samples per trace
        total = sum(g.sum(dim=1) for g in grads)
        assert torch.allclose(total, torch.ones_like(total), atol=1e-3)


def test_gradcheck_smooth_robustness() -> None:
    sig = _torch(_signals(5, 3, 30), grad=True)
    f = PAPER_EXAMPLES[2]
    keys = list(f.regions)

    def fn(*xs: torch.Tensor) -> torch.Tensor:
        return robustness(f, dict(zip(keys, xs, strict=True)), k=10.0)

    assert torch.autograd.gradcheck(fn, [sig[r] for r in keys])


def test_stacked_unbatched_and_dict_inputs_agree() -> None:
    sig = _signals(2, 6, 81)
    f = PAPER_EXAMPLES[3]
    by_dict = robustness(f, _torch(sig))
    stacked = torch.tensor(np.stack([sig[r] for r in ("D", "C", "B", "A")], axis=1))
    by_stack = robustness(f, stacked, region_order=("D", "C", "B", "A"))
    torch.testing.assert_close(by_dict, by_stack)
    one = robustness(f, {r: torch.tensor(s[4]) for r, s in sig.items()})
    assert one.shape == ()
    torch.testing.assert_close(one, by_dict[4])
    module = compile_formula(f, 300.0, ["D", "C", "B", "A"])
    assert isinstance(module, CompiledFormula)
    assert compile_formula(f, 300.0, ("D", "C", "B", "A")) is module
    torch.testing.assert_close(module(stacked), by_stack)
    # k can be overridden per call, e.g. for annealing
    torch.testing.assert_close(module(stacked, k=10.0), robustness(f, _torch(sig), k=10.0))


def test_robustness_input_errors() -> None:
    f = PAPER_EXAMPLES[3]
    sig = _torch(_signals(0, 2, 81))
    with pytest.raises(ValueError, match="length >= 78"):
        robustness(f, {r: s[:, :77] for r, s in sig.items()})
    with pytest.raises(ValueError, match="no signal for region 'A'"):
        robustness(f, {"B": sig["B"], "C": sig["C"]})
    with pytest.raises(ValueError, match="region_order"):
        robustness(f, torch.zeros(2, 4, 81))
    with pytest.raises(ValueError, match="R=3"):
        robustness(f, torch.zeros(2, 4, 81), region_order=("A", "B", "C"))
    with pytest.raises(ValueError, match="no signal for regions"):
        robustness(f, torch.zeros(2, 3, 81), region_order=("A", "B", "D"))
    with pytest.raises(ValueError, match="positive and finite"):
        robustness(f, sig, k=0.0)
    with pytest.raises(ValueError, match="positive and finite"):
        robustness(f, sig, k=math.inf)
    with pytest.raises(ValueError, match="floating-point"):
        robustness(f, {r: torch.zeros(2, 81, dtype=torch.long) for r in REGIONS})
    with pytest.raises(ValueError, match="t must be"):
        robustness(f, sig, t=-2)


def test_approximation_bound_values() -> None:
    f = parse("F[0,9](agent in A) and G[0,0](agent in B)")
    assert approximation_bound(f, 10.0) == pytest.approx(math.log(2) / 10 + math.log(10) / 10)
    assert approximation_bound(Atom("A"), 10.0) == 0.0


# ------------------------------------------------------------------------------------------
# Predicate signals in torch


def test_predicate_signals_torch_match_numpy() -> None:
    rng = np.random.default_rng(9)
    xy = rng.uniform(-8, 8, size=(4, 81, 3))
    exact = stl.predicate_signals(xy, WAREHOUSE)
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        got = predicate_signals_torch(torch.tensor(xy, dtype=dtype), WAREHOUSE)
        assert list(got) == list(exact)
        for name, s in exact.items():
            assert got[name].dtype == dtype and got[name].shape == (4, 81)
            np.testing.assert_allclose(got[name].double().numpy(), s, atol=tol, rtol=tol)
    single = predicate_signals_torch(torch.tensor(xy[1]), {r.name: r for r in WAREHOUSE})
    np.testing.assert_allclose(single["D"].numpy(), exact["D"][1], atol=1e-12)


def test_predicate_signals_torch_per_sample_regions() -> None:
    rng = np.random.default_rng(4)
    layouts = []
    for i in range(5):
        dx = float(rng.uniform(-2, 2))
        a = (
            Region.circle("A", (dx, 0.0), 1.0)
            if i % 2
            else Region.polygon("A", [(dx, 0), (dx + 2, 0), (dx + 1, 2)])
        )
        b = Region.rect("B", (dx, 4.0), (1.0 + i, 2.0))
        layouts.append([a, b])
    xy = rng.uniform(-5, 5, size=(5, 20, 2))
    got = predicate_signals_torch(torch.tensor(xy), layouts)
    for i, regs in enumerate(layouts):
        ref = stl.predicate_signals(xy[i], regs)
        for name in ("A", "B"):
            np.testing.assert_allclose(got[name][i].numpy(), ref[name], atol=1e-12)
    with pytest.raises(ValueError, match="one region set per batch row"):
        predicate_signals_torch(torch.tensor(xy), layouts[:3])
    with pytest.raises(ValueError, match="sample 1 has regions"):
        predicate_signals_torch(torch.tensor(xy), [layouts[0], layouts[1][:1], *layouts[2:]])


@pytest.mark.parametrize("region", WAREHOUSE, ids=lambda r: r.name)
def test_gradcheck_predicate_signals(region: Region) -> None:
    rng = np.random.default_rng(1)
    cx, cy = region.center
    xy = torch.tensor(
        np.array([cx, cy]) + rng.uniform(-3, 3, size=(2, 15, 2)),
        dtype=torch.float64,
        requires_grad=True,
    )

    def fn(p: torch.Tensor) -> torch.Tensor:
        return predicate_signals_torch(p, [region])[region.name]

    assert torch.autograd.gradcheck(fn, (xy,))
    # the gradient is a unit vector away from kinks: μ is a distance function
    (g,) = torch.autograd.grad(fn(xy).sum(), xy)
    np.testing.assert_allclose(g.norm(dim=-1).numpy(), 1.0, atol=1e-9)


def test_predicate_gradients_finite_at_singular_points() -> None:
    xy = torch.tensor(
        [[[-4.0, 3.0], [3.0, 3.0], [0.0, -4.0], [4.0, -6.0], [5.5, -4.0]]],
        dtype=torch.float32,
        requires_grad=True,
    )
    sig = predicate_signals_torch(xy, WAREHOUSE)
    total = sum(s.sum() for s in sig.values())
    (g,) = torch.autograd.grad(total, xy)
    assert torch.isfinite(g).all()


def test_predicate_signals_torch_errors() -> None:
    with pytest.raises(ValueError, match="floating-point"):
        predicate_signals_torch(torch.zeros(3, 2, dtype=torch.long), WAREHOUSE)
    with pytest.raises(ValueError, match="xy must be"):
        predicate_signals_torch(torch.zeros(3, 4), WAREHOUSE)


def test_gradient_ascent_reaches_satisfaction() -> None:
    """The surrogate is useful: optimising positions on it yields exact satisfaction."""
    f = parse("F[5,10](agent in A) and G[15,20](agent in B)")
    start = torch.zeros(1, 21, 2, dtype=torch.float64)
    start[..., 0] = 8.0
    xy = start.clone().requires_grad_(True)
    opt = torch.optim.Adam([xy], lr=0.1)
    regions = WAREHOUSE[:2]
    assert not stl.satisfies(f, stl.predicate_signals(xy.detach().numpy(), regions))[0]
    for _ in range(300):
        opt.zero_grad()
        loss = -robustness(f, predicate_signals_torch(xy, regions), k=30.0).sum()
        loss.backward()
        opt.step()
    rho = stl.robustness(f, stl.predicate_signals(xy.detach().numpy(), regions))
    assert rho[0] > 0.1
