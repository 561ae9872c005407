"""Angle helpers shared by the planner and its losses."""

from __future__ import annotations

import torch
from torch import Tensor


def wrap_angle_torch(angle: Tensor) -> Tensor:
    """Angles wrapped to (−π, π] (differentiable)."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


__all__ = ["wrap_angle_torch"]
