"""Smooth STL robustness in torch: the differentiable training surrogate.

The exact monitor of :mod:`schemas.stl` decides success; here ``max`` and ``min`` are replaced by

    max̃_k(x) = logsumexp(k·x) / k,        miñ_k(x) = −max̃_k(−x),

which are smooth, stable for large ``k`` (``torch.logsumexp`` shifts by the max) and within
``log(n)/k`` of the exact value for ``n`` operands: ``max ≤ max̃_k ≤ max + log(n)/k``.
:func:`approximation_bound` composes these per-node bounds for a whole formula.

Signals are either a dict ``region -> [B, T+1]`` tensor (``[T+1]`` gives a 0-d result) or a
stacked ``[B, R, T+1]`` tensor together with ``region_order``, the region name of each of the
``R`` rows.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from schemas.geometry import Region, Shape
from schemas.stl import (
    And,
    Atom,
    Formula,
    Or,
    RegionsLike,
    Temporal,
    region_map,
)

#: Default smoothing temperature (the paper's k).
DEFAULT_K = 300.0

Signals = Mapping[str, Tensor] | Tensor


def _check_k(k: float) -> float:
    k = float(k)
    if not (k > 0.0 and math.isfinite(k)):
        raise ValueError(f"smoothing temperature k must be positive and finite, got {k}")
    return k


def smooth_max(x: Tensor, k: float = DEFAULT_K, dim: int = -1, keepdim: bool = False) -> Tensor:
    """``logsumexp(k·x) / k`` along ``dim``: an upper bound of the max, tight to ``log(n)/k``."""
    return torch.logsumexp(x * k, dim=dim, keepdim=keepdim) / k


def smooth_min(x: Tensor, k: float = DEFAULT_K, dim: int = -1, keepdim: bool = False) -> Tensor:
    """``−smooth_max(−x)``: a lower bound of the min, tight to ``log(n)/k``."""
    return -smooth_max(-x, k, dim, keepdim)


def approximation_bound(formula: Formula, k: float = DEFAULT_K) -> float:
    """An upper bound of ``|smooth − exact|`` robustness of ``formula`` at temperature ``k``.

    Each node adds ``log(n)/k`` for its ``n`` operands (window length for F/G) to the worst
    bound of its children, as the smooth max/min are monotone and 1-Lipschitz.
    """
    k = _check_k(k)

    def bound(f: Formula) -> float:
        if isinstance(f, Atom):
            return 0.0
        if isinstance(f, Temporal):
            return math.log(f.b - f.a + 1) / k + bound(f.child)
        kids = f.subformulas()
        return math.log(len(kids)) / k + max(bound(c) for c in kids)

    return bound(formula)


# --------------------------------------------------------------------------------------------
# Compiled formulas

# A plan node is (code, payload): ("atom", name) | ("and"/"or", children) | ("F"/"G", a, b, child)
_Plan = tuple


def _plan(f: Formula) -> _Plan:
    if isinstance(f, Atom):
        return ("atom", f.region)
    if isinstance(f, Temporal):
        return (f.op, f.a, f.b, _plan(f.child))
    if isinstance(f, (And, Or)):
        return (f.op, tuple(_plan(c) for c in f.children))
    raise TypeError(f"expected a Formula, got {f!r}")


def _run(plan: _Plan, get: _SignalView, start: int, length: int, k: float) -> Tensor:
    """Smooth robustness at times ``start .. start+length-1``: ``[..., length]``."""
    code = plan[0]
    if code == "atom":
        return get(plan[1], start, length)
    if code in ("and", "or"):
        stacked = torch.stack([_run(c, get, start, length, k) for c in plan[1]], dim=-1)
        return smooth_min(stacked, k) if code == "and" else smooth_max(stacked, k)
    _, a, b, child = plan
    n = b - a + 1
    inner = _run(child, get, start + a, length + n - 1, k)
    windows = inner.unsqueeze(-2) if length == 1 else inner.unfold(-1, n, 1)
    return smooth_max(windows, k) if code == "F" else smooth_min(windows, k)


class _SignalView:
    """Uniform time-slice access to dict or stacked signals, with shape checks."""

    def __init__(
        self,
        formula: Formula,
        signals: Signals,
        region_order: Sequence[str] | None,
        t: int,
    ) -> None:
        need = t + formula.horizon + 1
        if isinstance(signals, Tensor):
            if region_order is None:
                raise ValueError("stacked signals [B, R, T+1] need region_order (name of each row)")
            order = list(region_order)
            if signals.ndim not in (2, 3) or signals.shape[-2] != len(order):
                raise ValueError(
                    f"stacked signals must be [R, T+1] or [B, R, T+1] with R={len(order)} "
                    f"(region_order {order}), got shape {tuple(signals.shape)}"
                )
            missing = [r for r in formula.regions if r not in order]
            if missing:
                raise ValueError(f"no signal for regions {missing} (region_order {order})")
            self._rows = {r: signals[..., order.index(r), :] for r in formula.regions}
        else:
            self._rows = {}
            shape = None
            for r in formula.regions:
                if r not in signals:
                    raise ValueError(
                        f"no signal for region {r!r} (signals given: {sorted(signals)})"
                    )
                s = signals[r]
                if not isinstance(s, Tensor) or s.ndim not in (1, 2):
                    raise ValueError(f"signal {r!r} must be a [T+1] or [B, T+1] tensor")
                if shape is not None and s.shape != shape:
                    raise ValueError(f"signal {r!r} has shape {tuple(s.shape)}, others {shape}")
                shape = s.shape
                self._rows[r] = s
        length = next(iter(self._rows.values())).shape[-1]
        if length < need:
            raise ValueError(
                f"formula {formula} at t={t} needs signals of length >= {need}, got {length}"
            )
        for r, s in self._rows.items():
            if not s.is_floating_point():
                raise ValueError(f"signal {r!r} must be a floating-point tensor, got {s.dtype}")

    def __call__(self, region: str, start: int, length: int) -> Tensor:
        return self._rows[region][..., start : start + length]


class CompiledFormula(torch.nn.Module):
    """A formula compiled once into a plan; calling it gives smooth robustness ``[B]``.

    No parameters: it composes into loss modules. ``k`` may be overridden per call
    (e.g. for an annealing schedule).
    """

    def __init__(
        self,
        formula: Formula,
        k: float = DEFAULT_K,
        region_order: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(formula, Formula):
            raise TypeError(f"expected a Formula, got {formula!r}")
        self.formula = formula
        self.k = _check_k(k)
        self.region_order = None if region_order is None else tuple(region_order)
        self._plan = _plan(formula)

    def forward(self, signals: Signals, t: int = 0, k: float | None = None) -> Tensor:
        if isinstance(t, bool) or not isinstance(t, int) or t < 0:
            raise ValueError(f"t must be a non-negative integer, got {t!r}")
        kk = self.k if k is None else _check_k(k)
        view = _SignalView(self.formula, signals, self.region_order, t)
        return _run(self._plan, view, t, 1, kk)[..., 0]

    def extra_repr(self) -> str:
        return f"{self.formula}, k={self.k}"


@functools.lru_cache(maxsize=4096)
def _compiled(formula: Formula, k: float, region_order: tuple[str, ...] | None) -> CompiledFormula:
    return CompiledFormula(formula, k, region_order)


def compile_formula(
    formula: Formula, k: float = DEFAULT_K, region_order: Sequence[str] | None = None
) -> CompiledFormula:
    """Compile ``formula`` into a :class:`CompiledFormula`.

    Cached per (formula, k, region order): the same module comes back for the same arguments,
    so treat it as immutable.
    """
    order = None if region_order is None else tuple(region_order)
    return _compiled(formula, _check_k(k), order)


def robustness(
    formula: Formula,
    signals: Signals,
    k: float = DEFAULT_K,
    t: int = 0,
    region_order: Sequence[str] | None = None,
) -> Tensor:
    """Smooth robustness of ``formula`` at ``t``: ``[B]`` for ``[B, T+1]`` signals.

    Same semantics as :func:`schemas.stl.robustness` with max/min replaced by their smooth
    versions; finite values and gradients for ``k`` in [1, 1e4], float32 and float64.
    """
    return compile_formula(formula, k, region_order)(signals, t=t)


# --------------------------------------------------------------------------------------------
# Differentiable predicate signals


def _safe_norm(dx: Tensor, dy: Tensor) -> Tensor:
    """``hypot(dx, dy)`` with a zero (not NaN) gradient at the origin."""
    d2 = dx * dx + dy * dy
    pos = d2 > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, d2, torch.ones_like(d2))), 0.0 * d2)


def _circle_sd(xy: Tensor, center: Tensor, radius: Tensor) -> Tensor:
    # xy [B, N, 2]; center [B, 2]; radius [B]
    return radius[:, None] - _safe_norm(
        xy[..., 0] - center[:, None, 0], xy[..., 1] - center[:, None, 1]
    )


def _rect_sd(xy: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    # lo, hi [B, 2] corners of axis-aligned rectangles
    x, y = xy[..., 0], xy[..., 1]
    x0, y0, x1, y1 = lo[:, None, 0], lo[:, None, 1], hi[:, None, 0], hi[:, None, 1]
    inside = torch.minimum(torch.minimum(x - x0, x1 - x), torch.minimum(y - y0, y1 - y))
    dx = torch.clamp(torch.maximum(x0 - x, x - x1), min=0.0)
    dy = torch.clamp(torch.maximum(y0 - y, y - y1), min=0.0)
    return torch.where(inside >= 0, inside, -_safe_norm(dx, dy))


def _polygon_sd(xy: Tensor, verts: Tensor) -> Tensor:
    # verts [B, M, 2]; polygons with fewer vertices are padded by repeating their last vertex,
    # which adds zero-length edges that change neither the distance nor the even-odd test.
    a = verts[:, None, :, :]  # [B, 1, M, 2]
    b = torch.roll(verts, -1, dims=1)[:, None, :, :]
    p = xy[:, :, None, :]  # [B, N, 1, 2]
    ab = b - a
    ap = p - a
    denom = (ab * ab).sum(-1)
    s = (ap * ab).sum(-1) / torch.where(denom > 0, denom, torch.ones_like(denom))
    s = torch.clamp(s, 0.0, 1.0)
    diff = ap - s[..., None] * ab
    dist = _safe_norm(diff[..., 0], diff[..., 1]).amin(dim=-1)  # [B, N]
    with torch.no_grad():
        px, py = p[..., 0], p[..., 1]
        ax, ay, bx, by = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
        crosses = (ay > py) != (by > py)
        dy_ = torch.where(crosses, by - ay, torch.ones_like(by))
        x_at = ax + (py - ay) * (bx - ax) / dy_
        inside = ((crosses & (px < x_at)).sum(-1) % 2) == 1
    return torch.where(inside, dist, -dist)


def _batched_sd(xy: Tensor, regs: Sequence[Region]) -> Tensor:
    """Signed distance ``[B, N]`` of ``xy [B, N, 2]`` to ``regs[i]`` for each row ``i``.

    A single region is broadcast over all rows.
    """
    kw = {"dtype": xy.dtype, "device": xy.device}
    groups: dict[Shape, list[int]] = {}
    for i, r in enumerate(regs):
        groups.setdefault(r.shape, []).append(i)
    parts, order = [], []
    for shape, rows in groups.items():
        sub = xy if len(rows) == len(regs) else xy[torch.tensor(rows, device=xy.device)]
        rs = [regs[i] for i in rows]
        if shape is Shape.CIRCLE:
            center = torch.tensor([r.center for r in rs], **kw)
            radius = torch.tensor([r.radius for r in rs], **kw)
            parts.append(_circle_sd(sub, center, radius))
        elif shape is Shape.RECT:
            c = np.array([r.center for r in rs], dtype=np.float64)
            h = np.array([r.size for r in rs], dtype=np.float64) / 2.0
            parts.append(_rect_sd(sub, torch.tensor(c - h, **kw), torch.tensor(c + h, **kw)))
        else:
            m = max(len(r.vertices) for r in rs)
            padded = [list(r.vertices) + [r.vertices[-1]] * (m - len(r.vertices)) for r in rs]
            parts.append(_polygon_sd(sub, torch.tensor(padded, **kw)))
        order.extend(rows)
    out = parts[0] if len(parts) == 1 else torch.cat(parts, dim=0)
    if order != list(range(len(regs))):
        inverse = torch.empty(len(order), dtype=torch.long, device=xy.device)
        inverse[torch.tensor(order, device=xy.device)] = torch.arange(len(order), device=xy.device)
        out = out[inverse]
    return out


def predicate_signals_torch(
    xy: Tensor, regions: RegionsLike | Sequence[RegionsLike]
) -> dict[str, Tensor]:
    """Differentiable μ of ``agent in R`` for each region (same values as the numpy version).

    ``xy`` is ``[B, T+1, 2|3]`` (or ``[T+1, 2|3]``; a third column, yaw, is ignored).
    ``regions`` is one set of regions shared by the batch (a mapping name -> Region or an
    iterable of Regions) or a sequence of ``B`` such sets, one per sample (every sample must
    name the same regions). Returns ``region -> [B, T+1]`` (``[T+1]`` for unbatched ``xy``).
    """
    if not isinstance(xy, Tensor) or not xy.is_floating_point():
        raise ValueError("xy must be a floating-point tensor")
    if xy.ndim not in (2, 3) or xy.shape[-1] not in (2, 3):
        raise ValueError(f"xy must be [T+1, 2|3] or [B, T+1, 2|3], got {tuple(xy.shape)}")
    unbatched = xy.ndim == 2
    pts = (xy[None] if unbatched else xy)[..., :2]
    batch = pts.shape[0]

    items = regions if isinstance(regions, Mapping) else list(regions)
    if isinstance(items, Mapping) or all(isinstance(r, Region) for r in items):
        # One region set for the whole batch: each region broadcasts over the rows.
        columns = {name: [reg] for name, reg in region_map(items).items()}
    else:
        if unbatched or len(items) != batch:
            raise ValueError(
                f"per-sample regions need one region set per batch row ({batch}), got {len(items)}"
            )
        per_sample = [region_map(r) for r in items]
        names = sorted(per_sample[0])
        for i, rm in enumerate(per_sample):
            if sorted(rm) != names:
                raise ValueError(f"sample {i} has regions {sorted(rm)}, sample 0 has {names}")
        columns = {name: [rm[name] for rm in per_sample] for name in per_sample[0]}
    out = {}
    for name, regs in columns.items():
        sd = _batched_sd(pts, regs)
        out[name] = sd[0] if unbatched else sd
    return out
