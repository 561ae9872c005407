"""``smsp predict`` and predictions files as predictors: trajectories made by any planner, scored
with exactly the criteria and tables of the built-in predictors.

The format, its reader and writer are in :mod:`schemas.predictions_file`.

The file must hold one entry for every episode evaluated (every episode of ``--split``, or the
first ``--limit`` of each) and none for an episode outside those splits;
:class:`PredictionsError` names what is missing, extra, duplicated or malformed. ``smsp
predict`` writes the predictions of any built-in predictor, so that the round trip ``smsp
predict --predictor retrieval --out p.npz`` then ``smsp eval --predictions p.npz`` reproduces
``smsp eval --predictor retrieval`` figure for figure.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from models.predictors import PREDICTORS, Predictor, make_predictor, split_episode_files
from schemas.cli import add_corpus_argument, add_quiet_argument, add_split_argument
from schemas.episode import CorruptEpisodeError, Episode, read_episode, read_metadata
from schemas.predictions_file import (
    FORMATS,
    PredictionsError,
    load_predictions,
    name_some,
    predictions_format,
    predictions_names,
    write_predictions,
)
from schemas.splits import EVAL_SPLITS, split_spec

__all__ = [
    "FORMATS",
    "PredictionsError",
    "PredictionsPredictor",
    "add_predict_parser",
    "episode_files",
    "load_predictions",
    "predict_to_file",
    "run_predict",
    "write_predictions",
]

FloatArray = NDArray[np.float64]


class PredictionsPredictor:
    """The trajectories of a predictions file, as a :class:`models.predictors.Predictor`.

    :func:`models.evaluate.evaluate` calls :meth:`check_coverage` with the episodes it is about
    to score before the first prediction, so an incomplete file fails at once.
    """

    def __init__(self, path: str | os.PathLike[str], name: str | None = None) -> None:
        self.checkpoint = str(path)  # where the trajectories came from
        self.name = name or Path(path).stem
        self.names = set(predictions_names(path))  # what the file holds, nothing decoded
        self.predictions: dict[str, FloatArray] = {}  # read by check_coverage: scored only

    def check_coverage(
        self, evaluated: Mapping[str, Sequence[Path]], in_splits: Iterable[str]
    ) -> None:
        """Refuse a file that lacks an evaluated episode, names an episode outside the
        evaluated splits or has a trajectory of another length than its episode's horizon.

        Args:
            evaluated: split → episode files to score.
            in_splits: ids of every episode of the evaluated splits (with ``--limit``, the
                episodes past it may be in the file; they are not scored).
        """
        wanted = {p.stem: p for paths in evaluated.values() for p in paths}
        missing = [i for i in wanted if i not in self.names]
        in_split_ids = set(in_splits)
        extra = [i for i in self.names if i not in in_split_ids]
        # Only the scored episodes are decoded (and checked): an entry outside them,
        # whatever it declares, costs nothing.
        self.predictions = load_predictions(self.checkpoint, set(wanted) & self.names)
        wrong = []
        for episode_id, path in wanted.items():
            poses = self.predictions.get(episode_id)
            if poses is None:
                continue
            try:
                steps = int(read_metadata(path)["horizon"]) + 1
            except (CorruptEpisodeError, KeyError, ValueError) as exc:
                raise PredictionsError(str(exc)) from None
            if poses.shape[0] != steps:
                wrong.append(f"{episode_id} (shape {poses.shape}, expected ({steps}, 3))")
        problems = []
        if missing:
            problems.append(f"{len(missing)} missing: {name_some(missing)}")
        if extra:
            problems.append(
                f"{len(extra)} not in the evaluated splits {', '.join(evaluated)}: "
                f"{name_some(extra)}"
            )
        if wrong:
            problems.append(f"{len(wrong)} malformed: {name_some(wrong)}")
        if problems:
            raise PredictionsError(f"{self.checkpoint}: {'; '.join(problems)}")

    def predict(self, episodes: Sequence[Episode], paths: Sequence[Path]) -> FloatArray:
        """The file's poses of ``episodes``, ``[B, T+1, 3]``."""
        needed = {ep.episode_id for ep in episodes} - set(self.predictions)
        if needed:
            self.predictions.update(load_predictions(self.checkpoint, needed & self.names))
        try:
            return np.stack([self.predictions[ep.episode_id] for ep in episodes])
        except KeyError as exc:
            raise PredictionsError(f"{self.checkpoint}: no prediction for {exc}") from None


