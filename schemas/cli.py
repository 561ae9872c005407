"""What every command line of the project shares: help format, ``--quiet``, error reporting.

A verb of a CLI is a pair of functions: ``add_<verb>_parser(subparsers)`` declares its
parser and sets ``run=run_<verb>`` with ``set_defaults``; ``run_<verb>(args)`` is a thin
entry point over the library that returns the exit code. :func:`run_command` runs it and
turns the errors a user causes into one line on stderr.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable
from typing import Any

from schemas.errors import DiskFullError, WarehouseSTLError, is_disk_full

__all__ = [
    "EXIT_BROKEN_PIPE",
    "EXIT_ERROR",
    "EXIT_INTERRUPTED",
    "MAX_MESSAGE_CHARS",
    "USER_ERRORS",
    "ArgumentParser",
    "HelpFormatter",
    "add_quiet_argument",
    "one_line",
    "run_command",
]

#: Exit code of a refused input or a failed command (argparse's usage errors use it too).
EXIT_ERROR = 2
#: Exit code after Ctrl-C (128 + SIGINT), as shells report it.
EXIT_INTERRUPTED = 130
#: Exit code when the reader of the output went away (128 + SIGPIPE): ``datagen info | head``.
EXIT_BROKEN_PIPE = 141

#: Errors reported in one line: the project's own, and the OS errors that name a path the
#: user gave (missing, not permitted, a folder for a file or the other way round).
USER_ERRORS: tuple[type[BaseException], ...] = (
    WarehouseSTLError,
    FileNotFoundError,
    FileExistsError,
    PermissionError,
    IsADirectoryError,
    NotADirectoryError,
)

_EXCEPTION_PREFIX = re.compile(r"^(?:[A-Za-z_]\w*\.)*[A-Za-z_]\w*(?:Error|Exception): ")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Help that appends ``(default: ...)`` to each option with a default, keeping the
    description's line breaks.

    Flags (``store_true``) and options whose default is ``None`` print no default: their
    help says what happens without them.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or isinstance(action, argparse._StoreConstAction):
            return action.help
        return super()._get_help_string(action)


class ArgumentParser(argparse.ArgumentParser):
    """An argument parser whose help is formatted by :class:`HelpFormatter`; pass it as
    ``parser_class`` to ``add_subparsers`` so that each verb's help is too."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def add_quiet_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--quiet`` (no progress bar) to ``parser``; sets ``args.quiet``.

    ``--no-progress``, its former name, is still accepted and not listed in the help.
    """
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--no-progress", dest="quiet", action="store_true", help=argparse.SUPPRESS)


#: The longest message :func:`one_line` prints before it cuts it short.
MAX_MESSAGE_CHARS = 600


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line.

    An error re-raised from a worker process holds the worker's traceback: the error is the
    last line that names an exception, printed without the exception's class name. Any
    other message of several lines (a library's error quoted after the file it concerns) is
    joined into one, so that its first line, which says what failed, is kept.
    """
    text = "".join(c if c.isprintable() or c in "\n\t" else "?" for c in str(exc)).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        return type(exc).__name__
    if len(lines) == 1:
        line = lines[0]
    elif "Traceback (most recent call last):" in text:
        named = [ln for ln in lines if _EXCEPTION_PREFIX.match(ln)]
        line = _EXCEPTION_PREFIX.sub("", named[-1] if named else lines[-1])
    else:
        line = " ".join(lines)
    if len(line) > MAX_MESSAGE_CHARS:
        line = line[: MAX_MESSAGE_CHARS - 1].rstrip() + "…"
    return line


def _disk_full_message(exc: BaseException) -> str:
    if isinstance(exc, DiskFullError):
        return one_line(exc)
    name = getattr(exc, "filename", None)
    where = f"{name}: " if name else ""
    return (
        f"{where}no space left on the device (or in the quota) written to; free some space "
        f"there or write elsewhere ({one_line(exc)})"
    )


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that the flush at exit finds no closed pipe to complain
    about."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # no file descriptor (a captured stream)
        pass


def run_command(
    prog: str,
    run: Callable[[argparse.Namespace], int],
    args: argparse.Namespace,
    *,
    user_errors: Callable[[BaseException], bool] | None = None,
) -> int:
    """``run(args)``, with the errors a user causes printed as ``PROG: error: ...``.

    Returns ``run``'s exit code, :data:`EXIT_ERROR` after a project error
    (:class:`~schemas.errors.WarehouseSTLError`) or an OS error on a user's path, and
    :data:`EXIT_INTERRUPTED` after Ctrl-C (with the interrupt's message when it has one,
    such as what a build keeps), and :data:`EXIT_BROKEN_PIPE`, quietly, when the output's
    reader has gone (``| head``); a full disk or quota (``ENOSPC``, ``EDQUOT``, whatever
    library met it) is a user error too. Any other exception is a bug and propagates with its
    traceback, unless ``user_errors`` (a further test) accepts it.
    """
    try:
        code = int(run(args))
        sys.stdout.flush()  # a closed pipe shows here, not at exit
        return code
    except KeyboardInterrupt as exc:
        print(f"{prog}: {one_line(exc) if str(exc) else 'interrupted'}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except Exception as exc:
        if is_disk_full(exc):
            print(f"{prog}: error: {_disk_full_message(exc)}", file=sys.stderr)
            return EXIT_ERROR
        if not isinstance(exc, USER_ERRORS) and not (user_errors and user_errors(exc)):
            raise
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR
