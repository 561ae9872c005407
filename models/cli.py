"""The ``smsp`` command line: ``smsp train ...`` (one sub-command per verb).

A verb is a pair (``add_arguments(parser)``, ``run(args) -> int``) registered in
:data:`VERBS`; adding one is a few lines.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from models.config import DECODINGS, ENCODERS, PRESETS, get_config
from models.smsp import MODEL_NAMES

Verb = tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]


def _add_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", choices=MODEL_NAMES, default="smsp", help="S-MSP or the baseline")
    p.add_argument("--data", required=True, help="corpus folder (with train/ and optional val/)")
    p.add_argument("--config", choices=sorted(PRESETS), default="tiny", help="preset")
    p.add_argument("--out", default=None, help="run folder (default runs/<model>-<config>)")
    p.add_argument("--max-steps", type=int, default=None, help="stop after N optimiser steps")
    p.add_argument("--epochs", type=int, default=None, help="epochs of the schedule")
    p.add_argument("--batch-size", type=int, default=None, help="episodes per step per process")
    p.add_argument("--lr", type=float, default=None, help="base learning rate")
    p.add_argument("--seed", type=int, default=None, help="seed of init, shuffling, sampling")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--num-workers", type=int, default=None, help="DataLoader workers")
    p.add_argument(
        "--resume", action="store_true", help="continue from RUN_DIR/checkpoints/last.pt"
    )
    p.add_argument("--gamma", type=float, default=None, help="margin γ of the STL hinge")
    p.add_argument("--stl-k", type=float, default=None, help="smooth robustness sharpness k")
    p.add_argument("--image-size", type=_image_size, default=None, help="views resized to HxW")
    p.add_argument(
        "--encoder",
        choices=ENCODERS,
        default=None,
        help="images (default), or geometry: obstacles and zones as tokens, a diagnostic bound",
    )
    p.add_argument(
        "--decoding",
        choices=DECODINGS,
        default=None,
        help="autoregressive (the paper's: each step fed the previous pose) or parallel "
        "(all steps at once from the start pose)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--skip-unreadable",
        action="store_true",
        help="train without episodes that cannot be read (counted), instead of stopping",
    )


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 96x144, got {text!r}") from None
    return h, w


def _run_train(args: argparse.Namespace) -> int:
    """Train S-MSP or the baseline on a corpus."""
    from models.train import train

    cfg = get_config(args.config)
    overrides = {
        "max_steps": args.max_steps,
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "seed": args.seed,
        "num_workers": args.num_workers,
    }
    cfg = cfg.replace(train={k: v for k, v in overrides.items() if v is not None})
    loss = {"gamma": args.gamma, "stl_k": args.stl_k}
    cfg = cfg.replace(loss={k: v for k, v in loss.items() if v is not None})
    if args.image_size is not None:
        cfg = cfg.replace(model={"image_size": args.image_size})
    if args.encoder is not None:
        cfg = cfg.replace(model={"encoder": args.encoder})
    if args.decoding is not None:
        cfg = cfg.replace(model={"decoding": args.decoding})
    result = train(
        args.data,
        model_name=args.model,
        config=cfg,
        run_dir=args.out,
        device=args.device,
        resume=args.resume,
        progress=not args.no_progress,
        skip_unreadable=args.skip_unreadable,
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


def _add_eval(p: argparse.ArgumentParser) -> None:
    from models.evaluate import add_eval_arguments

    add_eval_arguments(p)


def _run_eval(args: argparse.Namespace) -> int:
    """Success rates per split and subset (the paper's Table I)."""
    from models.evaluate import run_eval

    return run_eval(args)


def _add_rollout(p: argparse.ArgumentParser) -> None:
    from models.rollout import add_rollout_arguments

    add_rollout_arguments(p)


def _run_rollout(args: argparse.Namespace) -> int:
    """One episode's expert, prediction and TSP repair in Rerun."""
    from models.rollout import run_rollout

    return run_rollout(args)


def _add_predict(p: argparse.ArgumentParser) -> None:
    from models.predictions import add_predict_arguments

    add_predict_arguments(p)


def _run_predict(args: argparse.Namespace) -> int:
    """Write a predictor's trajectories as a predictions file for smsp eval --predictions."""
    from models.predictions import run_predict

    return run_predict(args)


VERBS: list[Verb] = [
    ("train", _add_train, _run_train),
    ("eval", _add_eval, _run_eval),
    ("predict", _add_predict, _run_predict),
    ("rollout", _add_rollout, _run_rollout),
]


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``smsp`` console script."""
    parser = argparse.ArgumentParser(prog="smsp", description="S-MSP planner tools")
    sub = parser.add_subparsers(dest="verb", required=True)
    runners = {}
    for name, add, run in VERBS:
        add(sub.add_parser(name, help=(run.__doc__ or name).strip().splitlines()[0]))
        runners[name] = run
    args = parser.parse_args(argv)
    from models.checkpoint import CheckpointError
    from models.train import TrainingError
    from schemas.episode import CorruptEpisodeError

    try:
        return runners[args.verb](args)
    except (TrainingError, CheckpointError, CorruptEpisodeError, ValueError, OSError) as exc:
        print(f"smsp {args.verb}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        if "CorruptEpisodeError" not in str(exc):
            raise
        # A DataLoader worker's error comes back as a RuntimeError holding its traceback,
        # whose last line is the error itself.
        print(f"smsp {args.verb}: error: {_one_line(exc)}", file=sys.stderr)
        return 2


def _one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line: its last line when it holds a traceback."""
    lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
    if len(lines) <= 1:
        return lines[0] if lines else type(exc).__name__
    return lines[-1].removeprefix("schemas.episode.CorruptEpisodeError: ")


if __name__ == "__main__":
    sys.exit(main())