def episode_files(
    data_root: str | os.PathLike[str], splits: Sequence[str], limit: int | None = None
) -> dict[str, list[Path]]:
    """The episode files :func:`models.evaluate.evaluate` scores: per split, sorted by name,
    the first ``limit`` of each."""
    root = Path(data_root)
    if not root.is_dir():
        raise PredictionsError(f"corpus folder does not exist: {root}")
    files = {}
    for split in dict.fromkeys(splits):
        try:
            split_spec(split)
        except ValueError as exc:
            raise PredictionsError(str(exc)) from None
        files[split] = split_episode_files(root, split)[:limit]
        if not files[split]:
            raise PredictionsError(f"no episode files (*.mcap) in {root / split}")
    return files


def predict_to_file(
    predictor: Predictor,
    data_root: str | os.PathLike[str],
    out: str | os.PathLike[str],
    splits: Sequence[str] = EVAL_SPLITS,
    *,
    limit: int | None = None,
    batch_size: int = 8,
    progress: bool = False,
) -> Path:
    """Write ``predictor``'s trajectories for the episodes that :func:`models.evaluate.evaluate`
    would score (the same splits and ``limit``) as a predictions file at ``out``."""
    files = episode_files(data_root, splits, limit)
    bar = None
    if progress:
        bar = tqdm(total=sum(map(len, files.values())), desc="predict", unit="ep", file=sys.stderr)
    predictions: dict[str, FloatArray] = {}
    try:
        for paths in files.values():
            for start in range(0, len(paths), batch_size):
                chunk = paths[start : start + batch_size]
                episodes = [read_episode(p, stream=False) for p in chunk]
                # Episodes of one call share a horizon, as the evaluator's batches do.
                i = 0
                while i < len(episodes):
                    j = i + 1
                    while j < len(episodes) and episodes[j].horizon == episodes[i].horizon:
                        j += 1
                    preds = np.asarray(predictor.predict(episodes[i:j], chunk[i:j]), np.float64)
                    for ep, poses in zip(episodes[i:j], preds, strict=True):
                        predictions[ep.episode_id] = poses
                    i = j
                if bar is not None:
                    bar.update(len(chunk))
    finally:
        if bar is not None:
            bar.close()
    return write_predictions(out, predictions)


# -- command line ------------------------------------------------------------------------------


def add_predict_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``smsp predict``."""
    p = subparsers.add_parser(
        "predict", help="write a predictor's trajectories as a predictions file for smsp eval"
    )
    add_corpus_argument(
        p, dest="data", aliases=("--data",), help="corpus folder (CORPUS/<split>/*.mcap)"
    )
    p.add_argument("--out", required=True, help="predictions file to write (.npz or .parquet)")
    p.add_argument(
        "--predictor",
        choices=PREDICTORS,
        default="model",
        help="a checkpoint, the expert, standing still, or retrieval (CORPUS/train)",
    )
    p.add_argument("--checkpoint", default=None, help="checkpoint of the model predictor")
    add_split_argument(
        p,
        default=",".join(EVAL_SPLITS),
        corpus="data",
        help="splits to predict: a comma list, repeatable, or all (the corpus's)",
    )
    p.add_argument(
        "--limit", type=int, default=None, help="first N episodes of each split (default: all)"
    )
    p.add_argument("--device", default="cpu", help="model predictor device: cpu, cuda, cuda:N")
    p.add_argument("--batch-size", type=int, default=8, help="episodes per prediction batch")
    add_quiet_argument(p)
    p.set_defaults(run=run_predict)
    return p


def run_predict(args: argparse.Namespace) -> int:
    """Write a predictor's trajectories as a predictions file for ``smsp eval``."""
    out = Path(args.out)
    predictions_format(out)
    if args.limit is not None and args.limit < 1:
        raise PredictionsError(f"--limit must be a positive integer, got {args.limit}")
    if args.batch_size < 1:
        raise PredictionsError(f"--batch-size must be a positive integer, got {args.batch_size}")
    predictor = make_predictor(args.predictor, args.checkpoint, args.device, data_root=args.data)
    splits = args.splits
    path = predict_to_file(
        predictor,
        args.data,
        out,
        splits,
        limit=args.limit,
        batch_size=args.batch_size,
        progress=not args.quiet,
    )
    count = len(load_predictions(path))
    print(f"wrote {count} {predictor.name} trajectories of {', '.join(splits)} to {path}")
    return 0
