"""``build_command_parser`` and ``main_with``: the skeleton that ``datagen`` and ``smsp`` share."""

from __future__ import annotations

import argparse
from typing import Any

import pytest

from schemas import __version__
from schemas.cli import EXIT_ERROR, ArgumentParser, build_command_parser, main_with
from schemas.errors import WarehouseSTLError


def _add_greet_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("greet", help="say hello")
    p.add_argument("--name", default="world", help="whom to greet")
    p.set_defaults(run=_run_greet)
    return p


def _run_greet(args: argparse.Namespace) -> int:
    if args.name == "nobody":
        raise WarehouseSTLError("no one to greet")
    print(f"hello {args.name}")
    return 0


def _add_count_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("count", help="count to N")
    p.add_argument("n", type=int)
    p.set_defaults(run=lambda args: 3 if args.n > 3 else 0)
    return p


def _toy() -> ArgumentParser:
    return build_command_parser("toy", "a toy CLI", [_add_greet_parser, _add_count_parser])


def test_the_parser_lists_the_verbs_in_order_with_the_shared_help(capsys) -> None:
    parser = _toy()
    assert isinstance(parser, ArgumentParser)
    assert main_with(parser, ["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: toy [-h] [--version] {greet,count} ...\n\na toy CLI\n")
    assert "--version" in out and out.index("greet") < out.index("count")
    assert main_with(_toy(), ["greet", "--help"]) == 0
    assert "(default: world)" in capsys.readouterr().out  # each verb's help is formatted too


def test_version_and_usage_errors_give_argparses_codes(capsys) -> None:
    assert main_with(_toy(), ["--version"]) == 0
    assert capsys.readouterr().out == f"toy {__version__}\n"
    for argv in ([], ["wave"], ["count", "many"]):
        assert main_with(_toy(), argv) == EXIT_ERROR
        err = capsys.readouterr().err
        assert err.startswith("usage: toy") and err.count(": error: ") == 1, err


def test_the_verb_runs_and_its_error_names_the_command(capsys) -> None:
    assert main_with(_toy(), ["greet", "--name", "you"]) == 0
    assert capsys.readouterr().out == "hello you\n"
    assert main_with(_toy(), ["count", "5"]) == 3
    assert main_with(_toy(), ["greet", "--name", "nobody"]) == EXIT_ERROR
    assert capsys.readouterr().err == "toy greet: error: no one to greet\n"


def test_a_bug_in_a_verb_keeps_its_traceback() -> None:
    def add_broken(sub: Any) -> argparse.ArgumentParser:
        p = sub.add_parser("broken")
        p.set_defaults(run=lambda args: 1 / 0)
        return p

    with pytest.raises(ZeroDivisionError):
        main_with(build_command_parser("toy", "a toy CLI", [add_broken]), ["broken"])
