"""The ``datagen`` command line: one subcommand per verb, each a thin wrapper over the library.

Its verbs, listed in :func:`verbs`, are made as :mod:`schemas.cli` describes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from datagen.build import PRESETS, BuildConfig, BuildError, Executor, build
from datagen.cameras import CameraRigConfig
from datagen.episode_figure import add_render_parser
from datagen.extras import GEN_MODULES, VERIFY_MODULES, require_extra
from datagen.release.card import fill_card
from datagen.release.checkpoints import add_models_parser
from datagen.release.export import add_export_parser
from datagen.release.info import corpus_info
from datagen.release.publish import add_download_parser, add_publish_parser
from datagen.release.verify import verify_corpus
from datagen.rerun_view import view_episode
from schemas.cli import (
    add_connect_argument,
    add_corpus_argument,
    add_quiet_argument,
    add_split_argument,
    build_command_parser,
    main_with,
)
from schemas.errors import WarehouseSTLError
from schemas.splits import FAMILIES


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


def add_layout_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``datagen layout``."""

    p = sub.add_parser("layout", help="generate one layout and write a preview PNG")
    p.add_argument("--family", required=True, choices=FAMILIES, help="layout family")
    p.add_argument("--seed", type=int, required=True, help="non-negative layout seed")
    p.add_argument("--out", required=True, help="preview PNG path")
    p.add_argument("--cameras", type=int, default=4, help="number of ceiling cameras")
    p.add_argument("--glb", default=None, help="also export the 3-D scene as GLB to this path")
    p.set_defaults(run=run_layout)
    return p


def run_layout(args: argparse.Namespace) -> int:
    """Write a layout's preview PNG (and GLB)."""
    require_extra("gen", GEN_MODULES, "generating a layout")
    # These need the [gen] extra (cv2, trimesh, pybullet): the parser loads without them.
    from datagen.assets import export_glb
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


def add_build_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``datagen build``."""

    p = sub.add_parser("build", help="build (or resume) corpus splits")
    add_split_argument(p, default="all", help="splits to build: a comma list, repeatable, or all")
    p.add_argument(
        "--preset",
        default="v1",
        choices=sorted(PRESETS),
        help="episode counts per split",
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes per requested split (overrides the preset)",
    )
    p.add_argument("--out", default="corpus", metavar="CORPUS", help="corpus folder to write")
    p.add_argument("--seed", type=int, default=0, help="build seed")
    p.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="worker processes",
    )
    p.add_argument(
        "--executor",
        default="local",
        choices=["local", "ray"],
        help="run groups in local processes or on Ray",
    )
    p.add_argument("--address", default=None, help="Ray cluster address (default: local Ray)")
    p.add_argument("--views", type=int, default=4, help="ceiling cameras")
    p.add_argument("--height", type=int, default=480, help="image height")
    p.add_argument("--width", type=int, default=720, help="image width")
    p.add_argument(
        "--frame-stride",
        type=int,
        default=10,
        help="log the stream with the robot every N steps",
    )
    p.add_argument(
        "--episodes-per-layout",
        type=int,
        default=8,
        help="consecutive episodes on one layout; ood0-ood3 draw a new layout for each such "
        "block, train/val/test cycle the blocks through the training layouts",
    )
    p.add_argument(
        "--train-layouts",
        type=int,
        default=None,
        metavar="N",
        help="distinct training layouts, shared by train, val and test (default: the "
        "preset's, at most one per block of train episodes)",
    )
    p.add_argument(
        "--image-format", default="jpeg", choices=["jpeg", "png"], help="compressed images"
    )
    p.add_argument(
        "--no-render",
        dest="render",
        action="store_false",
        help="geometry-only: the same layouts, tasks, experts and camera calibrations as a "
        "rendered build of the seed, but no images (the state track; no pybullet needed)",
    )
    p.add_argument("--yes", action="store_true", help="start a full v1 build without asking")
    add_quiet_argument(p)
    p.set_defaults(run=run_build)
    return p


def run_build(args: argparse.Namespace) -> int:
    """Build the requested splits; exit 1 when an episode failed."""
    needed = GEN_MODULES if args.render else tuple(m for m in GEN_MODULES if m != "pybullet")
    require_extra("gen", needed, "building a corpus")

    config = BuildConfig(
        out=Path(args.out),
        splits=tuple(args.splits),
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
        render=args.render,
        workers=args.workers,
        executor=Executor(args.executor),
        address=args.address,
        progress=not args.quiet,
    )
    report = build(config, before_start=_build_announcer(args))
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


def _build_announcer(args: argparse.Namespace) -> Callable[[Any], None]:
    """The ``before_start`` of ``datagen build``: print the plan and its estimate; on a
    terminal, have a full ``v1`` build (the default) confirmed unless ``--yes``."""

    def announce(plan: Any) -> None:
        ask = (
            plan.config.preset == "v1"
            and plan.config.episodes is None
            and plan.to_build > 0
            and not args.yes
            and sys.stdin.isatty()
        )
        if args.quiet and not ask:
            return
        print(plan.line(), file=sys.stderr, flush=True)
        if not ask:
            return
        sys.stderr.write("start this build? [y/N] (--yes skips this question) ")
        sys.stderr.flush()
        answer = sys.stdin.readline()
        if answer.strip().lower() not in ("y", "yes"):
            raise BuildError(
                "nothing built; a smaller build: --preset mini or cpu, or --episodes N"
            )

    return announce


def add_verify_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``datagen verify``."""
    p = sub.add_parser("verify", help="check a corpus: files, episodes, certificates, splits")
    add_corpus_argument(p, dest="dir")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes")
    p.add_argument(
        "--fix",
        action="store_true",
        help="first delete the files the manifest does not list (temporary files of an "
        "interrupted write, stale shards, copies, odd names), then verify",
    )
    p.add_argument(
        "--files-only",
        action="store_true",
        help="check the files against the manifest only (sizes, SHA-256, nothing missing or "
        "unlisted, the export's shards), decoding no episode; needs no [gen] extra",
    )
    add_quiet_argument(p)
    p.set_defaults(run=run_verify)
    return p


