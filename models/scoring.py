"""Exact scores of predicted trajectories straight from a collated batch.

The trainer selects checkpoints by free-running success, so it needs the same exact checks
as the evaluator (:func:`schemas.certify.certify`: exact STL robustness, swept footprint,
kinematic limits) without reading the episode files again. :func:`batch_certificates` rebuilds
each item's task from the batch tensors of :mod:`loaders.collate`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from torch import Tensor

from models.losses import parsed_formula
from schemas.certify import Certificate, certify
from schemas.geometry import Arena, Obstacle


def _obstacles(polygons: np.ndarray, obstacle_mask: np.ndarray, vertex_mask: np.ndarray):
    return [
        Obstacle("obstacle", tuple(map(tuple, polygons[o][vertex_mask[o]])), 1.0)
        for o in np.flatnonzero(obstacle_mask)
    ]


def batch_certificates(trajectory: Tensor, batch: Mapping[str, Any]) -> list[Certificate]:
    """Certificates of predictions ``trajectory [B, T, 3]`` (poses t = 1..T) for each item.

    Args:
        trajectory: predicted poses, as the models return them (the start pose excluded).
        batch: the collated batch the predictions were made for.

    Returns:
        One :class:`schemas.certify.Certificate` per item; its ``success`` is the paper's
        success criterion, exactly as ``smsp eval`` scores it.
    """
    pred = trajectory.detach().double().cpu().numpy()
    start = batch["start_pose"].detach().double().cpu().numpy()
    arena = batch["arena"].detach().double().cpu().numpy()
    limits = batch["limits"].detach().double().cpu().numpy()
    polys = batch["obstacles"].detach().double().cpu().numpy()
    omask = batch["obstacle_mask"].cpu().numpy()
    vmask = batch["vertex_mask"].cpu().numpy()
    horizon = int(batch["horizon"])
    out = []
    for i in range(pred.shape[0]):
        poses = np.concatenate([start[i][None], pred[i]], axis=0)
        if not np.all(np.isfinite(poses)):
            out.append(Certificate(-np.inf, -np.inf, np.inf, np.inf, False, False, False))
            continue
        x0, y0, x1, y1 = arena[i].tolist()
        out.append(
            certify(
                poses,
                parsed_formula(batch["formula"][i], horizon),
                batch["regions"][i],
                _obstacles(polys[i], omask[i], vmask[i]),
                Arena(x0, x1, y0, y1),
                d_max=float(limits[i, 0]),
                dpsi_max=float(limits[i, 1]),
                robot_radius=float(limits[i, 2]),
            )
        )
    return out


__all__ = ["batch_certificates"]
