"""Checkpoint files of S-MSP runs: written atomically, read without running code.

A checkpoint is a dict of plain tensors and JSON-able values (``format``, ``model_name``,
``config``, ``model`` and, in ``last.pt``, the optimiser, scheduler and RNG states), loaded
with ``torch.load(weights_only=True)``. The evaluator and rollouts load models from here
without importing the trainer.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from models.config import RunConfig
from models.smsp import SMSP, build_model
from schemas.errors import WarehouseSTLError
from schemas.manifest import write_atomic_with

#: Version of the checkpoint layout; files of another version are refused.
CHECKPOINT_FORMAT = 2


class CheckpointError(WarehouseSTLError, RuntimeError):
    """A checkpoint that is missing, unreadable or of another format."""


def save_checkpoint(path: str | os.PathLike[str], state: Mapping[str, Any]) -> None:
    """``torch.save`` to a temporary file in the same folder, synced, then renamed into place
    (and the folder synced): a crash leaves the previous checkpoint or the new one, whole."""
    write_atomic_with(path, lambda tmp: torch.save(dict(state), tmp))


def load_checkpoint(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """A checkpoint dict, loaded with ``weights_only=True`` (it cannot run code)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # unpickling errors of many kinds
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a format-{CHECKPOINT_FORMAT} S-MSP checkpoint")
    return state


def load_model(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> SMSP:
    """The model stored in a checkpoint, in eval mode."""
    state = load_checkpoint(path, device)
    cfg = RunConfig.from_dict(state["config"])
    model = build_model(state["model_name"], cfg.model, seed=None)
    model.load_state_dict(state["model"])
    return model.to(device).eval()


__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "load_checkpoint",
    "load_model",
    "save_checkpoint",
]
