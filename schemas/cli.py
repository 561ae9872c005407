"""What every command line of the project shares: help format, ``--quiet``, ``--version``,
the grammar of a corpus and of its splits, error reporting, and the skeleton of a CLI of verbs
(``datagen``, ``smsp``).

A verb of a CLI is a pair of functions: ``add_<verb>_parser(subparsers)`` declares its
parser and sets ``run=run_<verb>`` with ``set_defaults``; ``run_<verb>(args)`` is a thin
entry point over the library that returns the exit code. The CLI module lists the adders in
its ``verbs()``; :func:`build_command_parser` makes the CLI's parser from them, and
:func:`main_with` parses a command line and runs its verb with :func:`run_command`, which
turns the errors a user causes into one line on stderr.

Every verb that reads a corpus takes it as the positional ``CORPUS``
(:func:`add_corpus_argument`); every verb that takes splits takes them as ``--split``
(:func:`add_split_argument`): a comma list, repeatable, or ``all``. An argument error prints
the verb's usage and one line ``PROG: error: ...``, and exits with :data:`EXIT_ERROR`.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from schemas import __version__
from schemas.errors import DiskFullError, WarehouseSTLError, is_disk_full
from schemas.manifest import MANIFEST_NAME, ManifestError, load_manifest
from schemas.splits import SPLIT_NAMES

__all__ = [
    "ALL_SPLITS",
    "EXIT_BROKEN_PIPE",
    "EXIT_ERROR",
    "EXIT_INTERRUPTED",
    "MAX_MESSAGE_CHARS",
    "USER_ERRORS",
    "VerbAdder",
    "ArgumentParser",
    "HelpFormatter",
    "SplitListAction",
    "add_connect_argument",
    "add_corpus_argument",
    "add_quiet_argument",
    "add_split_argument",
    "add_version_argument",
    "build_command_parser",
    "corpus_splits",
    "main_with",
    "one_line",
    "package_version",
    "parse_split_list",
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

    Flags (``store_true``), repeatable options that start empty, and options whose default
    is ``None`` print no default: their help says what happens without them.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if (
            action.default is None
            or isinstance(action, argparse._StoreConstAction)
            or (isinstance(action.default, list | tuple) and not action.default)
        ):
            return action.help
        return super()._get_help_string(action)


#: Checks run on a parser's namespace once it is parsed: ``check(parser, namespace)``.
_PostParseCheck = Callable[[argparse.ArgumentParser, argparse.Namespace], None]


class ArgumentParser(argparse.ArgumentParser):
    """An argument parser whose help is formatted by :class:`HelpFormatter`; pass it as
    ``parser_class`` to ``add_subparsers`` so that each verb's help is too.

    An argument error prints the usage and one line ``PROG: error: MESSAGE`` on stderr and
    exits with :data:`EXIT_ERROR`. The arguments of :func:`add_corpus_argument` and
    :func:`add_split_argument` are checked once the whole command line is parsed.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        self._post_parse_checks: list[_PostParseCheck] = []
        self._corpus_aliases: tuple[str, ...] = ()

    def add_check(self, check: _PostParseCheck) -> None:
        """Run ``check(parser, namespace)`` once a command line is parsed; it calls
        ``parser.error`` for a usage error."""
        self._post_parse_checks.append(check)

    def error(self, message: str) -> None:  # type: ignore[override]
        """Print the usage and ``PROG: error: MESSAGE`` (one line); exit :data:`EXIT_ERROR`."""
        self.print_usage(sys.stderr)
        self.exit(EXIT_ERROR, f"{self.prog}: error: {one_line(Exception(message))}\n")

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        """Parse ``args``; ``--data X`` (the corpus's former option) counts as ``X``."""
        argv = list(sys.argv[1:] if args is None else args)
        if self._corpus_aliases:
            argv = _corpus_alias_as_positional(argv, self._corpus_aliases)
        parsed, extras = super().parse_known_args(argv, namespace)
        for check in self._post_parse_checks:
            check(self, parsed)
        return parsed, extras


