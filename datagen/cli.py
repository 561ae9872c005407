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

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


class CliError(Exception):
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
    from datagen.layouts import LayoutConfig, generate_layout
    from datagen.render import CameraRigConfig, preview_image, render_static, write_png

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


VERBS: list[Callable[[argparse._SubParsersAction], None]] = [_add_layout]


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
    try:
        return int(args.run(args))
    except (CliError, ValueError, OSError, RuntimeError) as exc:
        print(f"datagen {args.verb}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
