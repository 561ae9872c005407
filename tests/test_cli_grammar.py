"""One grammar for both command lines: ``CORPUS``, ``--split``, defaults, ``--version``, errors."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from datagen import cli as datagen_cli
from loaders.download import main as download_main
from models import cli as smsp_cli
from schemas.cli import EXIT_ERROR, HelpFormatter, package_version
from schemas.splits import EVAL_SPLITS, SPLIT_NAMES

CLIS = {"datagen": datagen_cli, "smsp": smsp_cli}
#: Every verb that takes splits, and whether it reads a corpus (given as its positional).
SPLIT_VERBS = {
    ("datagen", "build"): False,
    ("datagen", "download"): False,
    ("datagen", "export"): True,
    ("smsp", "eval"): True,
    ("smsp", "predict"): True,
}
READ_SPLITS = [verb for verb, reads in SPLIT_VERBS.items() if reads]
#: Every verb that reads a local corpus.
CORPUS_VERBS = [
    ("datagen", "verify"),
    ("datagen", "info"),
    ("datagen", "card"),
    ("datagen", "export"),
    ("datagen", "models"),
    ("datagen", "publish"),
    ("smsp", "train"),
    ("smsp", "eval"),
    ("smsp", "predict"),
]
#: Arguments each verb needs besides the corpus and the splits.
REQUIRED = {"predict": ["--out", "p.npz"], "publish": ["--to", "target"]}


def _ids(pairs: list[tuple[str, str]]) -> list[str]:
    return [" ".join(pair) for pair in pairs]


@pytest.fixture
def corpus(tmp_path: Path) -> Path:
    """A folder of episodes gathered by hand (no manifest) holding ``test`` and ``ood1``."""
    root = tmp_path / "corpus"
    for split in ("test", "ood1"):
        (root / split).mkdir(parents=True)
    return root


def _verb_parsers(cli) -> dict[str, argparse.ArgumentParser]:  # type: ignore[no-untyped-def]
    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def _argv(verb: str, reads_corpus: bool, corpus: Path, *more: str) -> list[str]:
    return [verb, *([str(corpus)] if reads_corpus else []), *REQUIRED.get(verb, []), *more]


def _usage_and_error(err: str, prog: str) -> str:
    """The one error line of an argument error, after the usage."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines[0].startswith(f"usage: {prog} "), err
    rest = [ln for ln in lines[1:] if not ln.startswith(" ")]
    assert len(rest) == 1 and rest[0].startswith(f"{prog}: error: "), err
    assert "Traceback" not in err
    return rest[0]


@pytest.mark.parametrize(("cli", "verb"), list(SPLIT_VERBS), ids=_ids(list(SPLIT_VERBS)))
def test_every_verb_takes_split_lists_in_one_grammar(cli, verb, corpus):
    parser = CLIS[cli].build_parser()
    reads = SPLIT_VERBS[cli, verb]

    def splits(*more: str) -> list[str] | None:
        return parser.parse_args(_argv(verb, reads, corpus, *more)).splits

    want = ["test", "ood1"]
    assert splits("--split", "test,ood1") == want
    assert splits("--split", "test", "--split", "ood1") == want
    assert splits("--split", "test, ood1", "--split", "test") == want  # duplicates go
    assert splits("--splits", "test,ood1") == want  # the former spelling
    assert splits("--split=test,ood1") == want
    everything = splits("--split", "all")
    if verb == "download":  # the source's splits, known once its manifest is read
        assert everything == ["all"]
    else:
        assert everything == (want if reads else list(SPLIT_NAMES))
    help_text = _verb_parsers(CLIS[cli])[verb].format_help()
    assert "--split SPLIT[,SPLIT...]" in help_text and "--splits" not in help_text
    assert "comma list, repeatable, or all" in " ".join(help_text.split())


def test_the_split_defaults_are_those_of_each_verb(corpus):
    datagen = datagen_cli.build_parser()
    assert datagen.parse_args(["build"]).splits == list(SPLIT_NAMES)
    assert datagen.parse_args(["export", str(corpus)]).splits == ["test", "ood1"]
    assert datagen.parse_args(["download"]).splits is None  # everything, and the models
    smsp = smsp_cli.build_parser()
    assert smsp.parse_args(["eval", str(corpus)]).splits == list(EVAL_SPLITS)


