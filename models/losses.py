"""The composite training objective of S-MSP, paper Eq. (11), with a gradient in every term.

``L = w_rec·L_rec + w_end·L_end + w_obs·L_obs + w_feas·L_feas + w_stl·[γ − ρ̃]_+ + w_moe·R_MoE``

- ``rec``: mean over ``t`` of ``‖ŷ_t − y_t‖²`` with the yaw error wrapped (the paper's sum
  divided by T, so weights do not depend on the horizon);
- ``end``: ``‖ŷ_T^xy − y_T^xy‖²``;
- ``obs``: mean over ``t`` of ``softplus(β·(m − sd_t))/β`` where ``sd_t`` is the least signed
  distance, over ``obs_samples`` points of the segment ``p_{t−1} → p_t``, to the nearest
  obstacle polygon or arena wall minus the robot radius (negative in collision): the swept
  footprint the strict check tests, sampled; ``m`` a small margin;
- ``feas``: mean over steps of ``[‖Δp‖ − d_max]_+ + λ_ψ·[|wrap Δψ| − δ_max]_+``, the first
  step measured from ``p0``;
- ``stl``: ``[γ − ρ̃_k(φ, p̂)]_+`` with the smooth robustness of :mod:`models.stl_torch` over
  the predicate signals of ``[p0; p̂_{1..T}]``, formulas grouped so each is compiled once;
- ``moe``: ``λ_bal·L_bal + λ_ent·L_ent`` (:func:`models.moe.moe_regularizers`).

With K candidate paths, ``rec`` and ``end`` train each item's closest candidate (winner takes
all) and the other terms every candidate; ``zone`` (image models that predict the zones) is
the zone head's error. All terms are averaged over the batch. :func:`schedule` gives the
teacher-forcing rate and the warm-up factor of the secondary weights (§V-C).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from models.angles import wrap_angle_torch
from models.config import LossConfig, TrainConfig
from models.moe import RoutingInfo, moe_regularizers
from models.stl_torch import predicate_signals_torch, robustness
from models.zones import zone_loss
from schemas.stl import Formula, parse, region_map

#: Clearance reported where a sample has no obstacle (metres); finite to keep gradients finite.
FAR = 1.0e3

LOSS_TERMS = ("rec", "end", "obs", "feas", "stl", "moe", "zone", "occ")


def _safe_norm(v: Tensor, dim: int = -1) -> Tensor:
    return torch.sqrt((v * v).sum(dim) + 1e-12)


def polygon_signed_distance_torch(
    points: Tensor, polygons: Tensor, obstacle_mask: Tensor, vertex_mask: Tensor
) -> Tensor:
    """Signed distance ``[B, N, O]`` of ``points [B, N, 2]`` to each padded polygon, positive
    outside (the clearance), negative inside.

    ``polygons [B, O, P, 2]`` hold each polygon's real vertices first (``vertex_mask``), the
    last real vertex closing onto the first; padded obstacles get :data:`FAR`.
    """
    b, o, p, _ = polygons.shape
    n_real = vertex_mask.sum(-1)  # [B, O]
    idx = torch.arange(p, device=polygons.device)
    nxt = torch.where(idx[None, None] + 1 < n_real[..., None], idx + 1, torch.zeros_like(idx))
    a = polygons  # [B, O, P, 2]
    c = torch.gather(polygons, 2, nxt[..., None].expand(-1, -1, -1, 2))
    pa = points[:, :, None, None, :] - a[:, None]  # [B, N, O, P, 2]
    ab = (c - a)[:, None]
    denom = (ab * ab).sum(-1)
    s = ((pa * ab).sum(-1) / torch.where(denom > 0, denom, torch.ones_like(denom))).clamp(0, 1)
    dist = _safe_norm(pa - s[..., None] * ab)  # [B, N, O, P]
    valid = vertex_mask[:, None]
    dist = torch.where(valid, dist, torch.full_like(dist, FAR)).amin(-1)  # [B, N, O]
    with torch.no_grad():
        px, py = points[..., 0][:, :, None, None], points[..., 1][:, :, None, None]
        ax, ay = a[..., 0][:, None], a[..., 1][:, None]
        cx, cy = c[..., 0][:, None], c[..., 1][:, None]
        crosses = ((ay > py) != (cy > py)) & valid
        dy = torch.where(crosses, cy - ay, torch.ones_like(cy))
        x_at = ax + (py - ay) * (cx - ax) / dy
        inside = ((crosses & (px < x_at)).sum(-1) % 2) == 1
    sd = torch.where(inside, -dist, dist)
    return torch.where(obstacle_mask[:, None], sd, torch.full_like(sd, FAR))


def clearance_torch(points: Tensor, batch: Mapping[str, Any]) -> Tensor:
    """Footprint clearance ``[B, N]``: distance to the nearest obstacle or wall minus the robot
    radius (negative when the disc overlaps an obstacle or leaves the arena)."""
    obs = polygon_signed_distance_torch(
        points, batch["obstacles"], batch["obstacle_mask"], batch["vertex_mask"]
    )
    nearest = obs.amin(-1) if obs.shape[-1] else torch.full_like(points[..., 0], FAR)
    arena = batch["arena"][:, None]
    x, y = points[..., 0], points[..., 1]
    walls = torch.minimum(
        torch.minimum(x - arena[..., 0], arena[..., 2] - x),
        torch.minimum(y - arena[..., 1], arena[..., 3] - y),
    )
    return torch.minimum(nearest, walls) - batch["limits"][:, None, 2]


def swept_points(pred: Tensor, start: Tensor, samples: int) -> Tensor:
    """Points ``[B, T, S, 2]`` spread along each segment ``p_{t−1} → p_t`` (its end included):
    the centres whose footprint discs the barrier measures, so a segment that cuts a rack
    corner between two poses is penalised as the strict swept check would fail it."""
    full = torch.cat([start[:, None, :2], pred[..., :2]], dim=1)
    a, b = full[:, :-1], full[:, 1:]
    s = torch.arange(1, samples + 1, device=pred.device, dtype=pred.dtype) / samples
    return a[:, :, None] + s[None, None, :, None] * (b - a)[:, :, None]


def obstacle_loss(pred: Tensor, batch: Mapping[str, Any], cfg: LossConfig) -> Tensor:
    """Barrier ``softplus(β·(m − clearance))/β`` per step, where the clearance is the least
    over ``cfg.obs_samples`` points of the step's segment; reduced over time by
    ``cfg.obs_reduce`` (mean, sum or max) and averaged over the batch."""
    return obstacle_terms(pred, batch, cfg).mean()


def obstacle_terms(pred: Tensor, batch: Mapping[str, Any], cfg: LossConfig) -> Tensor:
    """:func:`obstacle_loss` of each item, ``[B]``."""
    pts = swept_points(pred, batch["start_pose"], cfg.obs_samples)
    b, t, n = pts.shape[:3]
    sd = clearance_torch(pts.reshape(b, t * n, 2), batch).view(b, t, n).amin(-1)
    beta = cfg.obs_sharpness
    barrier = F.softplus(beta * (cfg.obs_margin - sd)) / beta  # [B, T]
    if cfg.obs_reduce == "sum":
        return barrier.sum(-1)
    if cfg.obs_reduce == "max":
        return barrier.amax(-1)
    return barrier.mean(-1)


def position_error(dxy: Tensor, cfg: LossConfig) -> Tensor:
    """Per-pose position error of ``dxy [..., 2]``: squared metres, or Huber on the distance."""
    if cfg.position_loss == "huber":
        dist = _safe_norm(dxy)
        delta = cfg.huber_delta
        return torch.where(dist <= delta, 0.5 * dist * dist, delta * (dist - 0.5 * delta))
    return (dxy * dxy).sum(-1)


def feasibility_loss(pred: Tensor, start: Tensor, limits: Tensor, lambda_psi: float) -> Tensor:
    """Hinges on step length and wrapped heading change, mean over steps and batch."""
    return feasibility_terms(pred, start, limits, lambda_psi).mean()


def feasibility_terms(pred: Tensor, start: Tensor, limits: Tensor, lambda_psi: float) -> Tensor:
    """:func:`feasibility_loss` of each item, ``[B]``."""
    full = torch.cat([start[:, None], pred], dim=1)
    step = _safe_norm(full[:, 1:, :2] - full[:, :-1, :2])
    turn = wrap_angle_torch(full[:, 1:, 2] - full[:, :-1, 2]).abs()
    over = F.relu(step - limits[:, None, 0]) + lambda_psi * F.relu(turn - limits[:, None, 1])
    return over.mean(-1)


@functools.lru_cache(maxsize=4096)
def parsed_formula(text: str, horizon: int) -> Formula:
    """The formula of a batch item's text, parsed once per (text, horizon) and cached."""
    return parse(text, horizon=horizon, regions=None)


