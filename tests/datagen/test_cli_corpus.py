"""``datagen info``, ``card``, ``view`` on a real corpus, and one-line errors for bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from datagen.cli import main
from datagen.release.card import END, START, CardError, fill_card
from datagen.release.info import corpus_info
from schemas.manifest import MANIFEST_NAME, load_manifest
from schemas.splits import SPLIT_NAMES
from schemas.stl import SUBSETS

REPO = Path(__file__).resolve().parents[2]
BAD_INPUT_CASES = (
    "unknown split",
    "negative seed",
    "no episodes",
    "no workers",
    "bad image size",
    "no train layouts",
    "more train layouts than train episodes fill",
    "verify missing dir",
    "info missing dir",
    "card missing dir",
    "card missing card",
    "view missing file",
    "view into missing dir",
)


def test_info_counts_agree_with_the_manifest(kit, corpus: Path) -> None:
    manifest = load_manifest(corpus)
    info = corpus_info(corpus)
    episodes = [e for e in manifest.files if e.split]
    assert list(info.splits) == list(SPLIT_NAMES)
    assert info.total_episodes == len(episodes)
    assert info.total_bytes == sum(e.bytes for e in episodes)
    for split, stats in info.splits.items():
        per = manifest.splits[split]
        assert stats.episodes == per["all"] == kit.episodes
        assert stats.subsets == {k: v for k, v in per.items() if k != "all"}
        assert stats.bytes == sum(e.bytes for e in manifest.files if e.split == split)
        assert len(stats.layouts) == 2
        assert min(stats.robustness) >= 0.1
        assert all(length > 0 for length in stats.path_length)


def test_info_cli_prints_the_same_figures(kit, corpus: Path) -> None:
    result = kit.cli("info", str(corpus), "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    manifest = load_manifest(corpus)
    assert data["episodes"] == len([e for e in manifest.files if e.split])
    assert data["config"]["config_hash"] == manifest.config["config_hash"]
    for split in SPLIT_NAMES:
        per = manifest.splits[split]
        assert data["splits"][split]["episodes"] == per["all"]
        assert data["splits"][split]["subsets"] == {k: v for k, v in per.items() if k != "all"}
    table = kit.cli("info", str(corpus))
    assert table.returncode == 0
    row = next(ln for ln in table.stdout.splitlines() if ln.startswith("| train |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    expected = [str(manifest.splits["train"].get(s, 0)) for s in SUBSETS]
    assert cells[1 : 1 + len(SUBSETS)] == expected and cells[1 + len(SUBSETS)] == "6"


def test_card_fills_the_statistics_block(kit, corpus: Path, tmp_path: Path) -> None:
    card = tmp_path / "DATASET_CARD.md"
    shutil.copy(REPO / "DATASET_CARD.md", card)
    original = card.read_text(encoding="utf-8")
    recipe = "datagen build --episodes 6 --seed 3"
    result = kit.cli("card", str(corpus), "--card", str(card), "--recipe", recipe)
    assert result.returncode == 0, result.stderr
    text = card.read_text(encoding="utf-8")
    head, rest = text.split(START, 1)
    block, tail = rest.split(END, 1)
    assert head == original.split(START, 1)[0] and tail == original.split(END, 1)[1]
    assert f"`{recipe}`" in block
    assert "viewer files in the root: `foxglove_layout.json`, `rerun_blueprint.rbl`." in block
    manifest = load_manifest(corpus)
    rows = [ln for ln in block.splitlines() if ln.startswith("| ")]
    for split in SPLIT_NAMES:
        row = next(ln for ln in rows if ln.startswith(f"| {split} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[1 : 1 + len(SUBSETS)] == [
            str(manifest.splits[split].get(s, 0)) for s in SUBSETS
        ]
    assert "(filled by" not in block
    # Filling again replaces the block instead of adding a second one.
    fill_card(corpus, card, recipe)
    assert card.read_text(encoding="utf-8") == text


def test_card_without_markers_is_refused(corpus: Path, tmp_path: Path) -> None:
    card = tmp_path / "card.md"
    card.write_text("# A card without a statistics block\n")
    with pytest.raises(CardError, match="statistics"):
        fill_card(corpus, card)
    assert card.read_text() == "# A card without a statistics block\n"


def test_view_saves_a_recording_that_rerun_accepts(kit, corpus: Path, tmp_path: Path) -> None:
    rerun = Path(sys.executable).parent / "rerun"
    if not rerun.is_file():
        rerun = Path(shutil.which("rerun") or "")
    if not rerun.is_file():
        pytest.skip("the rerun command line is not installed")
    out = tmp_path / "rrd" / "episode.rrd"
    out.parent.mkdir()
    result = kit.cli("view", str(corpus / "test/test_000004.mcap"), "--save", str(out))
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size > 10_000
    assert list(out.parent.iterdir()) == [out]  # no temporary file left behind
    check = subprocess.run(
        [str(rerun), "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120
    )
    assert check.returncode == 0, check.stdout + check.stderr
    # The check can fail: a truncated recording is rejected.
    broken = tmp_path / "broken.rrd"
    broken.write_bytes(out.read_bytes()[: out.stat().st_size // 3])
    bad = subprocess.run(
        [str(rerun), "rrd", "verify", str(broken)], capture_output=True, text=True, timeout=120
    )
    assert bad.returncode != 0


def _bad_inputs(tmp: Path, corpus: Path) -> dict[str, tuple[list[str], str]]:
    out = str(tmp / "out")
    return {
        "unknown split": (["build", "--split", "nope", "--out", out], "unknown split 'nope'"),
        "negative seed": (["build", "--seed", "-1", "--out", out], "--seed must be non-negative"),
        "no episodes": (["build", "--episodes", "0", "--out", out], "--episodes must be at least"),
        "no workers": (["build", "--workers", "0", "--out", out], "--workers must be at least"),
        "bad image size": (["build", "--height", "8", "--out", out], "image size"),
        "no train layouts": (
            ["build", "--train-layouts", "0", "--out", out],
            "--train-layouts must be at least 1, got 0",
        ),
        "more train layouts than train episodes fill": (
            ["build", "--episodes", "6", "--episodes-per-layout", "4", "--train-layouts", "3"]
            + ["--out", out],
            "--train-layouts 3 is more than the 6 train episode(s) of this build fill at 4 per "
            "layout (at most 2)",
        ),
        "verify missing dir": (["verify", str(tmp / "absent")], "no corpus folder"),
        "info missing dir": (["info", str(tmp / "absent")], "no manifest.json"),
        "card missing dir": (
            ["card", str(tmp / "absent"), "--card", str(REPO / "DATASET_CARD.md")],
            "no manifest.json",
        ),
        "card missing card": (
            ["card", str(corpus), "--card", str(tmp / "x.md")],
            "no dataset card",
        ),
        "view missing file": (["view", str(tmp / "absent.mcap")], "no such episode file"),
        "view into missing dir": (
            ["view", str(corpus / "train/train_000000.mcap"), "--save", str(tmp / "a/b.rrd")],
            "does not exist",
        ),
    }


@pytest.mark.parametrize("case", BAD_INPUT_CASES)
def test_bad_input_is_one_line_and_exit_code_2(
    case: str, corpus: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cases = _bad_inputs(tmp_path, corpus)
    assert set(cases) == set(BAD_INPUT_CASES)
    argv, message = cases[case]
    before = sorted(tmp_path.rglob("*"))
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if lines[0].startswith("usage: "):  # an argument error: the usage, then the error
        lines = [ln for ln in lines[1:] if not ln.startswith(" ")]
    assert len(lines) == 1 and lines[0].startswith("datagen "), err
    assert message in lines[0] and "Traceback" not in err
    assert sorted(tmp_path.rglob("*")) == before  # nothing written


DAMAGES = ["truncated", "empty", "not mcap", "link to /dev/zero", "link to a folder", "listed size"]


def _damage(root: Path, rel: str, how: str, kit) -> None:  # type: ignore[no-untyped-def]
    path = root / rel
    data = path.read_bytes()
    path.unlink()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "not mcap":
        path.write_text("hello, not an episode\n")
    elif how == "link to /dev/zero":
        path.symlink_to("/dev/zero")
    elif how == "link to a folder":
        path.symlink_to(root, target_is_directory=True)
    else:  # cut short and listed with its new size: only reading it finds the damage
        path.write_bytes(data[: len(data) - 200])
        kit.refresh_entry(root, rel)


@pytest.mark.parametrize("how", DAMAGES)
def test_info_and_view_on_a_damaged_episode_are_one_line(
    kit, corpus_copy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], how: str
) -> None:
    """``datagen info`` (and ``view --save``) once gave a traceback for a truncated, empty,
    foreign or linked episode."""
    rel = "train/train_000001.mcap"
    _damage(corpus_copy, rel, how, kit)
    assert main(["info", str(corpus_copy)]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("datagen info: error: "), err
    assert rel in lines[0] and "Traceback" not in err
    if how.startswith("link"):
        return
    out = tmp_path / "ep.rrd"
    assert main(["view", str(corpus_copy / rel), "--save", str(out)]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("datagen view: error: "), err
    assert rel in lines[0] and not list(tmp_path.glob("*.rrd")) and not out.exists()


def test_the_console_script_reports_bad_input_without_a_traceback(kit, tmp_path: Path) -> None:
    result = kit.cli("build", "--episodes", "0", "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert kit.error_lines(result.stderr) == ["datagen build: error: --episodes must be at least 1"]
    result = kit.cli("verify", str(tmp_path / "absent"))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert kit.error_lines(result.stderr) == [
        f"datagen verify: error: no corpus folder at {tmp_path / 'absent'}"
    ]
    assert not (tmp_path / "out").exists()
    assert not (tmp_path / MANIFEST_NAME).exists()
