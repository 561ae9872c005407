"""Where the robot's centre may go, as the image models predict it from the views.

An image model is handed no map, yet choosing among its candidate paths needs one. The
:class:`OccupancyHead` predicts a coarse ``G × G`` grid over the arena whose cells say whether
a robot centred there would touch a rack or a wall (the configuration space of the footprint
disc), supervised by the episode's own obstacles (:func:`models.losses.occupancy_target`, the
``occ`` term of the loss). At inference
:func:`path_occupancy` reads the predicted grid along a path's swept points.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.losses import occupancy_target, swept_points
from models.readout import LatentReadout


class OccupancyHead(nn.Module):
    """Image latents ``[B, N, d]`` → occupancy logits ``[B, G, G]``: one learned query per
    ``2 × 2`` block of cells attends to the latents and an MLP gives the block's 4 logits."""

    def __init__(self, d_model: int, num_heads: int, grid: int) -> None:
        super().__init__()
        if grid % 2:
            raise ValueError(f"occupancy grid must be even, got {grid}")
        self.grid = grid
        self.readout = LatentReadout(d_model, num_heads, (grid // 2) ** 2, 4)

    def forward(self, latents: Tensor) -> Tensor:
        """Logits ``[B, G, G]`` (rows along y, as :func:`models.losses.occupancy_target`)."""
        b, half = latents.shape[0], self.grid // 2
        logits = self.readout(latents).view(b, half, half, 2, 2)  # block row/col, sub row/col
        return logits.permute(0, 1, 3, 2, 4).reshape(b, self.grid, self.grid)


def path_occupancy(
    logits: Tensor, paths: Tensor, start: Tensor, arena: Tensor, samples: int = 8
) -> Tensor:
    """Largest predicted occupancy ``[B, K]`` along each of ``paths [B, K, T, 3]`` (swept at
    ``samples`` points per segment, read bilinearly from the grid)."""
    b, k, t = paths.shape[:3]
    prob = torch.sigmoid(logits)[:, None]  # [B, 1, G, G]
    start_k = start.repeat_interleave(k, dim=0)
    pts = swept_points(paths.reshape(b * k, t, 3), start_k, samples).reshape(b, k * t * samples, 2)
    lo, size = arena[:, None, :2], (arena[:, 2:] - arena[:, :2])[:, None]
    unit = (pts - lo) / size * 2 - 1  # grid_sample's [-1, 1], x then y
    read = F.grid_sample(prob, unit[:, None], align_corners=False, padding_mode="border")
    return read.view(b, k, t * samples).amax(-1)


def occupancy_error(logits: Tensor, batch: Mapping[str, Any]) -> Tensor:
    """Fraction of cells the thresholded prediction gets wrong."""
    target = occupancy_target(batch, logits.shape[-1])
    return ((logits > 0).to(target.dtype) != target).to(target.dtype).mean()


__all__ = [
    "OccupancyHead",
    "occupancy_error",
    "path_occupancy",
]
