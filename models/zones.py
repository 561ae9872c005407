"""The task zones as the planners see them: a table per name, bound to the formula's tokens.

A formula names zones (``F[10,20](A)``); the map says where they are. Without help a decoder
step must find the zone token that carries the same name as a formula token (two hops of
attention through two unrelated embedding tables). Here each structural token instead
carries the geometry of the zones it speaks about:

- :func:`zone_table` turns an item's zones into one row per zone *name* (:data:`ZONE_NAMES`):
  arena-normalised corners ``(x0, y0, x1, y1)``, a circle flag, and whether the zone exists;
- :func:`token_zone_weights` says which names each preorder token refers to: an atom its own
  zone, a temporal operator the atoms beneath it (averaged), ``and``/``or`` nothing;
- :class:`ZoneHead` predicts the same table from the image latents (the image models have no
  map), supervised by the episode's zones through :func:`zone_loss`, so the image models bind
  the formula to the zones they see;
- :func:`predicted_regions` turns a predicted table back into :class:`schemas.geometry.Region`
  objects, for choosing among candidate paths by exact robustness.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.readout import LatentReadout
from schemas.geometry import Region
from schemas.stl import StlToken

#: Zone names with a row of their own; any other name shares the last row.
ZONE_NAMES: tuple[str, ...] = ("A", "B", "C", "D")
#: Rows of a zone table: the named zones and one shared row for any other name.
NUM_ZONE_ROWS = len(ZONE_NAMES) + 1
#: Features of one zone row: normalised corners x0, y0, x1, y1 and a circle flag.
ZONE_FEATURES = 5


def zone_index(name: str) -> int:
    """Row of zone ``name`` in a zone table."""
    return ZONE_NAMES.index(name) if name in ZONE_NAMES else len(ZONE_NAMES)


def _normalised_corners(bounds: Sequence[float], arena: Sequence[float]) -> list[float]:
    cx, cy = (arena[0] + arena[2]) / 2, (arena[1] + arena[3]) / 2
    hx, hy = (arena[2] - arena[0]) / 2, (arena[3] - arena[1]) / 2
    x0, y0, x1, y1 = bounds
    return [(x0 - cx) / hx, (y0 - cy) / hy, (x1 - cx) / hx, (y1 - cy) / hy]


def zone_table(regions: Sequence[Sequence[Region]], arena: Tensor) -> tuple[Tensor, Tensor]:
    """One row per zone name for each item: ``[B, Z, 5]`` features and ``[B, Z]`` presence.

    Args:
        regions: each item's zones.
        arena: ``[B, 4]`` arena rectangles ``(x_min, y_min, x_max, y_max)``.

    Returns:
        The table (corners in [-1, 1] of the arena, circle flag; zero rows for absent names)
        and a bool mask of the names each item has.
    """
    box = arena.detach().double().cpu().tolist()
    feats = torch.zeros(len(regions), NUM_ZONE_ROWS, ZONE_FEATURES, dtype=torch.float64)
    present = torch.zeros(len(regions), NUM_ZONE_ROWS, dtype=torch.bool)
    for i, item in enumerate(regions):
        for region in item:
            row = zone_index(region.name)
            corners = _normalised_corners(region.bounds, box[i])
            feats[i, row] = torch.tensor([*corners, float(region.radius > 0)], dtype=torch.float64)
            present[i, row] = True
    return feats.to(device=arena.device, dtype=arena.dtype), present.to(arena.device)


def token_zone_weights(tokens: Sequence[Sequence[StlToken]], length: int) -> Tensor:
    """Which zone rows each preorder token refers to: ``[B, length, Z]``, rows summing to 1
    for atoms and temporal operators over atoms, 0 for ``and``/``or`` and padding."""
    out = torch.zeros(len(tokens), length, NUM_ZONE_ROWS)
    for i, item in enumerate(tokens):
        for j, tok in enumerate(item[:length]):
            if tok.op == "atom":
                out[i, j, zone_index(tok.region)] = 1.0
            elif tok.op in ("F", "G"):
                # The subtree of a preorder token runs until the depth falls back to its own.
                end = j + 1
                while end < len(item) and item[end].depth > tok.depth:
                    end += 1
                atoms = [t for t in item[j + 1 : end] if t.op == "atom"]
                for atom in atoms:
                    out[i, j, zone_index(atom.region)] += 1.0 / len(atoms)
    return out


def bound_zone_features(tokens: Sequence[Sequence[StlToken]], length: int, table: Tensor) -> Tensor:
    """The zone features each preorder token carries: ``[B, length, 6]``, the
    :func:`token_zone_weights`-weighted rows of ``table [B, Z, 5]`` and, last, 1 where the
    token refers to a zone at all."""
    weights = token_zone_weights(tokens, length).to(device=table.device, dtype=table.dtype)
    feats = weights @ table
    return torch.cat([feats, (weights.sum(-1, keepdim=True) > 0).to(table.dtype)], dim=-1)


class ZoneHead(nn.Module):
    """Predicts the zone table from image latents ``[B, N, d]``: one learned query per zone
    row attends to the latents, then an MLP gives corners (tanh, in [-1, 1]) and a circle
    logit."""

    def __init__(self, d_model: int, num_heads: int) -> None:
        super().__init__()
        self.readout = LatentReadout(d_model, num_heads, NUM_ZONE_ROWS, ZONE_FEATURES)

    def forward(self, latents: Tensor) -> Tensor:
        """Raw predictions ``[B, Z, 5]``: corners in [-1, 1] and a circle logit."""
        raw = self.readout(latents)
        return torch.cat([torch.tanh(raw[..., :4]), raw[..., 4:5]], dim=-1)


def as_features(prediction: Tensor) -> Tensor:
    """A predicted table in the features of :func:`zone_table` (circle logit → probability)."""
    return torch.cat([prediction[..., :4], torch.sigmoid(prediction[..., 4:5])], dim=-1)


def zone_loss(prediction: Tensor, regions: Sequence[Sequence[Region]], arena: Tensor) -> Tensor:
    """Mean squared corner error plus circle cross-entropy over the zones each item has."""
    target, present = zone_table(regions, arena)
    if not bool(present.any()):
        return prediction.sum() * 0.0
    weight = present.to(prediction.dtype)
    corners = ((prediction[..., :4] - target[..., :4]) ** 2).mean(-1)
    circle = F.binary_cross_entropy_with_logits(
        prediction[..., 4], target[..., 4], reduction="none"
    )
    return ((corners + 0.1 * circle) * weight).sum() / weight.sum()


def zone_error_m(prediction: Tensor, regions: Sequence[Sequence[Region]], arena: Tensor) -> Tensor:
    """Mean distance in metres between predicted and true zone centres, over existing zones."""
    target, present = zone_table(regions, arena)
    half = (arena[:, 2:] - arena[:, :2])[:, None] / 2  # [B, 1, 2]
    centre = (prediction[..., 0:2] + prediction[..., 2:4]) / 2 * half
    true = (target[..., 0:2] + target[..., 2:4]) / 2 * half
    dist = torch.linalg.vector_norm(centre - true, dim=-1)
    return dist[present].mean() if bool(present.any()) else dist.new_zeros(())


def predicted_regions(
    prediction: Tensor, names: Sequence[Sequence[str]], arena: Tensor
) -> list[list[Region]]:
    """Regions of a predicted table for the zone names each item's formula uses.

    A zone predicted as a circle becomes a circle inscribed in its box, any other a rectangle;
    degenerate boxes are widened to 1 cm so every region is valid.
    """
    pred = prediction.detach().double().cpu()
    box = arena.detach().double().cpu()
    out: list[list[Region]] = []
    for i, item in enumerate(names):
        centre = (box[i, :2] + box[i, 2:]) / 2
        half = (box[i, 2:] - box[i, :2]) / 2
        regions = []
        for name in item:
            row = pred[i, zone_index(name)]
            lo = centre + torch.minimum(row[0:2], row[2:4]) * half
            hi = centre + torch.maximum(row[0:2], row[2:4]) * half
            size = torch.clamp(hi - lo, min=0.01)
            mid = ((lo + hi) / 2).tolist()
            if float(row[4]) > 0:
                regions.append(Region.circle(name, tuple(mid), float(size.min()) / 2))
            else:
                regions.append(Region.rect(name, tuple(mid), tuple(size.tolist())))
        out.append(regions)
    return out


__all__ = [
    "NUM_ZONE_ROWS",
    "ZONE_FEATURES",
    "ZONE_NAMES",
    "ZoneHead",
    "as_features",
    "bound_zone_features",
    "predicted_regions",
    "token_zone_weights",
    "zone_error_m",
    "zone_index",
    "zone_loss",
    "zone_table",
]
