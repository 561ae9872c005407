"""A checkpoint of ``smsp train``'s layout without torch: what the corpus tests ship."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path


def fake_checkpoint(
    path: Path,
    model_name: str = "smsp",
    *,
    step: int = 40,
    best: tuple[float, float] = (-62.5, 1.25),
    select_by: str = "success",
    config: str = "cpu",
) -> Path:
    """A checkpoint laid out as ``torch.save`` lays one out (a zip archive holding
    ``<name>/data.pkl``), of plain values only, so that no torch is needed."""
    state = {
        "format": 2,
        "model_name": model_name,
        "config": {"name": config, "train": {"select_by": select_by}},
        "step": step,
        "best": list(best),
        "best_step": step,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("best/data.pkl", pickle.dumps(state, protocol=2))
        archive.writestr("best/data/0", b"\0" * 64)
    return path