def _corpus_alias_as_positional(argv: list[str], aliases: tuple[str, ...]) -> list[str]:
    """``argv`` with each ``ALIAS VALUE`` or ``ALIAS=VALUE`` (before any ``--``) replaced by
    ``VALUE``, so that the value is read as the positional corpus."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--":
            out.extend(argv[i:])
            break
        name, eq, value = arg.partition("=")
        if name in aliases and eq:
            out.append(value)
        elif arg in aliases and i + 1 < len(argv):
            out.append(argv[i + 1])
            i += 1
        else:
            out.append(arg)
        i += 1
    return out


def package_version() -> str:
    """The version of the code that runs: :data:`schemas.__version__` (equal to the package's
    version, which a test checks; an editable install's metadata can lag behind it)."""
    return __version__


def add_version_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--version`` (print ``PROG VERSION`` and exit 0) to ``parser``."""
    parser.add_argument(
        "--version",
        action="version",
        version=f"%(prog)s {package_version()}",
        help="print the version and exit",
    )


def add_connect_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--connect URL`` (a running Rerun viewer or relay to send a recording to) to
    ``parser``, for the verbs that show a recording."""
    parser.add_argument(
        "--connect",
        default=None,
        metavar="URL",
        help="send the recording to a running viewer or relay (e.g. one of `rerun --serve-web`): "
        "a port or rerun+http://HOST:PORT/relay; default: spawn a viewer (needs a display)",
    )


def add_corpus_argument(
    parser: argparse.ArgumentParser,
    *,
    dest: str = "corpus",
    help: str = "corpus folder (holds manifest.json)",
    aliases: Sequence[str] = (),
    type: Callable[[str], Any] | None = None,
) -> None:
    """Add the positional ``CORPUS`` (the corpus folder a verb reads) to ``parser``.

    ``aliases`` are former option spellings (``--data``) still accepted, and not listed in
    the help: ``--data X`` is ``X``. ``type`` converts the folder (``str`` by default).
    ``parser`` must be an :class:`ArgumentParser`.
    """
    parser.add_argument(dest, metavar="CORPUS", type=type, help=help)
    if aliases:
        if not isinstance(parser, ArgumentParser):
            raise TypeError("a corpus alias needs a schemas.cli.ArgumentParser")
        parser._corpus_aliases = (*parser._corpus_aliases, *aliases)
        # Reached only without a value: argparse then says "expected one argument".
        parser.add_argument(*aliases, dest=f"_{dest}_alias", help=argparse.SUPPRESS)
        parser.add_check(lambda _, args: delattr(args, f"_{dest}_alias"))


def add_quiet_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--quiet`` (no progress bar) to ``parser``; sets ``args.quiet``.

    ``--no-progress``, its former name, is still accepted and not listed in the help.
    """
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--no-progress", dest="quiet", action="store_true", help=argparse.SUPPRESS)


#: The split name that stands for every split (of the corpus, where the verb reads one).
ALL_SPLITS = "all"


def parse_split_list(text: str) -> list[str]:
    """The split names of a comma list such as ``test,ood1`` (spaces around names ignored,
    duplicates dropped); ``all`` may be one of them.

    Raises:
        argparse.ArgumentTypeError: for an empty list or a name that is not a split, with
            the valid names.
    """
    names = list(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    valid = (*SPLIT_NAMES, ALL_SPLITS)
    unknown = [s for s in names if s not in valid]
    if unknown or not names:
        what = f"unknown split {', '.join(map(repr, unknown))}" if unknown else "no split named"
        raise argparse.ArgumentTypeError(f"{what} (valid: {', '.join(valid)})")
    return names


class SplitListAction(argparse.Action):
    """``--split a,b``, ``--split a --split b``, ``--split all``: the names of every
    occurrence, in order, without duplicates (the default goes at the first occurrence)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: Any) -> None:
        kwargs.setdefault("type", parse_split_list)
        kwargs.setdefault("metavar", "SPLIT[,SPLIT...]")
        super().__init__(option_strings, dest, **kwargs)

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        """Add the names of one occurrence to those of the earlier ones."""
        given = getattr(namespace, f"_{self.dest}_given", False)
        earlier = list(getattr(namespace, self.dest) or []) if given else []
        setattr(namespace, self.dest, list(dict.fromkeys([*earlier, *values])))
        setattr(namespace, f"_{self.dest}_given", True)


def corpus_splits(corpus: str | Path) -> tuple[str, ...] | None:
    """The splits a corpus folder holds, in table order: those its ``manifest.json`` lists
    episodes of, or without a manifest its split sub-folders; ``None`` when the folder or
    its manifest cannot be read (the verb then reports why)."""
    root = Path(corpus)
    if not root.is_dir():
        return None
    if (root / MANIFEST_NAME).is_file():
        try:
            held = set(load_manifest(root).splits)
        except (ManifestError, OSError, ValueError):
            return None
    else:
        held = {s for s in SPLIT_NAMES if (root / s).is_dir() and not (root / s).is_symlink()}
    return tuple(s for s in SPLIT_NAMES if s in held)


