"""S-MSP, the end-to-end structural-MoE STL planner, and its dense baseline (paper §V).

``f_θ(images, φ, p0, R) → Ŷ_{1:T}``. The memory is
``M0 = [V; L; c1, c2; CLS; S]`` (image latents, text tokens, pose/region context and the
structural STL tokens, masked where padded); the decoder predicts one pose per step.

Output parameterisation. Step ``t`` predicts a delta from the pose it was fed,
``ŷ_t = ỹ_{t−1} ⊕ Δ_t``, in the world frame anchored at ``p0``. With the ``bounded`` head
``Δxy = d_max·tanh(‖u‖)·u/‖u‖`` and ``Δψ = δ_max·tanh(u_ψ)`` using each task's limits, so a
free-running rollout (inference, or teacher forcing 0) respects the step-length and heading
limits by construction; the ``free`` head leaves deltas unbounded and relies on the
feasibility loss. Yaw is wrapped to (−π, π].

Parallel decoding (``ModelConfig.decoding="parallel"``, not the paper's): every step reads
``p0`` and its own time, attends to all steps, and the poses are ``p0`` plus the running sums
of the bounded deltas, so training and inference run the same computation (no exposure
bias, no teacher forcing) and the limits still hold by construction.

Scheduled sampling (§V-B). With probability ``ρ`` a step is fed the ground-truth pose,
otherwise the model's own previous prediction (gradients flow through it unless the trainer
detaches it); ``ρ = 1`` runs all steps in one teacher-forced pass, ``ρ < 1`` decodes step by
step through the KV cache.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from models.angles import wrap_angle_torch
from models.candidates import choose_candidates
from models.config import SAMPLING_MODES, ModelConfig
from models.decoder import TrajectoryDecoder
from models.encoders import (
    GeometryEncoder,
    ImageEncoder,
    PoseRegionEncoder,
    StructuralEncoder,
    TextEncoder,
    normalize_xy,
)
from models.moe import RoutingInfo, batch_buckets
from models.occupancy import OccupancyHead
from models.zones import ZoneHead, as_features, bound_zone_features, zone_table

MODEL_NAMES = ("smsp", "baseline")
#: Batch key of the retrieved expert paths a retrieval-residual model reads, float32
#: ``[B, T, 3]`` (poses t = 1..T; see :mod:`models.residual`).
RETRIEVED_KEY = "retrieved"


@dataclass
class Memory:
    """Encoded conditioning of a batch."""

    tokens: Tensor  # [B, M, d] memory M0
    mask: Tensor  # [B, M] True where a token is real
    buckets: Tensor  # [B, T] routing bucket of each step
    formula_embedding: Tensor  # [B, d] CLS output of the structural encoder
    step_context: Tensor | None = None  # [B, T, d] added to each step's query (or None)
    zones: Tensor | None = None  # [B, Z, 5] zone table predicted from the views (or None)
    occupancy: Tensor | None = None  # [B, G, G] occupancy logits predicted from the views


@dataclass
class ModelOutput:
    """Predicted trajectory and the MoE routing records (empty for the baseline)."""

    trajectory: Tensor  # [B, T, 3] poses t = 1..T in the world frame, yaw wrapped
    routing: list[RoutingInfo]  # one record per MoE block, tokens flattened over (B, T)
    candidates: Tensor | None = None  # [B, K, T, 3] every candidate path (K > 1 only)
    zones: Tensor | None = None  # [B, Z, 5] zone table predicted from the views (or None)
    occupancy: Tensor | None = None  # [B, G, G] occupancy logits predicted from the views


class SMSP(nn.Module):
    """The S-MSP planner (``use_moe=True``) or the dense baseline (``use_moe=False``)."""

    def __init__(self, cfg: ModelConfig, use_moe: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        self.use_moe = use_moe and cfg.moe_layers > 0
        if cfg.encoder == "geometry":
            self.geometry_encoder = GeometryEncoder(cfg.d_model)
        else:
            self.image_encoder = ImageEncoder(cfg)
            if cfg.bind_zones:
                self.zone_head = ZoneHead(cfg.d_model, cfg.num_heads)
            if cfg.occupancy_grid:
                self.occupancy_head = OccupancyHead(cfg.d_model, cfg.num_heads, cfg.occupancy_grid)
        self.text_encoder = TextEncoder(cfg)
        self.context_encoder = PoseRegionEncoder(cfg.d_model)
        self.structural_encoder = StructuralEncoder(cfg)
        self.memory_type = nn.Embedding(5, cfg.d_model)  # image / text / context / CLS / S
        if cfg.step_conditioning:
            self.step_context = nn.Linear(cfg.d_model, cfg.d_model)
            nn.init.zeros_(self.step_context.weight)
            nn.init.zeros_(self.step_context.bias)
        self.decoder = TrajectoryDecoder(cfg, self.use_moe)
        self.head = nn.Linear(cfg.d_model, 3 * cfg.candidates)
        nn.init.zeros_(self.head.bias)
        if cfg.retrieval_residual:  # the first plan is the retrieved path itself
            nn.init.zeros_(self.head.weight)
        else:
            nn.init.normal_(self.head.weight, std=0.02)

    # -- encoding ------------------------------------------------------------------------------

    def encode(self, batch: Mapping[str, Any]) -> Memory:
        """Run the four encoders and assemble ``M0`` with its padding mask and the buckets."""
        horizon = int(batch.get("horizon", self.cfg.horizon))
        if horizon != self.cfg.horizon:
            raise ValueError(f"batch horizon {horizon} differs from the model's {self.cfg.horizon}")
        device = self.head.weight.device
        if self.cfg.encoder == "geometry":
            v, v_mask = self.geometry_encoder(
                batch["obstacles"],
                batch["obstacle_mask"],
                batch["vertex_mask"],
                list(batch["regions"]),
                batch["arena"],
            )
        else:
            v = self.image_encoder(batch["images"])
            v_mask = torch.ones(v.shape[:2], dtype=torch.bool, device=device)
        text = self.text_encoder(list(batch["formula"]))
        ctx = self.context_encoder(batch["start_pose"], batch["arena"], batch["limits"])
        zone_pred, bound = None, None
        if self.cfg.bind_zones:
            if self.cfg.encoder == "geometry":
                table = zone_table(list(batch["regions"]), batch["arena"])[0]
            else:
                zone_pred = self.zone_head(v)
                table = as_features(zone_pred)
            length = batch["stl_ids"].shape[1]
            bound = bound_zone_features(list(batch["stl_tokens"]), length, table)
        cls, s = self.structural_encoder(
            batch["stl_ids"],
            batch["stl_intervals"],
            batch["stl_depth"],
            batch["stl_arity"],
            batch["stl_mask"],
            bound,
        )
        parts = [v, text, ctx, cls[:, None]]
        if self.cfg.struct_in_memory:
            parts.append(s)
        types = torch.cat(
            [torch.full((p.shape[1],), i, dtype=torch.long) for i, p in enumerate(parts)]
        ).to(device)
        tokens = torch.cat(parts, dim=1) + self.memory_type(types)
        b = tokens.shape[0]
        rest = sum(p.shape[1] for p in parts[1:4])  # text, context and CLS are always real
        masks = [v_mask, torch.ones(b, rest, dtype=torch.bool, device=device)]
        if self.cfg.struct_in_memory:
            masks.append(batch["stl_mask"].to(device=device, dtype=torch.bool))
        mask = torch.cat(masks, dim=1)
        buckets = batch_buckets(batch["stl_tokens"], horizon, self.cfg.num_bands).to(device)
        context = None
        if self.cfg.step_conditioning:
            context = self._step_context(s, batch["stl_intervals"], batch["stl_mask"], horizon)
        occupancy = None
        if self.cfg.encoder != "geometry" and self.cfg.occupancy_grid:
            occupancy = self.occupancy_head(v)
        return Memory(tokens, mask, buckets, cls, context, zone_pred, occupancy)

    def _step_context(self, s: Tensor, intervals: Tensor, mask: Tensor, horizon: int) -> Tensor:
        """Mean of the structural tokens ``s [B, L, d]`` whose interval ``[a, b]`` (fractions
        of the horizon) holds step ``t``, for ``t = 1..T`` → ``[B, T, d]``."""
        tau = torch.arange(1, horizon + 1, device=s.device, dtype=s.dtype)[None, :, None] / horizon
        lo, hi = intervals[:, None, :, 0].to(s.dtype), intervals[:, None, :, 1].to(s.dtype)
        real = mask.to(device=s.device, dtype=torch.bool)[:, None, :] & (hi > 0)
        active = ((lo <= tau + 1e-6) & (tau <= hi + 1e-6) & real).to(s.dtype)  # [B, T, L]
        pooled = active @ s / active.sum(-1, keepdim=True).clamp_min(1.0)
        return self.step_context(pooled)

    def _queries(self, frames: Tensor, start: int, mem: Memory) -> Tensor:
        """Decoder queries of steps ``start..start+n−1`` from their frame features."""
        x = self.decoder.embed(frames, start)
        if mem.step_context is not None:
            x = x + mem.step_context[:, start : start + x.shape[1]]
        return x

    # -- decoding ------------------------------------------------------------------------------

    def _frames(self, poses: Tensor, arena: Tensor) -> Tensor:
        yaw = poses[..., 2:3]
        return torch.cat([normalize_xy(poses[..., :2], arena), yaw.cos(), yaw.sin()], dim=-1)

    def _deltas(self, raw: Tensor, limits: Tensor) -> tuple[Tensor, Tensor]:
        """Position and heading deltas ``[B, n, 2]``, ``[B, n, 1]`` of head outputs ``raw``."""
        d_max = limits[:, None, 0:1]
        dpsi_max = limits[:, None, 1:2]
        u = raw[..., :2]
        if self.cfg.head == "bounded":
            norm = torch.sqrt((u * u).sum(-1, keepdim=True) + 1e-12)
            return d_max * torch.tanh(norm) * u / norm, dpsi_max * torch.tanh(raw[..., 2:3])
        return d_max * u, dpsi_max * raw[..., 2:3]

    def _step_pose(self, prev: Tensor, raw: Tensor, limits: Tensor) -> Tensor:
        """Pose ``prev ⊕ Δ(raw)`` for ``prev, raw [B, n, 3]``, ``limits [B, 3]``."""
        dxy, dpsi = self._deltas(raw, limits)
        return torch.cat([prev[..., :2] + dxy, wrap_angle_torch(prev[..., 2:3] + dpsi)], dim=-1)

    @staticmethod
    def _clipped_steps(
        start: Tensor, raw: Tensor, arena: Tensor, limits: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Steps of the ``waypoints`` head: ``raw [B, T, 3]`` are poses relative to ``p0``
        (positions in half-arena units, yaw in radians); each step between consecutive
        waypoints is clipped to ``d_max`` in length and ``δ_max`` in turn, so a plan within
        the limits passes unchanged and every position's error reaches its own output."""
        half = (arena[:, None, 2:] - arena[:, None, :2]) / 2
        xy = torch.cat([start[..., :2], start[..., :2] + raw[..., :2] * half], dim=1)
        yaw = torch.cat([start[..., 2:3], start[..., 2:3] + raw[..., 2:3]], dim=1)
        step = xy[:, 1:] - xy[:, :-1]
        d_max, dpsi_max = limits[:, None, 0:1], limits[:, None, 1:2]
        norm = torch.sqrt((step * step).sum(-1, keepdim=True) + 1e-12)
        # Clipped just inside the limits, so float32 rounding never lands a step beyond them.
        d_max, dpsi_max = d_max * (1 - 1e-5), dpsi_max * (1 - 1e-5)
        dxy = step * torch.clamp(d_max / norm, max=1.0)
        turn = wrap_angle_torch(yaw[:, 1:] - yaw[:, :-1])
        return dxy, torch.clamp(turn, -dpsi_max, dpsi_max)

    def _parallel(self, batch: Mapping[str, Any], mem: Memory) -> ModelOutput:
        """All ``T`` steps in one pass, each fed ``p0`` and its time; poses are ``p0`` plus
        the running sums of the deltas, so training sees exactly what inference produces.
        With ``K`` candidates the head gives ``K`` paths; ``trajectory`` is the first and
        ``candidates`` holds all of them."""
        start = batch["start_pose"][:, None]
        if self.cfg.retrieval_residual:
            ref = batch[RETRIEVED_KEY]
            frames = self._frames(ref, batch["arena"])
        else:
            frames = self._frames(start, batch["arena"]).expand(-1, self.cfg.horizon, -1)
        h, infos = self.decoder(self._queries(frames, 0, mem), mem.tokens, mem.mask, mem.buckets)
        b, t, k = h.shape[0], self.cfg.horizon, self.cfg.candidates
        raw = self.head(h).view(b, t, k, 3)
        if self.cfg.retrieval_residual:  # waypoints are the retrieved path plus the output
            half = (batch["arena"][:, None, 2:] - batch["arena"][:, None, :2]) / 2
            base = torch.cat(
                [(ref[..., :2] - start[..., :2]) / half, ref[..., 2:] - start[..., 2:]], -1
            )
            raw = raw + base[:, :, None]
        raw = raw.transpose(1, 2).reshape(b * k, t, 3)
        start_k = start.repeat_interleave(k, dim=0)
        arena = batch["arena"].repeat_interleave(k, dim=0)
        limits = batch["limits"].repeat_interleave(k, dim=0)
        if self.cfg.head == "waypoints":
            dxy, dpsi = self._clipped_steps(start_k, raw, arena, limits)
        else:
            dxy, dpsi = self._deltas(raw, limits)
        xy = start_k[..., :2] + dxy.cumsum(dim=1)
        yaw = wrap_angle_torch(start_k[..., 2:3] + dpsi.cumsum(dim=1))
        paths = torch.cat([xy, yaw], dim=-1).view(b, k, t, 3)
        return ModelOutput(paths[:, 0], infos, paths if k > 1 else None, mem.zones, mem.occupancy)

    def forward(
        self,
        batch: Mapping[str, Any],
        teacher_forcing: float = 1.0,
        generator: torch.Generator | None = None,
        memory: Memory | None = None,
        detach_feedback: bool = False,
        sampling: str = "sequential",
    ) -> ModelOutput:
        """Training pass: predictions for ``t = 1..T`` with scheduled sampling at rate ρ.

        With ``detach_feedback`` the poses fed back are detached, so a step's loss reaches
        only its own delta; by default gradients flow through the whole rollout.
        ``sampling="two_pass"`` replaces the step-by-step decoding of ``0 < ρ < 1`` by a
        free-running rollout without gradient (what inference produces, errors compounding),
        then a parallel pass fed the ground truth where the coin says so and the rollout's
        pose elsewhere
        (ρ = 0 still decodes step by step). With ``decoding="parallel"`` there is nothing to
        feed back: ρ and the sampling mode are ignored and the output is the inference output.
        """
        if not 0.0 <= teacher_forcing <= 1.0:
            raise ValueError(f"teacher_forcing must be in [0, 1], got {teacher_forcing}")
        if sampling not in SAMPLING_MODES:
            raise ValueError(f"sampling must be one of {SAMPLING_MODES}, got {sampling!r}")
        mem = self.encode(batch) if memory is None else memory
        if self.cfg.decoding == "parallel":
            return self._parallel(batch, mem)
        if teacher_forcing >= 1.0:
            return self._teacher_forced(batch, mem)
        gt = batch["trajectory"]
        if gt.shape[1] != self.cfg.horizon:
            raise ValueError(f"trajectory has {gt.shape[1]} steps, expected {self.cfg.horizon}")
        coins = torch.rand(gt.shape[:2], generator=generator, device="cpu").to(gt.device)
        use_gt = coins < teacher_forcing
        if sampling == "two_pass" and teacher_forcing > 0.0:
            with torch.no_grad():
                first = self._autoregressive(batch, _detached(mem), None, None).trajectory
            fed = torch.where(use_gt[..., None], gt, first)
            return self._teacher_forced(batch, mem, fed)
        return self._autoregressive(batch, mem, gt, use_gt, detach_feedback)

    def _teacher_forced(
        self, batch: Mapping[str, Any], mem: Memory, fed: Tensor | None = None
    ) -> ModelOutput:
        """One parallel pass fed ``fed [B, T, 3]`` (default: the ground truth)."""
        gt = batch["trajectory"] if fed is None else fed
        if gt.shape[1] != self.cfg.horizon:
            raise ValueError(f"trajectory has {gt.shape[1]} steps, expected {self.cfg.horizon}")
        prev = torch.cat([batch["start_pose"][:, None], gt[:, :-1]], dim=1)
        x = self._queries(self._frames(prev, batch["arena"]), 0, mem)
        h, infos = self.decoder(x, mem.tokens, mem.mask, mem.buckets)
        pose = self._step_pose(prev, self.head(h), batch["limits"])
        return ModelOutput(pose, infos, zones=mem.zones, occupancy=mem.occupancy)

    def _autoregressive(
        self,
        batch: Mapping[str, Any],
        mem: Memory,
        gt: Tensor | None,
        use_gt: Tensor | None,
        detach_feedback: bool = False,
    ) -> ModelOutput:
        cache = self.decoder.init_cache(mem.tokens, mem.mask, mem.buckets)
        prev = batch["start_pose"][:, None]
        arena, limits = batch["arena"], batch["limits"]
        out = []
        for i in range(self.cfg.horizon):
            x = self._queries(self._frames(prev, arena), i, mem)
            h = self.decoder.step(x, cache)
            pose = self._step_pose(prev, self.head(h), limits)
            out.append(pose)
            prev = pose.detach() if detach_feedback else pose
            if gt is not None and use_gt is not None:
                prev = torch.where(use_gt[:, i, None, None], gt[:, i : i + 1], prev)
        routing = self.decoder.routing(cache)
        return ModelOutput(torch.cat(out, dim=1), routing, zones=mem.zones, occupancy=mem.occupancy)

    def generate(self, batch: Mapping[str, Any], use_cache: bool = True) -> ModelOutput:
        """Free-running rollout from ``p0`` (no gradient).

        ``use_cache=False`` recomputes the whole prefix at every step, the way the authors'
        code decodes; it gives the same trajectory and exists for comparison.
        """
        with torch.no_grad():
            mem = self.encode(batch)
            if self.cfg.decoding == "parallel":
                out = self._parallel(batch, mem)
                if out.candidates is not None:
                    pick = choose_candidates(out.candidates, batch, out.zones, out.occupancy)
                    out.trajectory = out.candidates[torch.arange(len(pick)), pick]
                return out
            if use_cache:
                return self._autoregressive(batch, mem, None, None)
            poses = batch["start_pose"][:, None]
            arena, limits = batch["arena"], batch["limits"]
            infos: list[RoutingInfo] = []
            for i in range(self.cfg.horizon):
                x = self._queries(self._frames(poses, arena), 0, mem)
                h, infos = self.decoder(x, mem.tokens, mem.mask, mem.buckets)
                nxt = self._step_pose(poses[:, i : i + 1], self.head(h[:, i : i + 1]), limits)
                poses = torch.cat([poses, nxt], dim=1)
            return ModelOutput(poses[:, 1:], infos)


