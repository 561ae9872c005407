"""The ``smsp`` command line: ``smsp train ...`` (one sub-command per verb).

Its verbs, listed in :func:`verbs`, are made as :mod:`schemas.cli` describes.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from loaders.item_cache import DEFAULT_MAX_BYTES
from models.config import DECODINGS, ENCODERS, PRESETS, get_config, parse_settings
from models.evaluate import EvalError, evaluate
from models.predict import PredictionsPredictor, add_predict_parser
from models.predictors import PREDICTORS, Predictor, make_predictor
from models.report import check_out_folder, results_markdown, write_results
from models.rollout import add_rollout_parser
from models.smsp import MODEL_NAMES
from models.train import train
from models.tsp import TspConfig
from schemas.cli import (
    VerbAdder,
    add_corpus_argument,
    add_quiet_argument,
    add_split_argument,
    build_command_parser,
    main_with,
)
from schemas.splits import EVAL_SPLITS


def _preset_default(section: str, name: str) -> str:
    """``(default: from --config: tiny X, paper Y)``: the value each preset gives a config
    field that an option overrides (one value when the presets agree)."""

    def text(value: object) -> str:
        if isinstance(value, tuple):
            return "x".join(map(str, value))
        return str(value)

    values = {
        preset: text(getattr(getattr(make(), section), name)) for preset, make in PRESETS.items()
    }
    if len(set(values.values())) == 1:
        return f"(default: {next(iter(values.values()))}, from --config)"
    shown = ", ".join(f"{preset} {value}" for preset, value in values.items())
    return f"(default: from --config: {shown})"


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``smsp train``."""
    p = subparsers.add_parser("train", help="train S-MSP or the baseline on a corpus")
    p.add_argument("--model", choices=MODEL_NAMES, default="smsp", help="S-MSP or the baseline")
    add_corpus_argument(
        p, dest="data", aliases=("--data",), help="corpus folder (with train/ and optional val/)"
    )
    p.add_argument("--config", choices=sorted(PRESETS), default="tiny", help="preset")
    p.add_argument("--out", default=None, help="run folder (default: runs/<model>-<config>)")

    def preset(section: str, name: str, help: str) -> str:
        return f"{help} {_preset_default(section, name)}"

    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        metavar="N",
        help=preset("train", "max_steps", "stop after N optimiser steps (0: --epochs decide)"),
    )
    p.add_argument(
        "--epochs", type=int, default=None, help=preset("train", "epochs", "epochs of the schedule")
    )
    p.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help=preset("train", "batch_size", "episodes per step per process"),
    )
    p.add_argument(
        "--lr", type=float, default=None, help=preset("train", "lr", "base learning rate")
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help=preset("train", "seed", "seed of init, shuffling, sampling"),
    )
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument(
        "--num-workers",
        type=int,
        default=None,
        help=preset("train", "num_workers", "DataLoader workers"),
    )
    p.add_argument(
        "--cache-items",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep the episodes' items in memory after their first read (at most "
        f"{DEFAULT_MAX_BYTES >> 30} GiB per split and process): later epochs read no file",
    )
    p.add_argument(
        "--resume", action="store_true", help="continue from RUN_DIR/checkpoints/last.pt"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="start over in a run folder that holds a run (its checkpoints and metrics go)",
    )
    p.add_argument(
        "--gamma",
        type=float,
        default=None,
        help=preset("loss", "gamma", "margin γ of the STL hinge"),
    )
    p.add_argument(
        "--stl-k",
        type=float,
        default=None,
        help=preset("loss", "stl_k", "smooth robustness sharpness k"),
    )
    p.add_argument(
        "--image-size",
        type=_image_size,
        default=None,
        metavar="HxW",
        help=preset("model", "image_size", "views resized to HxW"),
    )
    p.add_argument(
        "--encoder",
        choices=ENCODERS,
        default=None,
        help=preset(
            "model",
            "encoder",
            "images, or geometry: obstacles and zones as tokens, a diagnostic bound",
        ),
    )
    p.add_argument(
        "--decoding",
        choices=DECODINGS,
        default=None,
        help=preset(
            "model",
            "decoding",
            "parallel (all steps at once from the start pose, 6 candidate paths) or "
            "autoregressive (each step fed the previous pose; one path of bounded deltas "
            "unless --set says otherwise)",
        ),
    )
    p.add_argument(
        "--set",
        dest="settings",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override any config field, e.g. --set model.candidates=1 (repeatable)",
    )
    add_quiet_argument(p)
    p.add_argument(
        "--skip-unreadable",
        action="store_true",
        help="train without episodes that cannot be read (counted), instead of stopping",
    )
    p.set_defaults(run=run_train)
    return p


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 96x144, got {text!r}") from None
    return h, w


def run_train(args: argparse.Namespace) -> int:
    """Train S-MSP or the baseline on a corpus."""
    cfg = get_config(args.config)
    overrides = {
        "max_steps": args.max_steps,
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "seed": args.seed,
        "num_workers": args.num_workers,
    }
    model = {"image_size": args.image_size, "encoder": args.encoder, "decoding": args.decoding}
    loss = {"gamma": args.gamma, "stl_k": args.stl_k}
    sections = {
        "train": {k: v for k, v in overrides.items() if v is not None},
        "loss": {k: v for k, v in loss.items() if v is not None},
        "model": {k: v for k, v in model.items() if v is not None},
    }
    for section, values in parse_settings(cfg, args.settings).items():
        sections[section].update(values)
    if sections["model"].get("decoding") == "autoregressive":
        # The step-by-step decoder predicts one bounded delta per step and one path.
        sections["model"].setdefault("head", "bounded")
        sections["model"].setdefault("candidates", 1)
    cfg = cfg.replace(**sections)
    result = train(
        args.data,
        model_name=args.model,
        config=cfg,
        run_dir=args.out,
        device=args.device,
        resume=args.resume,
        overwrite=args.overwrite,
        progress=not args.quiet,
        skip_unreadable=args.skip_unreadable,
        cache_items=args.cache_items,
    )
    unit = " %" if result.selected_on.endswith("success") else ""
    skipped = f"; skipped {result.skipped} unreadable episode(s)" if result.skipped else ""
    print(
        f"trained {args.model} for {result.step} steps: last loss {result.last_loss:.4f}; "
        f"best.pt from step {result.best_step} ({result.selected_on} "
        f"{result.best_metric:.4g}{unit}); checkpoints in {result.run_dir / 'checkpoints'}"
        f"{skipped}"
    )
    return 0


def add_eval_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``smsp eval``."""
    p = subparsers.add_parser(
        "eval", help="success rates per split and subset (the paper's Table I)"
    )
    p.add_argument("--checkpoint", default=None, help="checkpoint of the model predictor")
    add_corpus_argument(
        p, dest="data", aliases=("--data",), help="corpus folder (CORPUS/<split>/*.mcap)"
    )
    add_split_argument(
        p,
        default=",".join(EVAL_SPLITS),
        corpus="data",
        help="splits to evaluate: a comma list, repeatable, or all (the corpus's)",
    )
    p.add_argument("--tsp", action="store_true", help="also score TSP-repaired trajectories")
    p.add_argument(
        "--out", default=None, help="folder for results.md/.csv/.json (default: print only)"
    )
    p.add_argument(
        "--predictor",
        choices=PREDICTORS,
        default=None,
        help="what to score: a checkpoint (the default), the expert, standing still, or "
        "retrieval of the nearest training expert (CORPUS/train)",
    )
    p.add_argument(
        "--predictions",
        default=None,
        metavar="FILE",
        help="score the trajectories of a predictions file (.npz or .parquet, see "
        "docs/format.md#predictions-files) instead of a predictor",
    )
    p.add_argument(
        "--name", default=None, help="method name in the tables (default: the predictor's)"
    )
    p.add_argument(
        "--limit", type=int, default=None, help="first N episodes of each split (default: all)"
    )
    p.add_argument("--device", default="cpu", help="model predictor device: cpu, cuda, cuda:N")
    p.add_argument("--batch-size", type=int, default=8, help="episodes per prediction batch")
    p.add_argument("--seed", type=int, default=0, help="seed of the TSP samplers")
    add_quiet_argument(p)
    p.set_defaults(run=run_eval)
    return p


def _eval_predictor(args: argparse.Namespace) -> Predictor:
    """The predictor ``smsp eval`` scores: a predictions file, or one made by name."""
    predictions = getattr(args, "predictions", None)
    name = getattr(args, "name", None)
    if predictions is not None:
        if args.predictor is not None or args.checkpoint is not None:
            raise EvalError("--predictions scores a file: give no --predictor or --checkpoint")
        return PredictionsPredictor(predictions, name=name)
    predictor = make_predictor(
        args.predictor or "model", args.checkpoint, args.device, data_root=args.data
    )
    if name:
        predictor.name = name
    return predictor


def run_eval(args: argparse.Namespace) -> int:
    """Score a predictor on the evaluation splits (the paper's Table I)."""
    if args.limit is not None and args.limit < 1:
        raise EvalError(f"--limit must be a positive integer, got {args.limit}")
    if args.out is not None:
        check_out_folder(args.out)
    predictor = _eval_predictor(args)
    result = evaluate(
        predictor,
        args.data,
        splits=args.splits,
        tsp=TspConfig() if args.tsp else None,
        limit=args.limit,
        progress=not args.quiet,
        batch_size=args.batch_size,
        seed=args.seed,
    )
    print(results_markdown(result), end="")
    if args.out is not None:
        written = write_results(result, args.out)
        print(f"wrote {', '.join(str(p) for p in written.values())}")
    return 0


def verbs() -> list[VerbAdder]:
    """The adders of every verb, in the order of ``smsp --help``."""
    return [add_train_parser, add_eval_parser, add_predict_parser, add_rollout_parser]


def build_parser() -> argparse.ArgumentParser:
    """The ``smsp`` parser with every verb registered."""
    return build_command_parser("smsp", "S-MSP planner tools", verbs())


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``smsp`` console script."""
    # A DataLoader worker's CorruptEpisodeError reaches run_command as a CorruptEpisodeError
    # (it is constructible from the worker's message), so it is a user error like any other.
    return main_with(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