def add_split_argument(
    parser: argparse.ArgumentParser,
    *,
    default: str | None,
    help: str,
    corpus: str | None = None,
    expand_all: bool = True,
) -> None:
    """Add ``--split`` to ``parser``: sets ``args.splits`` to a list of split names.

    ``--split a,b``, ``--split a --split b`` and ``--split all`` are one grammar; unknown
    names are a usage error that lists the valid ones. ``--splits``, a former spelling, is
    still accepted and not listed in the help. ``parser`` must be an :class:`ArgumentParser`.

    Args:
        parser: the verb's parser.
        default: a comma list (``"all"`` included), or ``None``.
        help: what the splits are for.
        corpus: the ``dest`` of the verb's :func:`add_corpus_argument`: the names given must
            be splits that corpus holds, and ``all`` stands for those.
        expand_all: whether ``all`` is replaced by the split names (the corpus's, or every
            split); when false ``all`` stays in the list for the verb to read.
    """
    if not isinstance(parser, ArgumentParser):
        raise TypeError("--split needs a schemas.cli.ArgumentParser")
    kwargs: dict[str, Any] = {"dest": "splits", "action": SplitListAction, "default": default}
    parser.add_argument("--split", help=help, **kwargs)
    parser.add_argument("--splits", help=argparse.SUPPRESS, **kwargs)

    def check(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
        given = getattr(args, "_splits_given", False)
        if hasattr(args, "_splits_given"):
            delattr(args, "_splits_given")
        names = args.splits
        if names is None:
            return
        wanted = given or (expand_all and ALL_SPLITS in names)
        held = corpus_splits(getattr(args, corpus)) if corpus and wanted else None
        if given and held is not None:
            absent = [s for s in names if s != ALL_SPLITS and s not in held]
            if absent:
                p.error(
                    f"argument --split: {getattr(args, corpus)} holds no split "
                    f"{', '.join(map(repr, absent))} (it holds: "
                    f"{', '.join([*held, ALL_SPLITS]) if held else 'none'})"
                )
        if expand_all and ALL_SPLITS in names:
            if given and held == ():
                p.error(f"argument --split: {getattr(args, corpus)} holds no split")
            args.splits = list(held or SPLIT_NAMES)

    parser.add_check(check)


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
) -> int:
    """``run(args)``, with the errors a user causes printed as ``PROG: error: ...``.

    Returns ``run``'s exit code, :data:`EXIT_ERROR` after a project error
    (:class:`~schemas.errors.WarehouseSTLError`) or an OS error on a user's path, and
    :data:`EXIT_INTERRUPTED` after Ctrl-C (with the interrupt's message when it has one,
    such as what a build keeps), and :data:`EXIT_BROKEN_PIPE`, quietly, when the output's
    reader has gone (``| head``); a full disk or quota (``ENOSPC``, ``EDQUOT``, whatever
    library met it) is a user error too. Any other exception is a bug and propagates with its
    traceback.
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
        if not isinstance(exc, USER_ERRORS):
            raise
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR


#: Adds one verb's sub-parser to a CLI's sub-parsers (the ``add_subparsers`` action).
VerbAdder = Callable[[Any], argparse.ArgumentParser]


def build_command_parser(
    prog: str, description: str, adders: Iterable[VerbAdder]
) -> ArgumentParser:
    """The parser of the CLI ``prog``: ``--version`` and one sub-command per verb.

    Args:
        prog: The command's name (``datagen``, ``smsp``).
        description: What ``prog --help`` says the command is.
        adders: The verbs' ``add_<verb>_parser``, in the order of the help; each sub-parser
            is an :class:`ArgumentParser`, and the verb's name goes to ``args.verb``.
    """
    parser = ArgumentParser(prog=prog, description=description)
    add_version_argument(parser)
    sub = parser.add_subparsers(dest="verb", required=True, parser_class=ArgumentParser)
    for add in adders:
        add(sub)
    return parser


def main_with(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default: ``sys.argv[1:]``) with a parser of :func:`build_command_parser`
    and run the verb's ``run`` with :func:`run_command`; returns the exit code.

    ``--help`` and ``--version`` return 0, an argument error :data:`EXIT_ERROR` (argparse has
    printed why); a verb's error is reported as ``PROG VERB: error: ...``.
    """
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else EXIT_ERROR
    return run_command(f"{parser.prog} {args.verb}", args.run, args)
