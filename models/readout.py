"""Learned queries that read a fixed set of outputs off the image latents (the aux heads)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class LatentReadout(nn.Module):
    """``queries`` learned query tokens attend once to latents ``[B, N, d]``; an MLP turns each
    into ``outputs`` values → ``[B, queries, outputs]``."""

    def __init__(self, d_model: int, num_heads: int, queries: int, outputs: int) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(queries, d_model) * 0.02)
        self.norm = nn.LayerNorm(d_model)
        self.attn = nn.MultiheadAttention(d_model, num_heads, batch_first=True)
        self.out = nn.Sequential(
            nn.LayerNorm(d_model),
            nn.Linear(d_model, d_model),
            nn.GELU(),
            nn.Linear(d_model, outputs),
        )

    def forward(self, latents: Tensor) -> Tensor:
        q = self.queries.expand(latents.shape[0], -1, -1)
        kv = self.norm(latents)
        return self.out(q + self.attn(q, kv, kv, need_weights=False)[0])


__all__ = ["LatentReadout"]
