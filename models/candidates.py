"""Choosing one of a planner's K candidate paths with the exact monitors.

Around either end of a rack row there are two good routes; a single regressed path averages
them and drives through the rack. A planner with ``K`` candidates keeps them apart (each is
trained winner-takes-all), and at inference one is chosen here by the same exact checks that
score it (:func:`models.scoring.batch_certificates`): against the map the model is given
(encoder ``geometry``), or, for the image models, against the zones their head predicts from
the views, and the occupancy grid their other head predicts (or no obstacles at all).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from models.losses import parsed_formula
from models.occupancy import path_occupancy
from models.scoring import batch_certificates
from models.zones import predicted_regions
from schemas.certify import Certificate


def _rank(cert: Certificate) -> tuple[float, ...]:
    """Larger is better: success, then STL met, collision-free, feasible, then margins."""
    return (
        float(cert.success),
        float(cert.stl_ok),
        float(cert.collision_free),
        float(cert.feasible),
        min(cert.robustness, 1e6),
        min(cert.min_clearance, 1e6),
    )


def choose_candidates(
    candidates: Tensor,
    batch: Mapping[str, Any],
    zones: Tensor | None = None,
    occupancy: Tensor | None = None,
) -> Tensor:
    """Index ``[B]`` of the best candidate of each item.

    Args:
        candidates: ``[B, K, T, 3]`` candidate paths (poses t = 1..T).
        batch: the collated batch they were planned for.
        zones: ``[B, Z, 5]`` zone table the model predicted (image models), or None to rank
            against the batch's own map.
        occupancy: ``[B, G, G]`` occupancy logits the model predicted (image models): a
            candidate's clearance is then judged on them (free where every swept point reads
            below 0.5), as the image models know no obstacles otherwise.

    Returns:
        ``int64 [B]`` indices into ``K``; ties keep the lower index.
    """
    b, k = candidates.shape[:2]
    view: dict[str, Any] = dict(batch)
    if zones is not None:
        horizon = int(batch["horizon"])
        names = [parsed_formula(t, horizon).regions for t in batch["formula"]]
        view["regions"] = predicted_regions(zones, names, batch["arena"])
        view["obstacle_mask"] = torch.zeros_like(batch["obstacle_mask"])
    blocked = None
    if zones is not None and occupancy is not None:
        blocked = path_occupancy(occupancy, candidates, batch["start_pose"], batch["arena"])
    ranks = [[(0.0,)] * k for _ in range(b)]
    for c in range(k):
        for i, cert in enumerate(batch_certificates(candidates[:, c], view)):
            if blocked is not None:
                free = float(blocked[i, c]) < 0.5
                cert = dataclasses.replace(
                    cert, collision_free=free, min_clearance=-float(blocked[i, c])
                )
            ranks[i][c] = _rank(cert)
    best = [max(range(k), key=lambda c, r=row: (r[c], -c)) for row in ranks]
    return torch.tensor(best, dtype=torch.long, device=candidates.device)


__all__ = ["choose_candidates"]
