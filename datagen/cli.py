"""The ``datagen`` command line: one subcommand per verb, each a thin wrapper over the library.

A verb is a pair of functions: ``_add_<verb>(subparsers)`` declares its arguments and sets
``run=_run_<verb>``; list the adder in ``VERBS``.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from schemas.errors import WarehouseSTLError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


class CliError(WarehouseSTLError):
    """A user error reported as one line on stderr with exit code 2."""


def _writable_file(path: str) -> Path:
    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise CliError(f"{out} is a directory")
    if not parent.is_dir():
        raise CliError(f"directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise CliError(f"directory {parent} is not writable")
    return out


def _add_layout(sub: argparse._SubParsersAction) -> None:
    from datagen.layouts import FAMILIES

    p = sub.add_parser("layout", help="generate one layout and write a preview PNG")
    p.add_argument("--family", required=True, choices=FAMILIES, help="layout family")
    p.add_argument("--seed", type=int, required=True, help="non-negative layout seed")
    p.add_argument("--out", required=True, help="preview PNG path")
    p.add_argument("--cameras", type=int, default=4, help="number of ceiling cameras")
    p.add_argument("--glb", default=None, help="also export the 3-D scene as GLB to this path")
    p.set_defaults(run=_run_layout)


def _run_layout(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from datagen.assets import export_glb
    from datagen.cameras import CameraRigConfig
    from datagen.layouts import LayoutConfig, generate_layout
    from datagen.render import preview_image, render_static, write_png

    if args.seed < 0:
        raise CliError(f"--seed must be non-negative, got {args.seed}")
    out = _writable_file(args.out)
    glb = _writable_file(args.glb) if args.glb else None
    cfg = replace(LayoutConfig(), cameras=CameraRigConfig(num_cameras=args.cameras))
    layout = generate_layout(args.family, args.seed, cfg)
    views = render_static(layout)
    write_png(out, preview_image(layout, views))
    if glb is not None:
        export_glb(layout, glb)
    print(f"{layout.layout_id}: {len(layout.obstacles)} obstacles, {len(views)} views -> {out}")
    return 0


def _add_build(sub: argparse._SubParsersAction) -> None:
    from datagen.build import PRESETS
    from schemas.splits import SPLIT_NAMES

    p = sub.add_parser("build", help="build (or resume) corpus splits")
    p.add_argument(
        "--split",
        default="all",
        choices=[*SPLIT_NAMES, "all"],
        help="split to build (default: all)",
    )
    p.add_argument(
        "--preset",
        default="v1",
        choices=sorted(PRESETS),
        help="episode counts per split (default: v1)",
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes per requested split (overrides the preset)",
    )
    p.add_argument("--out", default="corpus", help="corpus folder (default: ./corpus)")
    p.add_argument("--seed", type=int, default=0, help="build seed (default: 0)")
    p.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="worker processes (default: all cores)",
    )
    p.add_argument(
        "--executor",
        default="local",
        choices=["local", "ray"],
        help="run groups in local processes or on Ray (default: local)",
    )
    p.add_argument("--address", default=None, help="Ray cluster address (default: local Ray)")
    p.add_argument("--views", type=int, default=4, help="ceiling cameras (default: 4)")
    p.add_argument("--height", type=int, default=480, help="image height (default: 480)")
    p.add_argument("--width", type=int, default=720, help="image width (default: 720)")
    p.add_argument(
        "--frame-stride",
        type=int,
        default=10,
        help="log the stream with the robot every N steps (default: 10)",
    )
    p.add_argument(
        "--episodes-per-layout",
        type=int,
        default=8,
        help="consecutive episodes on one layout; ood0-ood3 draw a new layout for each such "
        "block, train/val/test cycle the blocks through the training layouts (default: 8)",
    )
    p.add_argument(
        "--train-layouts",
        type=int,
        default=None,
        metavar="N",
        help="distinct training layouts, shared by train, val and test (default: the "
        "preset's, at most one per block of train episodes)",
    )
    p.add_argument("--image-format", default="jpeg", choices=["jpeg", "png"])
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_build)


def _run_build(args: argparse.Namespace) -> int:
    from datagen.build import BuildConfig, Executor, build
    from schemas.splits import SPLIT_NAMES

    config = BuildConfig(
        out=Path(args.out),
        splits=SPLIT_NAMES if args.split == "all" else (args.split,),
        preset=args.preset,
        episodes=args.episodes,
        seed=args.seed,
        views=args.views,
        height=args.height,
        width=args.width,
        frame_stride=args.frame_stride,
        episodes_per_layout=args.episodes_per_layout,
        train_layouts=args.train_layouts,
        image_format=args.image_format,
        workers=args.workers,
        executor=Executor(args.executor),
        address=args.address,
        progress=not args.quiet,
    )
    report = build(config)
    rejected = ", ".join(f"{k} {v}" for k, v in report.rejections.most_common()) or "none"
    print(
        f"built {report.built} episode(s), {report.skipped} already complete, "
        f"{len(report.failed)} failed in {report.seconds:.1f} s "
        f"({report.episodes_per_second:.2f} episodes/s); rejected task draws: {rejected}; "
        f"manifest {report.manifest}"
    )
    for line in report.failed:
        print(f"  failed {line}", file=sys.stderr)
    return 1 if report.failed else 0


def _add_verify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("verify", help="check a corpus: files, episodes, certificates, splits")
    p.add_argument("dir", help="corpus folder")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_verify)


def _run_verify(args: argparse.Namespace) -> int:
    from datagen.verify import verify_corpus

    report = verify_corpus(args.dir, workers=args.workers, progress=not args.quiet)
    print(report.format())
    return 0 if report.ok else 1


def _add_info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="counts, bytes, robustness and path statistics")
    p.add_argument("dir", help="corpus folder")
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.set_defaults(run=_run_info)


def _run_info(args: argparse.Namespace) -> int:
    import json

    from datagen.info import corpus_info

    info = corpus_info(args.dir)
    print(json.dumps(info.to_json(), indent=2) if args.json else info.to_markdown())
    return 0


def _add_view(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="show an episode in Rerun")
    p.add_argument("episode", help="episode .mcap file")
    p.add_argument("--save", default=None, help="write an .rrd recording instead of viewing")
    p.set_defaults(run=_run_view)


def _run_view(args: argparse.Namespace) -> int:
    from datagen.view import view_episode

    if not Path(args.episode).is_file():
        raise CliError(f"no such episode file: {args.episode}")
    save = _writable_file(args.save) if args.save else None
    out = view_episode(args.episode, save=save)
    if out is not None:
        print(f"saved {out}")
    return 0


def _add_card(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("card", help="fill the statistics section of the dataset card")
    p.add_argument("dir", help="corpus folder")
    p.add_argument("--card", default="DATASET_CARD.md", help="card to update")
    p.add_argument("--recipe", default=None, help="the command that built the corpus")
    p.add_argument(
        "--set-size",
        action="store_true",
        help="also set the YAML size_categories and configs from this corpus",
    )
    p.set_defaults(run=_run_card)


def _run_card(args: argparse.Namespace) -> int:
    from datagen.card import fill_card

    path = fill_card(args.dir, args.card, args.recipe, set_size=args.set_size)
    print(f"updated {path}")
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    from datagen.export import register_cli

    register_cli(sub)


def _add_transfer(sub: argparse._SubParsersAction) -> None:
    from datagen.publish import register_cli

    register_cli(sub)


VERBS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_layout,
    _add_build,
    _add_verify,
    _add_info,
    _add_view,
    _add_card,
    _add_export,
    _add_transfer,
]


def build_parser() -> argparse.ArgumentParser:
    """The ``datagen`` parser with every verb registered."""
    parser = _Parser(prog="datagen", description="WarehouseSTL corpus generator")
    sub = parser.add_subparsers(dest="verb", required=True, parser_class=_Parser)
    for add in VERBS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else EXIT_USAGE
    from schemas.episode import CorruptEpisodeError

    try:
        return int(args.run(args))
    except (CliError, CorruptEpisodeError, ValueError, OSError, RuntimeError) as exc:
        print(f"datagen {args.verb}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