@pytest.mark.parametrize(("cli", "verb"), list(SPLIT_VERBS), ids=_ids(list(SPLIT_VERBS)))
def test_an_unknown_split_is_a_usage_error_naming_the_valid_ones(cli, verb, corpus, capsys):
    argv = _argv(verb, SPLIT_VERBS[cli, verb], corpus, "--split", "test,ood9")
    assert CLIS[cli].main(argv) == EXIT_ERROR
    line = _usage_and_error(capsys.readouterr().err, f"{cli} {verb}")
    valid = ", ".join([*SPLIT_NAMES, "all"])
    assert line == f"{cli} {verb}: error: argument --split: unknown split 'ood9' (valid: {valid})"


@pytest.mark.parametrize(("cli", "verb"), READ_SPLITS, ids=_ids(READ_SPLITS))
def test_a_split_the_corpus_lacks_is_a_usage_error_naming_those_it_holds(cli, verb, corpus, capsys):
    argv = _argv(verb, True, corpus, "--split", "ood1,ood3")
    assert CLIS[cli].main(argv) == EXIT_ERROR
    line = _usage_and_error(capsys.readouterr().err, f"{cli} {verb}")
    assert line.endswith(f"{corpus} holds no split 'ood3' (it holds: test, ood1, all)")
    empty = corpus.parent / "empty"
    empty.mkdir()
    assert CLIS[cli].main(_argv(verb, True, empty, "--split", "all")) == EXIT_ERROR
    assert _usage_and_error(capsys.readouterr().err, f"{cli} {verb}").endswith("holds no split")


def test_the_splits_a_corpus_holds_come_from_its_manifest(tmp_path):
    from schemas.manifest import FileEntry, Manifest, save_manifest

    root = tmp_path / "corpus"
    (root / "train").mkdir(parents=True)  # a folder the manifest does not list
    entry = FileEntry("ood2/ood2_000000.mcap", 1, "0" * 64, "ood2", "open")
    save_manifest(root, Manifest(generator_version="0", config={}, files=[entry]))
    args = datagen_cli.build_parser().parse_args(["export", str(root), "--split", "all"])
    assert args.splits == ["ood2"]
    with pytest.raises(SystemExit):
        datagen_cli.build_parser().parse_args(["export", str(root), "--split", "train"])


def test_download_refuses_space_separated_splits(capsys):
    assert datagen_cli.main(["download", "--split", "ood2", "test"]) == EXIT_ERROR
    line = _usage_and_error(capsys.readouterr().err, "datagen download")
    assert "SOURCE 'test' is a split name" in line and "--split a,b" in line


@pytest.mark.parametrize(("cli", "verb"), CORPUS_VERBS, ids=_ids(CORPUS_VERBS))
def test_every_verb_that_reads_a_corpus_takes_it_as_the_positional_corpus(cli, verb, capsys):
    parser = _verb_parsers(CLIS[cli])[verb]
    positionals = [a for a in parser._actions if not a.option_strings]
    assert [a.metavar for a in positionals] == ["CORPUS"], verb
    assert CLIS[cli].main([verb, *REQUIRED.get(verb, [])]) == EXIT_ERROR
    line = _usage_and_error(capsys.readouterr().err, f"{cli} {verb}")
    assert line.endswith("the following arguments are required: CORPUS")


def test_build_and_download_name_the_corpus_they_write_corpus():
    parsers = _verb_parsers(datagen_cli)
    assert "--out CORPUS" in parsers["build"].format_usage()
    assert "--to CORPUS" in parsers["download"].format_usage()
    assert "[SOURCE]" in parsers["download"].format_usage()


