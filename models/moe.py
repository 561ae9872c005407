"""STL-structured hierarchical key-value mixture of experts (paper §V-B, Eqs. (8)–(10)).

Routing buckets. Each decoding step ``t = 1..T`` gets the bucket ``o_t = b(op(t), band(t))``:

- ``op(t)`` is the innermost temporal operator whose window ``[a, b]`` covers ``t``. Windows
  of one formula may overlap (``F[18,28](C) or G[19,22](B)``); "innermost" is the shortest
  covering window, ties going to the first operator in preorder.
- ``band(t) = ⌊(t − a)·K / (b − a + 1)⌋ ∈ {0..K−1}``, the coarse time band inside that window.
- ``b(F, k) = 1 + k``, ``b(G, k) = 1 + K + k``; a step covered by no operator goes to the
  "free" bucket 0. There are ``B = 2K + 1`` buckets (the paper's B = 6 op-band buckets for
  K = 3, plus the free bucket it leaves undefined).

Each bucket owns ``E'`` experts. A step's router scores only its bucket's experts,
``g = softmax(<W_q h, K_e> / (√d_k·τ))`` over the bucket, keeps the top-k of them (weights
stay normalised over the bucket, Eq. (9)), and the output is blended with a shared dense FFN
by a learned gate ``α = sigmoid(a)`` initialised towards the dense path (Eq. (10)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from schemas.stl import StlToken

FREE_BUCKET = 0


def compute_buckets(stl_tokens: Sequence[StlToken], horizon: int, num_bands: int) -> Tensor:
    """Routing bucket of every step ``t = 1..horizon`` of one formula: ``LongTensor [T]``."""
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    if isinstance(num_bands, bool) or not isinstance(num_bands, int) or num_bands < 1:
        raise ValueError(f"num_bands must be a positive integer, got {num_bands!r}")
    out = torch.full((horizon,), FREE_BUCKET, dtype=torch.long)
    best_len = torch.full((horizon,), horizon + 2, dtype=torch.long)
    t = torch.arange(1, horizon + 1)
    for tok in stl_tokens:  # preorder: a strictly shorter window replaces, a tie keeps the first
        if tok.op not in ("F", "G"):
            continue
        length = tok.b - tok.a + 1
        covered = (t >= tok.a) & (t <= tok.b) & (length < best_len)
        band = torch.clamp((t - tok.a) * num_bands // length, 0, num_bands - 1)
        family = 0 if tok.op == "F" else 1
        out = torch.where(covered, 1 + family * num_bands + band, out)
        best_len = torch.where(covered, torch.full_like(best_len, length), best_len)
    return out


def batch_buckets(stl_tokens: Sequence[Sequence[StlToken]], horizon: int, num_bands: int) -> Tensor:
    """:func:`compute_buckets` for a batch of formulas: ``LongTensor [B, T]``."""
    cache: dict[tuple[StlToken, ...], Tensor] = {}
    rows = []
    for toks in stl_tokens:
        key = tuple(toks)
        if key not in cache:
            cache[key] = compute_buckets(key, horizon, num_bands)
        rows.append(cache[key])
    return torch.stack(rows)


class DenseFFN(nn.Module):
    """Position-wise ``Linear → GELU → Linear`` feed-forward network."""

    def __init__(self, d_model: int, ffn_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_model, ffn_dim)
        self.fc2 = nn.Linear(ffn_dim, d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, h: Tensor) -> Tensor:
        return self.fc2(self.dropout(F.gelu(self.fc1(h))))


@dataclass
class RoutingInfo:
    """Router outputs of one MoE layer, for the regularisers and for inspection."""

    probs: Tensor  # [N, E'] gate distribution over the active bucket's experts
    buckets: Tensor  # [N] active bucket of each token
    selected: Tensor  # [N, k] chosen expert slots inside the bucket


class HKVMoE(nn.Module):
    """Shared dense FFN + α · bucket-restricted top-k mixture of expert FFNs."""

    def __init__(
        self,
        d_model: int,
        ffn_dim: int,
        num_buckets: int,
        experts_per_bucket: int,
        top_k: int,
        router_dim: int,
        temperature: float = 1.0,
        alpha_mode: str = "scalar",
        alpha_init: float = -4.0,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if not 1 <= top_k <= experts_per_bucket:
            raise ValueError(f"top_k must be in 1..{experts_per_bucket}, got {top_k}")
        self.num_buckets = num_buckets
        self.experts_per_bucket = experts_per_bucket
        self.top_k = top_k
        self.router_dim = router_dim
        self.temperature = temperature
        n = num_buckets * experts_per_bucket
        self.shared = DenseFFN(d_model, ffn_dim, dropout)
        # Expert weights are stored side by side so that all experts run in two matmuls.
        bound1, bound2 = 1 / math.sqrt(d_model), 1 / math.sqrt(ffn_dim)
        self.w1 = nn.Parameter(torch.empty(d_model, n * ffn_dim).uniform_(-bound1, bound1))
        self.b1 = nn.Parameter(torch.empty(n * ffn_dim).uniform_(-bound1, bound1))
        self.w2 = nn.Parameter(torch.empty(n, ffn_dim, d_model).uniform_(-bound2, bound2))
        self.b2 = nn.Parameter(torch.empty(n, d_model).uniform_(-bound2, bound2))
        self.router_query = nn.Linear(d_model, router_dim, bias=False)
        # The router's expert keys K_e, grouped [bucket, expert slot, d_k].
        self.expert_keys = nn.Parameter(
            torch.randn(num_buckets, experts_per_bucket, router_dim) / math.sqrt(router_dim)
        )
        width = 1 if alpha_mode == "scalar" else d_model
        self.alpha_logit = nn.Parameter(torch.full((width,), float(alpha_init)))
        self.dropout = nn.Dropout(dropout)
        self.ffn_dim = ffn_dim

    @property
    def alpha(self) -> Tensor:
        """The blend gate α ∈ (0, 1), ``[1]`` or ``[d]``."""
        return torch.sigmoid(self.alpha_logit)

    def route(self, h: Tensor, buckets: Tensor) -> tuple[Tensor, RoutingInfo]:
        """Dense ``[N, E]`` mixture weights (zero outside the top-k of each token's bucket)."""
        q = self.router_query(h)  # [N, dk]
        keys = self.expert_keys[buckets]  # [N, E', dk]
        logits = torch.einsum("nk,nek->ne", q, keys) / (
            math.sqrt(self.router_dim) * self.temperature
        )
        probs = logits.softmax(-1)
        if self.top_k == self.experts_per_bucket:
            selected = torch.arange(self.top_k, device=h.device).expand(h.shape[0], -1)
            weights_in_bucket = probs
        else:
            selected = probs.topk(self.top_k, dim=-1).indices
            keep = torch.zeros_like(probs).scatter_(-1, selected, 1.0)
            weights_in_bucket = probs * keep
        n = self.num_buckets * self.experts_per_bucket
        cols = buckets[:, None] * self.experts_per_bucket + torch.arange(
            self.experts_per_bucket, device=h.device
        )
        weights = h.new_zeros(h.shape[0], n).scatter(-1, cols, weights_in_bucket)
        return weights, RoutingInfo(probs, buckets, selected)

    def forward(self, h: Tensor, buckets: Tensor) -> tuple[Tensor, RoutingInfo]:
        """``h [..., d]`` with ``buckets [...]`` → (``[..., d]``, routing of the flat tokens)."""
        shape = h.shape
        x = h.reshape(-1, shape[-1])
        weights, info = self.route(x, buckets.reshape(-1))
        n = weights.shape[1]
        hidden = F.gelu(torch.addmm(self.b1, x, self.w1)).view(-1, n, self.ffn_dim)
        hidden = self.dropout(hidden) * weights[:, :, None]
        moe = torch.addmm(weights @ self.b2, hidden.reshape(x.shape[0], -1), self.w2.flatten(0, 1))
        out = self.shared(x) + self.alpha * moe
        return out.view(shape), info

    def prepare(self, buckets: Tensor) -> StepPlan | None:
        """A :class:`StepPlan` for the buckets ``[B, T]`` of a run (None for channel-wise α,
        which :meth:`forward` handles)."""
        if self.alpha_logit.numel() != 1:
            return None
        scale = 1.0 / (math.sqrt(self.router_dim) * self.temperature)
        folded = torch.einsum("kd,bek->bde", self.router_query.weight, self.expert_keys) * scale
        n, e = self.num_buckets * self.experts_per_bucket, self.experts_per_bucket
        cols = 1 + buckets[..., None] * e + torch.arange(e, device=buckets.device)  # [B, T, E']
        spread = F.one_hot(cols, 1 + n).to(folded.dtype) * self.alpha
        unit = torch.zeros(1 + n, dtype=folded.dtype, device=folded.device)
        unit[0] = 1.0
        sh = self.shared
        return StepPlan(
            router=folded[buckets],
            spread=spread,
            buckets=buckets,
            unit=unit,
            w1=torch.cat([sh.fc1.weight.T, self.w1], dim=1),
            b1=torch.cat([sh.fc1.bias, self.b1]),
            w2=torch.cat([sh.fc2.weight.T, self.w2.flatten(0, 1)], dim=0),
            b2=torch.cat([sh.fc2.bias[None], self.b2], dim=0),
        )

    def step(self, h: Tensor, plan: StepPlan, index: int) -> tuple[Tensor, RoutingInfo]:
        """The layer for one token per sample, ``h [B, d]`` at step ``index``; equals
        :meth:`forward` on those tokens."""
        probs = torch.bmm(h[:, None], plan.router[:, index]).softmax(-1)  # [B, 1, E']
        if self.top_k < self.experts_per_bucket:
            selected = probs[:, 0].topk(self.top_k, dim=-1).indices
            mix = probs * torch.zeros_like(probs[:, 0]).scatter_(-1, selected, 1.0)[:, None]
        else:
            selected = torch.arange(self.top_k, device=h.device).expand(h.shape[0], -1)
            mix = probs
        s = torch.baddbmm(plan.unit, mix, plan.spread[:, index])[:, 0]  # [B, 1+E]
        hidden = F.gelu(torch.addmm(plan.b1, h, plan.w1)).view(h.shape[0], -1, self.ffn_dim)
        hidden = self.dropout(hidden) * s[:, :, None]
        out = torch.addmm(s @ plan.b2, hidden.flatten(1), plan.w2)
        return out, RoutingInfo(probs[:, 0], plan.buckets[:, index], selected)


@dataclass
class StepPlan:
    """Tensors of one decoding run for :meth:`HKVMoE.step`: the router folded per step,
    the dense and expert FFNs fused into two matmuls, α folded into the mixture weights."""

    router: Tensor  # [B, T, d, E'] W_qᵀ K_bᵀ / (√d_k·τ) of each step's bucket
    spread: Tensor  # [B, T, E', 1+E] α at (slot, 1 + global expert column), else 0
    buckets: Tensor  # [B, T]
    unit: Tensor  # [1+E] one-hot of the shared path
    w1: Tensor  # [d, (1+E)·f] shared fc1 then every expert's first layer
    b1: Tensor  # [(1+E)·f]
    w2: Tensor  # [(1+E)·f, d]
    b2: Tensor  # [1+E, d] shared fc2 bias then expert biases


def moe_regularizers(infos: Sequence[RoutingInfo], num_buckets: int) -> dict[str, Tensor]:
    """Load-balance and entropy regularisers averaged over MoE layers (both 0 at uniform).

    ``balance``: per bucket, ``E'·Σ_e P̄_e² − 1`` with ``P̄_e`` the mean gate of expert ``e``
    over the bucket's tokens (the importance of each expert), weighted by the bucket's token
    share; it vanishes when every bucket spreads its tokens evenly. ``entropy``:
    ``1 − H(g_t)/log E'`` averaged over tokens, penalising peaky gates.
    """
    if not infos:
        raise ValueError("moe_regularizers needs at least one routing record")
    bal, ent = [], []
    for info in infos:
        probs, buckets = info.probs, info.buckets
        e = probs.shape[-1]
        if e == 1:
            bal.append(probs.sum() * 0.0)
            ent.append(probs.sum() * 0.0)
            continue
        onehot = F.one_hot(buckets, num_buckets).to(probs.dtype)  # [N, B]
        count = onehot.sum(0)  # [B]
        mean_p = onehot.T @ probs / count.clamp(min=1.0)[:, None]  # [B, E']
        per_bucket = e * (mean_p**2).sum(-1) - 1.0
        bal.append((per_bucket * count).sum() / probs.shape[0])
        h = -(probs * probs.clamp_min(1e-12).log()).sum(-1)
        ent.append((1.0 - h / math.log(e)).mean())
    return {"balance": torch.stack(bal).mean(), "entropy": torch.stack(ent).mean()}