def smooth_robustness(pred: Tensor, batch: Mapping[str, Any], k: float) -> Tensor:
    """Smooth robustness ``[B]`` of each item's formula over ``[p0; p̂]``.

    Items are grouped by formula, so that each is compiled once; when every item names the
    same regions, the predicate signals of the whole batch are computed in one pass and each
    group reads its rows (the same values as signals computed group by group).
    """
    horizon = int(batch["horizon"])
    full = torch.cat([batch["start_pose"][:, None, :2], pred[..., :2]], dim=1)
    groups: dict[str, list[int]] = {}
    for i, text in enumerate(batch["formula"]):
        groups.setdefault(text, []).append(i)
    regions: Sequence[Any] = batch["regions"]
    shared = _batch_signals(full, regions) if len(groups) > 1 else None
    rho = pred.new_zeros(pred.shape[0])
    for text, rows in groups.items():
        formula = parsed_formula(text, horizon)
        index = torch.tensor(rows, device=pred.device)
        if shared is not None:
            signals = {name: shared[name][index] for name in formula.regions}
        else:
            signals = predicate_signals_torch(full[index], [regions[i] for i in rows])
        rho = rho.index_put((index,), robustness(formula, signals, k=k))
    return rho


def _batch_signals(full: Tensor, regions: Sequence[Any]) -> dict[str, Tensor] | None:
    """Predicate signals ``name -> [B, T+1]`` of every item, or None when the items do not
    all name the same regions."""
    if len(regions) != full.shape[0]:
        return None
    try:
        names = [sorted(region_map(item)) for item in regions]
    except (TypeError, ValueError):  # left to the group-by-group path to report
        return None
    if any(n != names[0] for n in names[1:]):
        return None
    return predicate_signals_torch(full, regions)


