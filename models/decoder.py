"""Autoregressive causal trajectory decoder with KV caching (paper §V-B).

Step ``t`` (index ``i = t − 1``) reads the query ``E_frame(ỹ_{t−1}) + E_time(t) + E_pos(t)``,
attends causally to the earlier steps and across to the memory ``M0``, and runs a dense FFN
or, in the last ``L_moe`` blocks, the STL-structured :class:`~models.moe.HKVMoE`.

With ``ModelConfig.decoding="parallel"`` the same blocks read ``E_frame(p0) + E_time(t) +
E_pos(t)`` for every step and attend to all steps (no causal mask): the whole plan in one pass.

For inference :class:`DecoderCache` keeps each block's self-attention keys/values in
preallocated buffers and projects the memory to cross-attention keys/values once, so a step
costs one token's work instead of re-encoding the whole memory and prefix.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.config import ModelConfig
from models.encoders import sinusoidal_1d
from models.moe import DenseFFN, HKVMoE, RoutingInfo, StepPlan


class Attention(nn.Module):
    """Multi-head attention whose key/value projection can be computed and cached apart."""

    def __init__(self, d_model: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.h = num_heads
        self.dh = d_model // num_heads
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def keys_values(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``x [B, N, d]`` → keys, values ``[B, h, N, dh]``."""
        k, v = self.kv(x).view(x.shape[0], x.shape[1], 2, self.h, self.dh).unbind(2)
        return k.transpose(1, 2), v.transpose(1, 2)

    def attend(
        self,
        x: Tensor,
        k: Tensor,
        v: Tensor,
        mask: Tensor | None = None,
        causal: bool = False,
    ) -> Tensor:
        """Queries from ``x [B, n, d]`` over keys/values ``[B, h, N, dh]``; ``mask`` True = keep."""
        b, n, d = x.shape
        q = self.q(x).view(b, n, self.h, self.dh).transpose(1, 2)
        out = F.scaled_dot_product_attention(
            q,
            k,
            v,
            attn_mask=mask,
            dropout_p=self.dropout if self.training else 0.0,
            is_causal=causal,
        )
        return self.out(out.transpose(1, 2).reshape(b, n, d))


class DecoderBlock(nn.Module):
    """Pre-norm block: causal self-attention, memory cross-attention, dense or MoE FFN."""

    def __init__(self, cfg: ModelConfig, moe: bool) -> None:
        super().__init__()
        d = cfg.d_model
        self.norm_self = nn.LayerNorm(d)
        self.self_attn = Attention(d, cfg.num_heads, cfg.dropout)
        self.norm_cross = nn.LayerNorm(d)
        self.cross_attn = Attention(d, cfg.num_heads, cfg.dropout)
        self.norm_ffn = nn.LayerNorm(d)
        self.ffn: nn.Module
        if moe:
            self.ffn = HKVMoE(
                d,
                cfg.ffn_dim,
                cfg.num_buckets,
                cfg.experts_per_bucket,
                cfg.top_k,
                cfg.router_dim,
                cfg.router_temperature,
                cfg.alpha_mode,
                cfg.alpha_init,
                cfg.dropout,
            )
        else:
            self.ffn = DenseFFN(d, cfg.ffn_dim, cfg.dropout)
        self.is_moe = moe
        self.drop = nn.Dropout(cfg.dropout)

    def _ffn(self, x: Tensor, buckets: Tensor) -> tuple[Tensor, RoutingInfo | None]:
        h = self.norm_ffn(x)
        if self.is_moe:
            out, info = self.ffn(h, buckets)
            return x + self.drop(out), info
        return x + self.drop(self.ffn(h)), None

    def forward(
        self,
        x: Tensor,
        mem_kv: tuple[Tensor, Tensor],
        mem_mask: Tensor,
        buckets: Tensor,
        causal: bool = True,
    ) -> tuple[Tensor, RoutingInfo | None]:
        """All steps at once: ``x [B, n, d]``, ``buckets [B, n]``."""
        hs = self.norm_self(x)
        k, v = self.self_attn.keys_values(hs)
        x = x + self.drop(self.self_attn.attend(hs, k, v, causal=causal))
        x = x + self.drop(self.cross_attn.attend(self.norm_cross(x), *mem_kv, mask=mem_mask))
        return self._ffn(x, buckets)

    def step(self, x: Tensor, cache: _BlockCache, mem_mask: Tensor | None, index: int) -> Tensor:
        """One step ``x [B, 1, d]`` at position ``index``, appending to the self-attention cache.

        ``mem_mask`` is the additive ``[B, 1, 1, M]`` float mask of the memory (None: no padding).
        """
        hs = self.norm_self(x)
        k, v = self.self_attn.keys_values(hs)
        if cache.inplace:
            cache.k[:, :, index : index + 1] = k
            cache.v[:, :, index : index + 1] = v
        else:  # under autograd the earlier keys must stay untouched: grow by concatenation
            cache.k = torch.cat([cache.k[:, :, :index], k], dim=2)
            cache.v = torch.cat([cache.v[:, :, :index], v], dim=2)
        k_all, v_all = cache.k[:, :, : index + 1], cache.v[:, :, : index + 1]
        drop = self.training and self.drop.p > 0
        out = self.self_attn.attend(hs, k_all, v_all)
        x = x + (self.drop(out) if drop else out)
        out = self.cross_attn.attend(self.norm_cross(x), cache.mem_k, cache.mem_v, mask=mem_mask)
        x = x + (self.drop(out) if drop else out)
        h = self.norm_ffn(x)[:, 0]
        out = self.ffn.step(h, cache.plan, index) if cache.plan is not None else self.ffn.step(h)
        return x + (self.drop(out) if drop else out)[:, None]


