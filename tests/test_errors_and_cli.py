"""One error root for the project, and what the command lines do with errors and defaults."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import pytest

import datagen
import loaders
import models
import schemas
from datagen import cli as datagen_cli
from models import cli as smsp_cli
from schemas.cli import EXIT_ERROR, EXIT_INTERRUPTED, MAX_MESSAGE_CHARS, one_line
from schemas.errors import ConfigError, WarehouseSTLError


def _modules() -> list[str]:
    names = []
    for package in (schemas, datagen, loaders, models):
        names.append(package.__name__)
        prefix = f"{package.__name__}."
        for info in pkgutil.walk_packages(package.__path__, prefix):
            names.append(info.name)
    return names


def _public_exceptions() -> list[type[BaseException]]:
    found = []
    for name in _modules():
        module = importlib.import_module(name)
        for attr, value in vars(module).items():
            if (
                inspect.isclass(value)
                and issubclass(value, BaseException)
                and not issubclass(value, Warning)
                and value.__module__ == name
                and not attr.startswith("_")
            ):
                found.append(value)
    return found


def test_every_public_exception_derives_from_the_project_root():
    found = _public_exceptions()
    names = {cls.__name__ for cls in found}
    assert {"ManifestError", "CorruptEpisodeError", "BuildError", "TrainingError"} <= names
    strays = [
        f"{c.__module__}.{c.__qualname__}" for c in found if not issubclass(c, WarehouseSTLError)
    ]
    assert not strays, f"not a WarehouseSTLError: {strays}"


def test_project_errors_keep_their_builtin_bases():
    from datagen.build import BuildError
    from schemas.manifest import ManifestError
    from schemas.transfer import DownloadError

    assert issubclass(ManifestError, ValueError)
    assert issubclass(BuildError, RuntimeError)
    assert issubclass(DownloadError, OSError)
    assert issubclass(ConfigError, ValueError) and issubclass(ConfigError, WarehouseSTLError)


def test_config_dataclasses_raise_config_error():
    from datagen.build import BuildConfig
    from models.config import TrainConfig

    with pytest.raises(ConfigError, match="--views"):
        BuildConfig(views=0)
    with pytest.raises(ConfigError, match="lr"):
        TrainConfig(lr=-1.0)


def _one_error_line(err: str, prefix: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(prefix), err
    assert "Traceback" not in err
    return lines[0]


def test_datagen_prints_a_project_error_in_one_line(tmp_path, capsys):
    assert datagen_cli.main(["info", str(tmp_path / "absent")]) == EXIT_ERROR
    _one_error_line(capsys.readouterr().err, "datagen info: error: no manifest.json")
    assert datagen_cli.main(["build", "--views", "0", "--out", str(tmp_path / "c")]) == EXIT_ERROR
    _one_error_line(capsys.readouterr().err, "datagen build: error: --views must be in 1..16")
    assert datagen_cli.main(["verify", str(tmp_path / "absent")]) == EXIT_ERROR
    _one_error_line(capsys.readouterr().err, "datagen verify: error: no corpus folder at")


@pytest.mark.parametrize("bug", [TypeError, RuntimeError, ValueError, KeyError])
def test_datagen_lets_a_bug_through_with_its_traceback(bug, tmp_path, monkeypatch, capsys):
    def broken(*args: object, **kwargs: object) -> None:
        raise bug("a bug in the library")

    monkeypatch.setattr("datagen.cli.corpus_info", broken)
    with pytest.raises(bug, match="a bug in the library"):
        datagen_cli.main(["info", str(tmp_path)])
    assert capsys.readouterr().err == ""


def test_datagen_exits_130_on_ctrl_c(tmp_path, monkeypatch, capsys):
    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr("datagen.cli.corpus_info", interrupted)
    assert datagen_cli.main(["info", str(tmp_path)]) == EXIT_INTERRUPTED
    assert capsys.readouterr().err.strip() == "datagen info: interrupted"


def test_smsp_prints_a_project_error_in_one_line(tmp_path, capsys):
    argv = ["eval", str(tmp_path / "absent"), "--predictor", "expert", "--quiet"]
    assert smsp_cli.main(argv) == EXIT_ERROR
    _one_error_line(capsys.readouterr().err, "smsp eval: error: ")
    argv = ["train", str(tmp_path), "--lr", "-1", "--quiet"]
    assert smsp_cli.main(argv) == EXIT_ERROR
    _one_error_line(capsys.readouterr().err, "smsp train: error: TrainConfig.lr must be positive")


@pytest.mark.parametrize("bug", [TypeError, RuntimeError, ValueError])
def test_smsp_lets_a_bug_through_with_its_traceback(bug, tmp_path, monkeypatch, capsys):
    def broken(*args: object, **kwargs: object) -> None:
        raise bug("a bug in the library")

    monkeypatch.setattr("models.cli.evaluate", broken)
    with pytest.raises(bug, match="a bug in the library"):
        smsp_cli.main(["eval", str(tmp_path), "--predictor", "expert", "--quiet"])
    assert capsys.readouterr().err == ""


def test_a_worker_traceback_is_reported_by_its_last_line():
    text = (
        "Caught CorruptEpisodeError in DataLoader worker process 0.\n"
        "Original Traceback (most recent call last):\n"
        '  File "x.py", line 1, in f\n'
        "schemas.episode.CorruptEpisodeError: train/train_000001.mcap: truncated\n"
    )
    assert one_line(RuntimeError(text)) == "train/train_000001.mcap: truncated"
    assert one_line(ValueError("plain message")) == "plain message"


def _option_blocks(help_text: str) -> dict[str, str]:
    """The help of each option of a ``--help`` text, keyed by its first flag."""
    blocks: dict[str, str] = {}
    current = None
    for line in help_text.splitlines():
        flag = re.match(r"^  (-{1,2}[\w-]+|[a-z]\w*)\b", line)
        if flag:
            current = flag.group(1)
            blocks[current] = line
        elif current is not None and line.startswith("   "):
            blocks[current] += " " + line.strip()
        else:
            current = None
    return blocks


def _verb_help(main, verb: str, capsys: pytest.CaptureFixture[str]) -> str:
    try:
        code = main([verb, "--help"])
    except SystemExit as done:
        code = done.code
    assert code == 0
    return capsys.readouterr().out


def _verbs(main) -> list[str]:
    parser = (datagen_cli if main is datagen_cli.main else smsp_cli).build_parser()
    (sub,) = [a for a in parser._actions if a.dest == "verb"]
    return sorted(sub.choices)


@pytest.mark.parametrize("main", [datagen_cli.main, smsp_cli.main], ids=["datagen", "smsp"])
def test_help_shows_each_default_once_and_quiet_not_no_progress(main, capsys):
    verbs = _verbs(main)
    assert len(verbs) >= 4
    for verb in verbs:
        text = _verb_help(main, verb, capsys)
        assert "--no-progress" not in text, verb
        for flag, block in _option_blocks(text).items():
            assert block.count("default") <= 1, f"{verb} {flag}: {block}"
    build = _option_blocks(_verb_help(datagen_cli.main, "build", capsys))
    assert build["--height"].endswith("image height (default: 480)")
    assert "(default" not in build["--quiet"]
    evaluate = _option_blocks(_verb_help(smsp_cli.main, "eval", capsys))
    assert evaluate["--seed"].endswith("(default: 0)")


def test_no_progress_is_a_hidden_alias_of_quiet(tmp_path):
    parser = smsp_cli.build_parser()
    for flag in ("--quiet", "--no-progress"):
        assert parser.parse_args(["eval", str(tmp_path), flag]).quiet
    assert not parser.parse_args(["eval", str(tmp_path)]).quiet
    args = datagen_cli.build_parser().parse_args(["verify", str(tmp_path), "--no-progress"])
    assert args.quiet


def test_every_verb_runs_through_one_entry_point():
    for cli in (datagen_cli, smsp_cli):
        parser = cli.build_parser()
        (sub,) = [a for a in parser._actions if a.dest == "verb"]
        for verb, verb_parser in sub.choices.items():
            run = verb_parser.get_default("run")
            assert callable(run) and run.__name__ == f"run_{verb}", verb


def test_the_download_module_reports_a_missing_source_in_one_line(tmp_path, capsys):
    from loaders.download import main

    assert main([str(tmp_path / "absent"), "--to", str(Path(tmp_path) / "to")]) == EXIT_ERROR
    _one_error_line(capsys.readouterr().err, "download: error: ")


def test_a_multi_line_message_keeps_what_failed():
    """A garbage .parquet printed only 'smsp eval: error: )': the last line of pyarrow's
    message, quoted inside the project's."""
    exc = ValueError(
        "p.parquet: not a readable Parquet file (Could not open Parquet input source "
        "'p.parquet': Couldn't deserialize thrift: don't know what type: \x0e\n)"
    )
    line = one_line(exc)
    assert line.startswith("p.parquet: not a readable Parquet file (Could not open")
    assert line.endswith(")") and "\n" not in line and "\x0e" not in line
    assert len(one_line(ValueError("x" * 5000))) <= MAX_MESSAGE_CHARS


def test_a_full_disk_is_a_one_line_user_error(tmp_path, capsys):
    """ENOSPC from any library is the user's to fix, not a traceback."""
    import errno

    from schemas.cli import run_command

    def full(_args: object) -> int:
        try:
            raise OSError(errno.ENOSPC, "No space left on device")
        except OSError as exc:
            raise RuntimeError("unexpected pos 4096 vs 0") from exc

    assert run_command("datagen build", full, None) == EXIT_ERROR  # type: ignore[arg-type]
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no space left" in err and "free some space" in err