@dataclass
class LossOutput:
    """Total loss, each unweighted term, and the smooth robustness of each item."""

    total: Tensor  # scalar to backpropagate
    terms: dict[str, Tensor]  # unweighted rec, end, obs, feas, stl, moe, balance, entropy
    rho: Tensor  # [B] smooth robustness of the predictions (the winning candidate's)


#: What the per-candidate terms read of a batch (the views and the rest are not repeated).
CANDIDATE_KEYS = (
    "trajectory",
    "start_pose",
    "limits",
    "arena",
    "obstacles",
    "obstacle_mask",
    "vertex_mask",
    "formula",
    "regions",
    "horizon",
)


def repeat_items(batch: Mapping[str, Any], k: int) -> dict[str, Any]:
    """The batch's :data:`CANDIDATE_KEYS` with every item repeated ``k`` times in place (item
    i → rows i·k..i·k+k−1), the layout of candidates flattened from ``[B, K, ...]``."""
    out: dict[str, Any] = {}
    for key in CANDIDATE_KEYS:
        value = batch[key]
        if isinstance(value, Tensor) and value.ndim > 0:
            out[key] = value.repeat_interleave(k, dim=0)
        elif isinstance(value, list):
            out[key] = [v for v in value for _ in range(k)]
        else:
            out[key] = value
    return out


def _reconstruction(pred: Tensor, gt: Tensor, cfg: LossConfig) -> tuple[Tensor, Tensor]:
    """Per-item ``rec`` (mean over t) and ``end`` errors of ``pred [N, T, 3]``."""
    dxy = pred[..., :2] - gt[..., :2]
    dpsi = wrap_angle_torch(pred[..., 2] - gt[..., 2])
    return (position_error(dxy, cfg) + dpsi * dpsi).mean(-1), position_error(dxy[:, -1], cfg)


