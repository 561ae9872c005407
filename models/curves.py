"""Learning curves of training runs: free-running validation success against optimiser steps."""

from __future__ import annotations

import csv
import os
from collections.abc import Mapping
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from models.train import SCORE_FIELDS
from schemas.manifest import write_atomic_with


def validation_curve(run_dir: str | os.PathLike[str]) -> dict[str, list[tuple[int, float]]]:
    """``{rate: [(step, percent), ...]}`` of a run's validation rows in ``metrics.csv``.

    Rows of ``val`` are used when the run had a val split, else its free-running rows on
    training episodes (``train_free``).
    """
    path = Path(run_dir) / "metrics.csv"
    if not path.is_file():
        raise FileNotFoundError(f"no metrics.csv in {run_dir}")
    with path.open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["split"] in ("val", "train_free")]
    splits = {r["split"] for r in rows}
    split = "val" if "val" in splits else "train_free"
    rows = [r for r in rows if r["split"] == split and r.get("success", "") != ""]
    return {key: [(int(r["step"]), float(r[key])) for r in rows] for key in SCORE_FIELDS}


def plot_learning_curves(
    runs: Mapping[str, str | os.PathLike[str]], out: str | os.PathLike[str]
) -> Path:
    """One PNG: validation success (solid) and STL-met rate (dashed) against steps per run.

    Args:
        runs: label → run folder (with ``metrics.csv``); runs without one are skipped.
        out: the PNG to write (atomically).

    Returns:
        The written path.
    """
    fig = Figure(figsize=(7, 4))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for label, run_dir in runs.items():
        try:
            curve = validation_curve(run_dir)
        except FileNotFoundError:
            continue
        if not curve["success"]:
            continue
        steps, success = zip(*curve["success"], strict=True)
        (line,) = ax.plot(steps, success, marker="o", markersize=3, label=f"{label}: success")
        _, stl_ok = zip(*curve["stl_ok"], strict=True)
        ax.plot(steps, stl_ok, linestyle="--", color=line.get_color(), label=f"{label}: STL met")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("validation rate, free-running (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out = Path(out)
    write_atomic_with(out, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    return out


__all__ = ["plot_learning_curves", "validation_curve"]