@dataclass
class _BlockCache:
    k: Tensor  # [B, h, T, dh] self-attention keys, filled up to the current step
    v: Tensor  # [B, h, T, dh] self-attention values
    mem_k: Tensor  # [B, h, M, dh] cross-attention keys of the memory (computed once)
    mem_v: Tensor  # [B, h, M, dh]
    inplace: bool  # preallocated buffers written in place (no autograd), else grown
    plan: StepPlan | None = None  # fused one-token MoE tensors and routing (MoE blocks)


@dataclass
class DecoderCache:
    """Per-block caches of one decoding run and the number of steps decoded so far."""

    blocks: list[_BlockCache]
    mem_mask: Tensor | None  # [B, 1, 1, M] additive: 0 for real memory tokens, −inf for padding
    length: int = 0


class TrajectoryDecoder(nn.Module):
    """Causal decoder over frame tokens with cross-attention to the memory ``M0``."""

    def __init__(self, cfg: ModelConfig, use_moe: bool) -> None:
        super().__init__()
        d = cfg.d_model
        self.horizon = cfg.horizon
        self.frame = nn.Sequential(nn.Linear(4, d), nn.GELU(), nn.Linear(d, d))
        self.time = nn.Embedding(cfg.horizon, d)
        self.register_buffer("pos", sinusoidal_1d(torch.arange(cfg.horizon), d), persistent=False)
        first_moe = cfg.decoder_layers - (cfg.moe_layers if use_moe else 0)
        self.blocks = nn.ModuleList(
            DecoderBlock(cfg, moe=i >= first_moe) for i in range(cfg.decoder_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.num_heads = cfg.num_heads
        self.causal = cfg.decoding == "autoregressive"  # parallel plans attend to every step

    def embed(self, frames: Tensor, start: int) -> Tensor:
        """Frame features ``[B, n, 4]`` of steps ``start..start+n−1`` → queries ``[B, n, d]``."""
        n = frames.shape[1]
        return (
            self.frame(frames) + self.time.weight[start : start + n] + self.pos[start : start + n]
        )

    @staticmethod
    def _mask(mem_mask: Tensor) -> Tensor:
        return mem_mask[:, None, None, :]

    def forward(
        self, x: Tensor, memory: Tensor, mem_mask: Tensor, buckets: Tensor
    ) -> tuple[Tensor, list[RoutingInfo]]:
        """Teacher-forced pass over all ``n`` query tokens ``x [B, n, d]`` → ``[B, n, d]``."""
        mask = self._mask(mem_mask)
        infos = []
        for block in self.blocks:
            kv = block.cross_attn.keys_values(memory)
            x, info = block(x, kv, mask, buckets[:, : x.shape[1]], causal=self.causal)
            if info is not None:
                infos.append(info)
        return self.norm(x), infos

    def init_cache(self, memory: Tensor, mem_mask: Tensor, buckets: Tensor) -> DecoderCache:
        """Project the memory for every block once, allocate the self-attention buffers and
        prepare the MoE blocks for the run's buckets ``[B, T]``."""
        b = memory.shape[0]
        dh = memory.shape[-1] // self.num_heads
        inplace = not torch.is_grad_enabled()
        blocks = []
        for block in self.blocks:
            mk, mv = block.cross_attn.keys_values(memory)
            buf = memory.new_zeros(b, self.num_heads, self.horizon if inplace else 0, dh)
            plan = block.ffn.prepare(buckets) if block.is_moe else None
            blocks.append(_BlockCache(buf, buf.clone(), mk, mv, inplace, plan))
        # An additive float mask spares attention a conversion at every step; None if unpadded.
        mask = None
        if not bool(mem_mask.all()):
            mask = torch.zeros(mem_mask.shape, dtype=memory.dtype, device=memory.device)
            mask = self._mask(mask.masked_fill(~mem_mask, float("-inf")))
        return DecoderCache(blocks, mask, 0)

    def step(self, x: Tensor, cache: DecoderCache) -> Tensor:
        """Decode the next step from its query token ``x [B, 1, d]``."""
        index = cache.length
        if index >= self.horizon:
            raise ValueError(f"cache is full: {self.horizon} steps already decoded")
        for block, bc in zip(self.blocks, cache.blocks, strict=True):
            x = block.step(x, bc, cache.mem_mask, index)
        cache.length = index + 1
        return self.norm(x)

    def routing(self, cache: DecoderCache) -> list[RoutingInfo]:
        """Routing of the steps decoded so far, one record per MoE block, tokens flattened
        over ``(B, steps)``."""
        return [
            block.ffn.routing(bc.plan)
            for block, bc in zip(self.blocks, cache.blocks, strict=True)
            if bc.plan is not None
        ]
