"""Checkpoint files of S-MSP runs: written atomically, read without running code.

A checkpoint is a dict of plain tensors and JSON-able values (``format``, ``model_name``,
``config``, ``model`` and, in ``last.pt``, the optimiser, scheduler and RNG states), loaded
with ``torch.load(weights_only=True)``. The evaluator and rollouts load models from here
without importing the trainer.
"""

from __future__ import annotations

import hashlib
import io
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from models.config import RunConfig
from models.smsp import SMSP, build_model
from schemas.errors import WarehouseSTLError
from schemas.manifest import write_atomic

#: Version of the checkpoint layout; files of another version are refused.
CHECKPOINT_FORMAT = 2


class CheckpointError(WarehouseSTLError, RuntimeError):
    """A checkpoint that is missing, unreadable or of another format."""


#: The key of the content digest every checkpoint carries (:func:`state_digest`).
DIGEST_KEY = "sha256"


def state_digest(state: Mapping[str, Any]) -> str:
    """SHA-256 of a checkpoint's content, :data:`DIGEST_KEY` left out: every tensor's dtype,
    shape and bytes and every other value's ``repr``, keys in sorted order."""
    digest = hashlib.sha256()

    def feed(value: Any) -> None:
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            digest.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(value, Mapping):
            digest.update(b"{")
            for key in sorted(value, key=repr):
                digest.update(repr(key).encode())
                feed(value[key])
            digest.update(b"}")
        elif isinstance(value, (list, tuple)):
            digest.update(b"[")
            for item in value:
                feed(item)
            digest.update(b"]")
        else:
            digest.update(repr(value).encode())

    feed({k: v for k, v in state.items() if k != DIGEST_KEY})
    return digest.hexdigest()


def save_checkpoint(path: str | os.PathLike[str], state: Mapping[str, Any]) -> None:
    """Write a checkpoint with its content digest (:func:`state_digest`): serialised in
    memory, then written to a temporary file in the same folder, synced and renamed into
    place (the folder synced): a crash or a full disk leaves the previous checkpoint or the
    new one, whole, and a full disk is a :class:`OSError` ``ENOSPC``, not torch's error about
    a broken zip writer."""
    content = {**dict(state), DIGEST_KEY: state_digest(state)}
    buffer = io.BytesIO()
    torch.save(content, buffer)
    write_atomic(path, buffer.getbuffer())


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
    stored = state.get(DIGEST_KEY)
    if stored is not None and stored != state_digest(state):
        raise CheckpointError(
            f"{path} is damaged: its content differs from the digest it was saved with"
        )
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
    "DIGEST_KEY",
    "CheckpointError",
    "load_checkpoint",
    "load_model",
    "save_checkpoint",
    "state_digest",
]
