"""What ``datagen build`` says: the plan and its estimate, the question before a full v1 build,
config mismatches by field, the train count of ``--train-layouts``, the per-episode bar, and
Ctrl-C."""

from __future__ import annotations

import argparse
import glob
import io
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from datagen.build import (
    BuildConfig,
    BuildError,
    BuildPlan,
    Executor,
    build,
    estimate,
    tiny_build_args,
)
from datagen.cli import _build_announcer
from datagen.cli import main as datagen
from schemas import __version__ as GENERATOR_VERSION
from schemas.errors import ConfigError
from schemas.manifest import FileEntry, Manifest, save_manifest

GIB = 2**30


class _Planned(Exception):
    """Raised by a ``before_start`` to stop a build at its plan."""

    def __init__(self, plan: BuildPlan) -> None:
        super().__init__("planned")
        self.plan = plan


def _stop(plan: BuildPlan) -> None:
    raise _Planned(plan)


def _plan(config: BuildConfig) -> BuildPlan:
    """The plan of ``config``'s build; nothing is built."""
    with pytest.raises(_Planned) as info:
        build(config, before_start=_stop)
    return info.value.plan


def _corpus_with_train(root: Path, n_train: int, **content: object) -> BuildConfig:
    """A manifest listing ``n_train`` train episodes built with the config of ``content``
    (the episode files themselves are not needed to plan a build)."""
    config = BuildConfig(out=root, splits=("train",), episodes=n_train, **content)  # type: ignore[arg-type]
    files = [
        FileEntry(f"train/train_{i:06d}.mcap", 1, "0" * 64, "train", "single-F")
        for i in range(n_train)
    ]
    save_manifest(
        root,
        Manifest(
            generator_version=GENERATOR_VERSION,
            config={**config.content(), "config_hash": config.config_hash},
            files=files,
        ),
    )
    return config


# --------------------------------------------------------------------------- --train-layouts


def test_train_layouts_count_the_train_split_not_the_requested_one(tmp_path: Path) -> None:
    # Building val alone: --episodes sizes val; the training layouts are the preset's.
    config = BuildConfig(out=tmp_path / "c", splits=("val",), episodes=40, train_layouts=6)
    assert config.layouts_in_train == 6 and config.train_count == 8000
    assert BuildConfig(splits=("val",), episodes=40).layouts_in_train == 100
    assert BuildConfig(splits=("val", "train"), episodes=40).layouts_in_train == 5
    with pytest.raises(ConfigError, match=r"more than the 50 train episode\(s\) of --preset mini"):
        BuildConfig(preset="mini", splits=("test",), episodes=40, train_layouts=8)


def test_a_split_added_later_counts_the_corpus_train_episodes(tmp_path: Path) -> None:
    root = tmp_path / "c"
    train = _corpus_with_train(root, 40)  # 5 blocks of 8: 5 training layouts
    assert train.layouts_in_train == 5
    plan = _plan(BuildConfig(out=root, splits=("val",), episodes=16))
    assert plan.config.corpus_train == 40 and plan.config.layouts_in_train == 5
    assert plan.config.config_hash == train.config_hash and plan.to_build == 16
    with pytest.raises(ConfigError, match=r"40 train episode\(s\) of the corpus in"):
        build(BuildConfig(out=root, splits=("val",), episodes=16, train_layouts=6))


# --------------------------------------------------------------------------- mismatches


def test_a_mismatch_names_the_fields_their_values_and_the_options(tmp_path: Path) -> None:
    root = tmp_path / "c"
    _corpus_with_train(root, 40, seed=2, render=False)
    with pytest.raises(BuildError) as info:
        build(BuildConfig(out=root, splits=("train",), episodes=24), before_start=_stop)
    message = str(info.value)
    assert "--seed 2 (seed=2), this build asks for 0" in message
    assert "--train-layouts 5 (train_layouts=5), this build asks for 3" in message
    assert "--no-render (render=False), this build asks for True" in message
    assert message.endswith(
        "rerun with --seed 2 --train-layouts 5 --no-render or use another --out"
    )
    assert "config_hash" not in message