@pytest.mark.parametrize("verb", ["train", "eval", "predict"])
def test_data_is_a_hidden_alias_of_the_corpus(verb, corpus, capsys):
    parser = _verb_parsers(smsp_cli)[verb]
    more = REQUIRED.get(verb, [])
    plain = parser.parse_args([str(corpus), *more])
    assert parser.parse_args(["--data", str(corpus), *more]).data == plain.data == str(corpus)
    assert parser.parse_args([*more, f"--data={corpus}"]).data == str(corpus)
    if verb != "train":  # the alias's corpus is the one --split is checked against
        args = parser.parse_args(["--split", "ood1", "--data", str(corpus), *more])
        assert args.splits == ["ood1"]
    assert "--data" not in parser.format_help()
    assert smsp_cli.main([verb, "--data", str(corpus), str(corpus), *more]) == EXIT_ERROR
    assert "unrecognized arguments" in _usage_and_error(capsys.readouterr().err, "smsp")
    assert smsp_cli.main([verb, *more, "--data"]) == EXIT_ERROR
    line = _usage_and_error(capsys.readouterr().err, f"smsp {verb}")
    assert line.endswith("argument --data: expected one argument")


@pytest.mark.parametrize(
    "main", [datagen_cli.main, smsp_cli.main, download_main], ids=["datagen", "smsp", "dl"]
)
def test_version(main, capsys):
    try:
        code = main(["--version"])
    except SystemExit as done:
        code = done.code
    assert code == 0
    out = capsys.readouterr().out.strip()
    assert re.fullmatch(r"\S.* \d+\.\d+\.\d+\S*", out) and out.endswith(f" {package_version()}")


def test_the_version_falls_back_to_the_projects_constant(monkeypatch):
    import importlib.metadata

    import schemas

    def not_installed(name: str) -> str:
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", not_installed)
    assert package_version() == schemas.__version__


def _walk() -> list[tuple[str, str, argparse.Action, str]]:
    """Every option of every verb of both CLIs, with its formatted help."""
    found = []
    for name, cli in CLIS.items():
        for verb, parser in _verb_parsers(cli).items():
            formatter = HelpFormatter(f"{name} {verb}")
            for action in parser._actions:
                if action.help == argparse.SUPPRESS:
                    continue
                text = formatter._expand_help(action) if action.help else ""
                found.append((name, verb, action, " ".join(text.split())))
    return found


def test_every_option_with_a_default_shows_it_in_the_help():
    checked = 0
    for cli, verb, action, text in _walk():
        default = action.default
        if (
            default is None
            or default == argparse.SUPPRESS
            or isinstance(action, argparse._StoreConstAction | argparse._HelpAction)
            or (isinstance(default, list) and not default)
        ):
            continue
        assert re.search(r"\(default: [^)]", text), f"{cli} {verb} {action.dest}: {text!r}"
        assert text.count("(default:") == 1, f"{cli} {verb} {action.dest}: {text!r}"
        checked += 1
    assert checked >= 30


def test_the_train_options_a_preset_decides_show_its_values():
    helps = {
        action.dest: text for cli, verb, action, text in _walk() if (cli, verb) == ("smsp", "train")
    }
    for dest in (
        "max_steps",
        "epochs",
        "batch_size",
        "lr",
        "seed",
        "num_workers",
        "gamma",
        "stl_k",
        "image_size",
        "decoding",
        "encoder",
    ):
        assert "(default: " in helps[dest] and "--config" in helps[dest], (dest, helps[dest])
    assert helps["batch_size"].endswith("(default: from --config: tiny 4, paper 12)")
    assert helps["image_size"].endswith("(default: from --config: tiny 96x144, paper 480x720)")
    assert helps["max_steps"].endswith("(default: 0, from --config)")


@pytest.mark.parametrize("cli", list(CLIS))
def test_every_argument_error_shows_the_usage_and_one_line(cli, capsys):
    for argv in (["no-such-verb"], [], ["--no-such-option"]):
        assert CLIS[cli].main(argv) == EXIT_ERROR
        _usage_and_error(capsys.readouterr().err, cli)
    verb, *more = ["build"] if cli == "datagen" else ["eval", "x"]
    assert CLIS[cli].main([verb, *more, "--seed", "two"]) == EXIT_ERROR
    line = _usage_and_error(capsys.readouterr().err, f"{cli} {verb}")
    assert "--seed: invalid int value: 'two'" in line
