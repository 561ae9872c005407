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
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from schemas.stl import StlToken

FREE_BUCKET = 0
# From this many tokens on, a full-sequence pass groups the tokens by bucket and runs only each
# bucket's experts; below it one fused pass over all experts costs less (measured on CPU).
GROUPED_MIN_TOKENS = 128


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

    def step(self, h: Tensor) -> Tensor:
        """:meth:`forward` on one token per sample ``h [B, d]``, without module-call overhead."""
        hidden = F.gelu(torch.addmm(self.fc1.bias, h, self.fc1.weight.T))
        if self.training and self.dropout.p > 0:
            hidden = self.dropout(hidden)
        return torch.addmm(self.fc2.bias, hidden, self.fc2.weight.T)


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

    def _gates(self, h: Tensor, buckets: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Gate distribution ``[N, E']`` over each token's bucket, the chosen slots ``[N, k]``
        and the mixture weights ``[N, E']`` (the gates, zero outside the top-k)."""
        q = self.router_query(h)  # [N, dk]
        keys = self.expert_keys[buckets]  # [N, E', dk]
        logits = torch.einsum("nk,nek->ne", q, keys) / (
            math.sqrt(self.router_dim) * self.temperature
        )
        probs = logits.softmax(-1)
        if self.top_k == self.experts_per_bucket:
            selected = torch.arange(self.top_k, device=h.device).expand(h.shape[0], -1)
            return probs, selected, probs
        selected = probs.topk(self.top_k, dim=-1).indices
        keep = torch.zeros_like(probs).scatter_(-1, selected, 1.0)
        return probs, selected, probs * keep

    def route(self, h: Tensor, buckets: Tensor) -> tuple[Tensor, RoutingInfo]:
        """Dense ``[N, E]`` mixture weights (zero outside the top-k of each token's bucket)."""
        probs, selected, weights_in_bucket = self._gates(h, buckets)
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
        flat = buckets.reshape(-1)
        if x.shape[0] < GROUPED_MIN_TOKENS:
            weights, info = self.route(x, flat)
            moe = self._mix_all(x, weights)
        else:
            probs, selected, weights_in_bucket = self._gates(x, flat)
            info = RoutingInfo(probs, flat, selected)
            moe = self._mix_grouped(x, flat, weights_in_bucket)
        out = self.shared(x) + self.alpha * moe
        return out.view(shape), info

    def _mix_all(self, x: Tensor, weights: Tensor) -> Tensor:
        """Expert mixture ``[N, d]`` running every expert on every token (dense weights)."""
        n = weights.shape[1]
        hidden = F.gelu(torch.addmm(self.b1, x, self.w1)).view(-1, n, self.ffn_dim)
        hidden = self.dropout(hidden) * weights[:, :, None]
        return torch.addmm(weights @ self.b2, hidden.reshape(x.shape[0], -1), self.w2.flatten(0, 1))

    def _mix_grouped(self, x: Tensor, buckets: Tensor, weights: Tensor) -> Tensor:
        """Expert mixture ``[N, d]`` with the tokens grouped by bucket, each group running only
        its bucket's ``E'`` experts (in-bucket weights ``[N, E']``)."""
        e, f = self.experts_per_bucket, self.ffn_dim
        order = torch.argsort(buckets, stable=True)
        counts = torch.bincount(buckets, minlength=self.num_buckets).tolist()
        xs, ws = x[order], weights[order]
        parts, start = [], 0
        for u, count in enumerate(counts):
            if count == 0:
                continue
            cols, rows = slice(u * e * f, (u + 1) * e * f), slice(u * e, (u + 1) * e)
            xu, wu = xs[start : start + count], ws[start : start + count]
            hidden = F.gelu(torch.addmm(self.b1[cols], xu, self.w1[:, cols])).view(count, e, f)
            hidden = self.dropout(hidden) * wu[:, :, None]
            bias = wu @ self.b2[rows]
            parts.append(torch.addmm(bias, hidden.view(count, -1), self.w2[rows].flatten(0, 1)))
            start += count
        return torch.empty_like(x).index_copy(0, order, torch.cat(parts))

    def prepare(self, buckets: Tensor) -> StepPlan:
        """A :class:`StepPlan` for the buckets ``[B, T]`` of a run, built before decoding.

        Every step only needs the experts of the buckets present in the batch at that step, a
        set ``U`` (usually one or two buckets). For each distinct ``U`` of the run the shared
        FFN, ``U``'s experts and ``U``'s router (``W_qᵀ K_bᵀ``, folded) are fused into one
        first-layer matmul and one second-layer matmul, with α folded into the expert rows;
        where a step mixes buckets, each row's first-layer bias masks the other buckets' router
        logits with −inf.
        """
        if buckets.ndim != 2:
            raise ValueError(f"buckets must be [B, T], got shape {tuple(buckets.shape)}")
        e, f, nb = self.experts_per_bucket, self.ffn_dim, self.num_buckets
        d = self.w1.shape[0]
        dev = buckets.device
        scale = 1.0 / (math.sqrt(self.router_dim) * self.temperature)
        router = torch.einsum("kd,bek->dbe", self.router_query.weight, self.expert_keys) * scale
        sh = self.shared
        fc1_t, fc2_t, alpha = sh.fc1.weight.T, sh.fc2.weight.T, self.alpha
        # Views indexed by bucket: [d, bucket, E'·f], [bucket, E'·f], [bucket, E'·f, d] and
        # [bucket, E', d], the last two with α folded in.
        w1, b1 = self.w1.view(d, nb, e * f), self.b1.view(nb, e * f)
        w2, b2 = (self.w2 * alpha).view(nb, e * f, d), (self.b2 * alpha).view(nb, e, d)
        zeros = self.b1.new_zeros(nb * e)
        fused: dict[tuple[int, ...], _FusedFFN] = {}
        rows: dict[tuple[int, ...], tuple[Tensor, Tensor | None]] = {}
        steps: list[_FusedFFN] = []
        first_bias: list[Tensor] = []
        gather: list[Tensor | None] = []
        for column in buckets.detach().T.tolist():  # [T][B]
            col = tuple(column)
            key = tuple(sorted(set(col)))
            if key not in fused:
                fused[key] = _FusedFFN(
                    w1=torch.cat(
                        [fc1_t, *(w1[:, u] for u in key), *(router[:, u] for u in key)], 1
                    ),
                    b1=torch.cat([sh.fc1.bias, *(b1[u] for u in key), zeros[: len(key) * e]]),
                    w2=torch.cat([fc2_t, *(w2[u] for u in key)]),
                    b2_shared=sh.fc2.bias,
                    b2=torch.cat([b2[u] for u in key]),
                    n_hidden=(1 + len(key) * e) * f,
                )
            if col not in rows:
                fw = fused[key]
                if len(key) == 1:
                    rows[col] = (fw.b1, None)
                else:
                    # −inf on the router logits of the other buckets of U: one softmax over all
                    # of U's logits then gives each row the gates of its own bucket, else 0.
                    pos = [key.index(u) for u in col]
                    block = torch.tensor(
                        [[0.0 if p == q else -math.inf for q in pos] for p in range(len(key))],
                        dtype=fw.b1.dtype,
                        device=dev,
                    ).T.repeat_interleave(e, dim=1)
                    bias = fw.b1.expand(len(col), -1).clone()
                    bias[:, fw.n_hidden :] = block
                    rows[col] = (
                        bias,  # [B, (1+|U|E')·f + |U|E'] first-layer bias with the mask
                        torch.tensor([[p * e + j for j in range(e)] for p in pos], device=dev),
                    )
            steps.append(fused[key])
            first_bias.append(rows[col][0])
            gather.append(rows[col][1])
        return StepPlan(steps, first_bias, gather, buckets)

    def step(self, h: Tensor, plan: StepPlan, index: int) -> Tensor:
        """The layer for one token per sample, ``h [B, d]`` at step ``index``; equals
        :meth:`forward` on those tokens. The step's routing is recorded in ``plan``."""
        fw = plan.steps[index]
        b, e = h.shape[0], self.experts_per_bucket
        z = torch.addmm(plan.first_bias[index], h, fw.w1)
        mix = z[:, fw.n_hidden :].softmax(-1)  # [B, |U|E'], zero outside the row's bucket
        gather = plan.gather[index]
        row = mix if gather is None else mix.gather(1, gather)
        plan.probs.append(row)
        if self.top_k < e:
            selected = row.topk(self.top_k, dim=-1).indices
            plan.selected.append(selected)
            mix = mix * torch.zeros_like(mix).scatter_(-1, mix.topk(self.top_k).indices, 1.0)
        hidden = F.gelu(z[:, : fw.n_hidden]).view(b, -1, self.ffn_dim)
        if self.training and self.dropout.p > 0:
            hidden = self.dropout(hidden)
        if torch.is_grad_enabled():
            hidden = hidden * F.pad(mix, (1, 0), value=1.0)[:, :, None]
        else:
            hidden[:, 1:].mul_(mix[:, :, None])
        bias = torch.addmm(fw.b2_shared, mix, fw.b2)
        return torch.addmm(bias, hidden.view(b, -1), fw.w2)

    def routing(self, plan: StepPlan) -> RoutingInfo:
        """Routing of the steps decoded with ``plan``, tokens flattened over ``(B, steps)``."""
        probs = torch.stack(plan.probs, 1).flatten(0, 1)
        if plan.selected:
            selected = torch.stack(plan.selected, 1).flatten(0, 1)
        else:
            selected = torch.arange(self.top_k, device=probs.device).expand(probs.shape[0], -1)
        buckets = plan.buckets[:, : len(plan.probs)].flatten()
        return RoutingInfo(probs, buckets, selected)


@dataclass
class _FusedFFN:
    """The shared FFN, the experts of a bucket set ``U`` and their router in two matmuls."""

    w1: Tensor  # [d, (1+|U|E')·f + |U|E'] shared fc1 | U's expert fc1 | folded router of U
    b1: Tensor  # [(1+|U|E')·f + |U|E'] (zero for the router columns)
    w2: Tensor  # [(1+|U|E')·f, d] shared fc2 then α · U's expert fc2
    b2_shared: Tensor  # [d]
    b2: Tensor  # [|U|E', d] α · U's expert biases
    n_hidden: int  # (1+|U|E')·f, where the router logits start


@dataclass
class StepPlan:
    """Tensors of one decoding run for :meth:`HKVMoE.step`, and its routing so far."""

    steps: list[_FusedFFN]  # per step, the fused FFN of the buckets present at that step
    first_bias: list[Tensor]  # per step first-layer bias, [B, ·] masking other buckets if |U| > 1
    gather: list[Tensor | None]  # per step [B, E'] columns of each row's bucket (None: |U| = 1)
    buckets: Tensor  # [B, T]
    probs: list[Tensor] = field(default_factory=list)  # per decoded step [B, E'] gates
    selected: list[Tensor] = field(default_factory=list)  # per step [B, k] (top-k < E' only)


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
