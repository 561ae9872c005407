"""The retrieval-residual planner's input: the retrieved expert path of every batch item.

The retrieval floor (:class:`models.predictors.RetrievalPredictor`) replays the expert of the
nearest training episode. A model with ``ModelConfig.retrieval_residual`` reads that path
(each step's query is fed the retrieved pose of its step) and outputs a zero-initialised
correction of it, so it starts exactly at the floor and has only to learn what retrieval
gets wrong: the zones of this episode, its windows, the racks between.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from models.predictors import RetrievalPredictor
from models.smsp import RETRIEVED_KEY


def attach_retrieved(
    batch: Mapping[str, Any], index: RetrievalPredictor, leave_out: bool = False
) -> dict[str, Any]:
    """The batch with :data:`RETRIEVED_KEY` added.

    Args:
        batch: a collated batch (``loaders.collate.collate_episodes``).
        index: the retrieval index, built on the training split.
        leave_out: skip each item's own episode (items from the split the index holds).

    Returns:
        A new dict; the paths sit on the device of ``batch["start_pose"]``.
    """
    found = index.retrieved_paths(batch, leave_out)
    retrieved = torch.from_numpy(found.astype(np.float32))
    return {**batch, RETRIEVED_KEY: retrieved.to(batch["start_pose"].device)}


__all__ = ["RETRIEVED_KEY", "attach_retrieved"]