def composite_loss(
    pred: Tensor,
    batch: Mapping[str, Any],
    routing: Sequence[RoutingInfo],
    cfg: LossConfig,
    num_buckets: int,
    warm: float = 1.0,
    candidates: Tensor | None = None,
    zones: Tensor | None = None,
    occupancy: Tensor | None = None,
) -> LossOutput:
    """Eq. (11) for predictions ``pred [B, T, 3]``; ``warm`` scales obs/feas/stl/moe weights.

    With ``candidates [B, K, T, 3]`` reconstruction and end-point terms train only each item's
    closest candidate (winner takes all), while the obstacle, feasibility and STL terms act on
    every candidate, so each of them is a plan of its own. ``zones`` (the zone table an image
    model predicted) adds the ``zone`` term, weighted by ``w_zone``, and ``occupancy`` (its
    predicted occupancy logits) the ``occ`` term, weighted by ``w_occ``.
    """
    gt = batch["trajectory"]
    if pred.shape != gt.shape:
        raise ValueError(f"predictions {tuple(pred.shape)} and ground truth {tuple(gt.shape)}")
    if candidates is None:
        rec_i, end_i = _reconstruction(pred, gt, cfg)
        rec, end = rec_i.mean(), end_i.mean()
        paths, view, winner = pred, batch, None
    else:
        b, k = candidates.shape[:2]
        paths = candidates.reshape(b * k, *candidates.shape[2:])
        view = repeat_items(batch, k)
        rec_i, end_i = _reconstruction(paths, view["trajectory"], cfg)
        fit = (rec_i + end_i).view(b, k)
        winner = fit.detach().argmin(-1)
        pick = torch.arange(b, device=fit.device)
        rec, end = rec_i.view(b, k)[pick, winner].mean(), end_i.view(b, k)[pick, winner].mean()
    obs_i = obstacle_terms(paths, view, cfg)
    feas_i = feasibility_terms(paths, view["start_pose"], view["limits"], cfg.lambda_psi)
    rho_all = smooth_robustness(paths, view, cfg.stl_k)
    stl_i = F.relu(cfg.gamma - rho_all)
    if winner is not None and cfg.candidate_terms == "best":
        # Only each item's candidate nearest to meeting the formula clear of the racks.
        plan = (cfg.w_obs * obs_i + cfg.w_feas * feas_i + cfg.w_stl * stl_i).view(b, k)
        best = plan.detach().argmin(-1)
        obs_i, feas_i, stl_i = (t.view(b, k)[pick, best] for t in (obs_i, feas_i, stl_i))
    obs, feas, stl = obs_i.mean(), feas_i.mean(), stl_i.mean()
    rho = rho_all if winner is None else rho_all.view(b, k)[pick, winner]
    terms = {"rec": rec, "end": end, "obs": obs, "feas": feas, "stl": stl}
    if routing:
        reg = moe_regularizers(routing, num_buckets)
        terms["balance"], terms["entropy"] = reg["balance"], reg["entropy"]
        terms["moe"] = cfg.lambda_bal * reg["balance"] + cfg.lambda_ent * reg["entropy"]
    else:
        terms["moe"] = rec.new_zeros(())
    total = (
        cfg.w_rec * rec
        + cfg.w_end * end
        + warm * (cfg.w_obs * obs + cfg.w_feas * feas + cfg.w_stl * stl + cfg.w_moe * terms["moe"])
    )
    if zones is not None:
        terms["zone"] = zone_loss(zones, list(batch["regions"]), batch["arena"])
        total = total + cfg.w_zone * terms["zone"]
    if occupancy is not None:
        target = occupancy_target(batch, occupancy.shape[-1])
        terms["occ"] = F.binary_cross_entropy_with_logits(occupancy, target)
        total = total + cfg.w_occ * terms["occ"]
    return LossOutput(total, terms, rho)


def occupancy_target(batch: Mapping[str, Any], grid: int) -> Tensor:
    """``float [B, G, G]``: 1 where a robot centred in the cell would overlap an obstacle or
    leave the arena (:func:`clearance_torch` below 0); rows along y."""
    arena = batch["arena"]
    u = (torch.arange(grid, device=arena.device, dtype=arena.dtype) + 0.5) / grid
    vy, vx = torch.meshgrid(u, u, indexing="ij")
    unit = torch.stack([vx.flatten(), vy.flatten()], dim=-1)
    centres = arena[:, None, :2] + unit[None] * (arena[:, 2:] - arena[:, :2])[:, None]
    with torch.no_grad():
        occupied = clearance_torch(centres, batch) < 0
    return occupied.view(-1, grid, grid).to(arena.dtype)


def schedule(progress: float, cfg: TrainConfig) -> tuple[float, float]:
    """``(ρ, r)`` at ``progress`` (fraction of the run's steps done, in [0, 1]).

    Teacher forcing falls linearly from 1 to 0 at ``tf_free_from`` (free running after), and
    the secondary-weight factor rises linearly from ``r_min`` to 1 over ``loss_warmup``.
    """
    tf = 0.0 if cfg.tf_free_from <= 0 else max(0.0, 1.0 - progress / cfg.tf_free_from)
    if cfg.loss_warmup <= 0:
        return tf, 1.0
    frac = min(1.0, max(0.0, progress / cfg.loss_warmup))
    return tf, cfg.loss_warmup_min + (1.0 - cfg.loss_warmup_min) * frac