def _detached(mem: Memory) -> Memory:
    """The memory cut from the graph (for a rollout run without gradient)."""
    return Memory(
        mem.tokens.detach(),
        mem.mask,
        mem.buckets,
        mem.formula_embedding.detach(),
        None if mem.step_context is None else mem.step_context.detach(),
        None if mem.zones is None else mem.zones.detach(),
        None if mem.occupancy is None else mem.occupancy.detach(),
    )


def build_model(name: str, config: ModelConfig, seed: int | None = 0) -> SMSP:
    """``"smsp"`` (HKV-MoE decoder) or ``"baseline"`` (same model, dense FFNs).

    Parameters are initialised from ``seed`` inside a forked RNG scope, so building a model
    leaves the global torch RNG untouched; ``seed=None`` uses the current global RNG.
    """
    if name not in MODEL_NAMES:
        raise ValueError(f"unknown model {name!r}; choose one of {MODEL_NAMES}")
    if not isinstance(config, ModelConfig):
        raise TypeError(f"config must be a ModelConfig, got {type(config).__name__}")
    scope = torch.random.fork_rng(devices=[]) if seed is not None else contextlib.nullcontext()
    with scope:
        if seed is not None:
            torch.manual_seed(seed)
        return SMSP(config, use_moe=name == "smsp")


def parameter_count(model: nn.Module) -> int:
    """Number of trainable scalars."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def batch_to(batch: Mapping[str, Any], device: torch.device | str) -> dict[str, Any]:
    """The batch with every tensor moved to ``device`` (lists and ints unchanged)."""
    return {
        k: v.to(device, non_blocking=True) if isinstance(v, Tensor) else v for k, v in batch.items()
    }


__all__ = [
    "MODEL_NAMES",
    "SMSP",
    "Memory",
    "ModelOutput",
    "batch_to",
    "build_model",
    "parameter_count",
    "wrap_angle_torch",
]