def run_verify(args: argparse.Namespace) -> int:
    """Print the verification report; exit 1 when the corpus has a problem."""

    if not args.files_only:
        require_extra(
            "gen", VERIFY_MODULES, "checking the episodes", "check the files only: --files-only"
        )
    report = verify_corpus(
        args.dir,
        workers=args.workers,
        progress=not args.quiet,
        fix=args.fix,
        files_only=args.files_only,
    )
    print(report.format())
    return 0 if report.ok else 1


def add_info_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``datagen info``."""
    p = sub.add_parser("info", help="counts, bytes, robustness and path statistics")
    add_corpus_argument(p, dest="dir")
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.set_defaults(run=run_info)
    return p


def run_info(args: argparse.Namespace) -> int:
    """Print the corpus statistics."""

    info = corpus_info(args.dir)
    print(json.dumps(info.to_json(), indent=2) if args.json else info.to_markdown())
    return 0


def add_view_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``datagen view``."""
    p = sub.add_parser("view", help="show an episode in Rerun")
    p.add_argument("episode", help="episode .mcap file")
    p.add_argument("--save", default=None, help="write an .rrd recording instead of viewing")
    add_connect_argument(p)
    p.set_defaults(run=run_view)
    return p


def run_view(args: argparse.Namespace) -> int:
    """Show an episode in Rerun, or save its recording."""

    if not Path(args.episode).is_file():
        raise CliError(f"no such episode file: {args.episode}")
    save = _writable_file(args.save) if args.save else None
    out = view_episode(args.episode, save=save, connect=args.connect)
    if out is not None:
        print(f"saved {out}")
    return 0


def add_card_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``datagen card``."""
    p = sub.add_parser("card", help="fill the statistics section of the dataset card")
    add_corpus_argument(p, dest="dir")
    p.add_argument("--card", default="DATASET_CARD.md", help="card to update")
    p.add_argument("--recipe", default=None, help="the command that built the corpus")
    p.add_argument(
        "--set-size",
        action="store_true",
        help="also set the YAML size_categories and configs from this corpus",
    )
    p.set_defaults(run=run_card)
    return p


def run_card(args: argparse.Namespace) -> int:
    """Fill the dataset card from a corpus."""

    path = fill_card(args.dir, args.card, args.recipe, set_size=args.set_size)
    print(f"updated {path}")
    return 0


def verbs() -> list[Callable[[argparse._SubParsersAction], argparse.ArgumentParser]]:
    """The adders of every verb, in the order of ``datagen --help``."""

    return [
        add_layout_parser,
        add_build_parser,
        add_verify_parser,
        add_info_parser,
        add_view_parser,
        add_render_parser,
        add_card_parser,
        add_export_parser,
        add_models_parser,
        add_publish_parser,
        add_download_parser,
    ]


def build_parser() -> argparse.ArgumentParser:
    """The ``datagen`` parser with every verb registered."""
    return build_command_parser("datagen", "WarehouseSTL corpus generator", verbs())


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    return main_with(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