def test_the_cli_prints_a_mismatch_in_one_line(tmp_path: Path, capsys) -> None:
    root = tmp_path / "c"
    _corpus_with_train(root, 40)
    argv = ["build", "--split", "train", "--episodes", "20", "--out", str(root), "--quiet"]
    assert datagen(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("datagen build: error: ")
    assert "built with --train-layouts 5 (train_layouts=5), this build asks for 3" in err
    assert "rerun with --train-layouts 5 or use another --out" in err


# --------------------------------------------------------------------------- plan and estimate


def test_the_estimate_scales_with_the_images() -> None:
    v1 = estimate(BuildConfig(workers=1), 13_200)
    assert 0.9 * 16.39 * GIB < v1.bytes < 1.1 * 16.39 * GIB  # the released v1 build
    geometry = estimate(BuildConfig(workers=1, render=False), 13_200)
    assert geometry.bytes < v1.bytes / 10 and geometry.seconds < v1.seconds / 3
    assert (
        estimate(BuildConfig(workers=1, views=8), 10).bytes
        > estimate(BuildConfig(workers=1), 10).bytes
    )
    png = estimate(BuildConfig(workers=1, image_format="png"), 10)
    assert png.bytes > estimate(BuildConfig(workers=1), 10).bytes
    ray = estimate(BuildConfig(workers=4, executor=Executor.RAY), 13_200)
    assert ray.seconds == pytest.approx(v1.seconds / 4)
    assert "GiB" in v1.format() and " h " in v1.format()


def test_the_plan_line_says_what_will_be_made_and_that_it_is_an_estimate(tmp_path: Path) -> None:
    plan = _plan(BuildConfig(out=tmp_path / "c", workers=2))
    assert (plan.total, plan.complete, plan.to_build) == (13_200, 0, 13_200)
    line = plan.line()
    assert line.startswith(f"building 13200 episode(s) into {tmp_path / 'c'} (train, val,")
    assert "--preset v1; 4 JPEG view(s) of 480×720" in line
    assert "GiB" in line and "with 2 worker(s), an estimate" in line
    geometry = _plan(BuildConfig(out=tmp_path / "g", splits=("ood1",), episodes=3, render=False))
    assert "(ood1; --episodes 3; geometry only)" in geometry.line()


def test_a_full_v1_build_asks_first_only_on_a_terminal(tmp_path: Path, capsys, monkeypatch) -> None:
    plan = _plan(BuildConfig(out=tmp_path / "c"))
    args = argparse.Namespace(yes=False, quiet=False)
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))  # a script's stdin: no question
    _build_announcer(args)(plan)
    err = capsys.readouterr().err
    assert err.startswith("building 13200 episode(s)") and "[y/N]" not in err
    _build_announcer(argparse.Namespace(yes=False, quiet=True))(plan)
    assert capsys.readouterr().err == ""


def test_a_bare_build_on_a_terminal_waits_for_yes(tmp_path: Path) -> None:
    """``datagen build`` on a terminal: the plan, a question, and nothing built on "n"."""
    import pty

    root = tmp_path / "c"
    leader, follower = pty.openpty()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "datagen.cli", "build", "--out", str(root), "--workers", "1"],
        stdin=follower,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    os.close(follower)
    os.write(leader, b"n\n")
    try:
        out, err = proc.communicate(timeout=300)
    finally:
        os.close(leader)
    text = err.decode()
    assert proc.returncode == 2, text
    assert "building 13200 episode(s)" in text and "[y/N] (--yes skips this question)" in text
    assert "datagen build: error: nothing built" in text and "Traceback" not in text
    assert not list(root.glob("*/*.mcap"))


# --------------------------------------------------------------------------- bar and Ctrl-C

TINY = tiny_build_args(episodes_per_layout=8)  # a test's own --episodes-per-layout comes first


def _start(root: Path, *extra: str) -> subprocess.Popen[str]:
    argv = [sys.executable, "-m", "datagen.cli", "build", "--preset", "mini", "--out", str(root)]
    return subprocess.Popen(
        [*argv, *extra, *TINY],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # Ctrl-C reaches Python as KeyboardInterrupt even when this runs in the background.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def test_the_bar_moves_per_episode_with_one_rate_and_no_worker_noise(tmp_path: Path) -> None:
    # One layout group of four episodes: a bar fed by groups would jump from 0 to 4.
    root = tmp_path / "c"
    proc = _start(
        root, "--split", "ood0", "--episodes", "4", "--episodes-per-layout", "4", "--workers", "2"
    )
    out, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err
    frames = err.replace("\r", "\n")
    counts = {int(m) for m in re.findall(r"\| (\d)/4 \[", frames)}
    assert {0, 4} <= counts and counts & {1, 2, 3}, frames
    assert "episodes/s" in frames and "s/episode" not in frames and "eps=" not in frames
    assert "pybullet build time" not in err + out
    assert "built 4 episode(s)" in out


def test_ctrl_c_keeps_the_episodes_and_says_how_to_resume(tmp_path: Path) -> None:
    root = tmp_path / "c"
    proc = _start(root, "--split", "val", "--episodes", "16", "--workers", "2")
    deadline = time.monotonic() + 600
    while not glob.glob(str(root / "val" / "*.mcap")):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Process " not in err and "KeyboardInterrupt" not in err
    kept = len(list(root.glob("val/*.mcap")))
    last = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()][-1]
    assert last == (
        f"datagen build: interrupted: {kept} of 16 episode(s) are on disk; run the same "
        "command again to resume (it keeps them and builds the rest)"
    )
