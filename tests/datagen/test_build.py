"""The corpus builder: determinism, resume after kill -9, the lock, config checks, split rules."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from datagen.build import BuildConfig, BuildError, BuildReport, Executor, build, build_lock
from datagen.verify import verify_corpus
from schemas import stl
from schemas.episode import read_episode, read_metadata
from schemas.manifest import MANIFEST_NAME, load_manifest, sha256_file
from schemas.splits import EVAL_SPLITS, SPLIT_NAMES, split_spec

STAGES = ("layout", "render", "plan", "stream", "encode", "write")


def _metadata(root: Path, split: str) -> list[dict[str, str]]:
    return [read_metadata(p) for p in sorted((root / split).glob("*.mcap"))]


def _temp_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob(".*.tmp"))


# --------------------------------------------------------------------------- the session build


def test_session_build_report(kit, built: tuple[Path, BuildReport]) -> None:
    root, report = built
    total = kit.episodes * len(SPLIT_NAMES)
    assert report.built == total and report.skipped == 0 and report.failed == []
    assert report.manifest == root / MANIFEST_NAME
    assert report.episodes_per_second > 0
    for stage in STAGES:
        assert report.stage_seconds[stage] > 0, stage
    assert len(load_manifest(root).files) == total


def test_rebuilding_a_complete_corpus_skips_everything(kit, corpus_copy: Path) -> None:
    before = (corpus_copy / MANIFEST_NAME).read_bytes()
    mtimes = {p: p.stat().st_mtime_ns for p in corpus_copy.rglob("*.mcap")}
    report = build(kit.config(corpus_copy))
    assert report.built == 0 and report.skipped == kit.episodes * len(SPLIT_NAMES)
    assert (corpus_copy / MANIFEST_NAME).read_bytes() == before
    assert {p: p.stat().st_mtime_ns for p in corpus_copy.rglob("*.mcap")} == mtimes


# --------------------------------------------------------------------------- determinism


def test_same_seed_same_bytes_with_one_worker(kit, corpus: Path, tmp_path: Path) -> None:
    splits = ("train", "ood2")
    report = build(kit.config(tmp_path / "w1", splits=splits, workers=1))
    assert report.built == kit.episodes * len(splits)
    assert kit.hashes(tmp_path / "w1") == kit.hashes(corpus, splits)


def test_same_seed_same_bytes_on_ray(kit, corpus: Path, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    splits = ("val", "ood3")
    config = kit.config(tmp_path / "ray", splits=splits, workers=2, executor=Executor.RAY)
    report = build(config)
    assert report.built == kit.episodes * len(splits)
    assert kit.hashes(tmp_path / "ray") == kit.hashes(corpus, splits)


def test_another_seed_gives_other_bytes(kit, corpus: Path, tmp_path: Path) -> None:
    out = tmp_path / "seed"
    build(kit.config(out, splits=("train",), episodes=2, seed=kit.seed + 1))
    ours, theirs = kit.hashes(out), kit.hashes(corpus, ("train",))
    assert set(ours) == {"train/train_000000.mcap", "train/train_000001.mcap"}
    assert all(ours[p] != theirs[p] for p in ours)
    assert (
        read_metadata(out / "train/train_000000.mcap")["layout_id"]
        != read_metadata(corpus / "train/train_000000.mcap")["layout_id"]
    )


# --------------------------------------------------------------------------- resume after kill -9


def _wait_for_episodes(root: Path, proc: subprocess.Popen[str], deadline: float) -> None:
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the build exited (code {proc.returncode}) before it could be killed")
        if any(root.glob("*/*.mcap")):
            return
        time.sleep(0.005)
    pytest.fail("no episode appeared in time")


def _live_members(pgid: int) -> list[int]:
    """Processes of group ``pgid`` that still run (zombies waiting to be reaped do not count)."""
    proc = Path("/proc")
    if not proc.is_dir():
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return []
        return [pgid]
    live = []
    for stat in proc.glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            live.append(int(stat.parent.name))
    return live


def _wait_group_gone(pgid: int, deadline: float) -> None:
    while time.monotonic() < deadline:
        if not _live_members(pgid):
            return
        time.sleep(0.05)
    pytest.fail(f"processes {_live_members(pgid)} of group {pgid} survived SIGKILL")


def test_resume_after_sigkill_gives_the_clean_build(kit, corpus: Path, tmp_path: Path) -> None:
    root = tmp_path / "killed"
    args = ["build", "--split", "all", "--episodes", str(kit.episodes), "--out", str(root)]
    args += ["--seed", str(kit.seed), "--workers", "2", "--quiet", *kit.tiny_args]
    proc = subprocess.Popen(
        [sys.executable, "-m", "datagen.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
    )
    try:
        _wait_for_episodes(root, proc, time.monotonic() + 240)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        _wait_group_gone(proc.pid, time.monotonic() + 30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (root / MANIFEST_NAME).exists()
    survivors = sorted(root.glob("*/*.mcap"))
    assert 0 < len(survivors) < kit.episodes * len(SPLIT_NAMES), "the kill came too late"
    for path in survivors:  # nothing broken under a final name
        episode = read_episode(path)
        assert f"{episode.episode_id}.mcap" == path.name
    # Whatever temporary files the kill left, plus one planted in every place a build writes.
    (root / "test").mkdir(exist_ok=True)
    stale = [root / "test/.test_000003.mcap.999999.0.tmp", root / f".{MANIFEST_NAME}.x1y2.tmp"]
    for path in stale:
        path.write_bytes(b"half an episode")

    resumed = kit.cli(*args)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{len(survivors)} already complete" in resumed.stdout
    assert _temp_files(root) == []
    assert (root / MANIFEST_NAME).read_bytes() == (corpus / MANIFEST_NAME).read_bytes()
    assert kit.hashes(root) == kit.hashes(corpus)


@pytest.mark.slow
def test_default_settings_are_deterministic_and_verify(tmp_path: Path) -> None:
    roots = {workers: tmp_path / f"w{workers}" for workers in (1, 2)}
    for workers, root in roots.items():
        config = BuildConfig(
            out=root, splits=("ood3",), episodes=10, seed=5, workers=workers, progress=False
        )
        assert build(config).built == 10
    assert (roots[1] / MANIFEST_NAME).read_bytes() == (roots[2] / MANIFEST_NAME).read_bytes()
    report = verify_corpus(roots[2], workers=2)
    assert report.ok, report.format()
    episode = read_episode(roots[2] / "ood3/ood3_000009.mcap")
    assert {(c.height, c.width) for c in episode.cameras} == {(480, 720)}
    assert len(episode.cameras) == 4 and len(episode.stream) == 4 * 8


# --------------------------------------------------------------------------- refusals


def test_a_second_builder_is_refused_while_one_holds_the_lock(kit, tmp_path: Path) -> None:
    root = tmp_path / "locked"
    config = kit.config(root, splits=("train",), episodes=1)
    with build_lock(root):
        with pytest.raises(BuildError, match="another build is running"):
            build(config)
        args = ("build", "--split", "train", "--episodes", "1", "--out", str(root))
        result = kit.cli(*args, "--seed", str(kit.seed), "--quiet", *kit.tiny_args)
    assert result.returncode != 0
    lines = kit.error_lines(result.stderr)
    assert len(lines) == 1 and "another build is running" in lines[0], result.stderr
    assert "Traceback" not in result.stderr
    assert not (root / "train").exists()
    # Released: the next build goes ahead.
    assert build(config).built == 1


def test_a_folder_of_another_config_is_refused(kit, corpus: Path, tmp_path: Path) -> None:
    root = tmp_path / "other"
    root.mkdir()
    shutil.copy(corpus / MANIFEST_NAME, root / MANIFEST_NAME)
    with pytest.raises(BuildError, match="another config"):
        build(kit.config(root, splits=("train",), episodes=1, seed=kit.seed + 1))
    args = ["build", "--split", "train", "--episodes", "1", "--out", str(root), "--quiet"]
    args += ["--seed", str(kit.seed), *kit.tiny_args, "--height", "128"]  # the last one wins
    result = kit.cli(*args)
    assert result.returncode != 0
    lines = kit.error_lines(result.stderr)
    assert len(lines) == 1 and "another config" in lines[0], result.stderr
    assert not any(root.glob("*/*.mcap"))
    assert (root / MANIFEST_NAME).read_bytes() == (corpus / MANIFEST_NAME).read_bytes()


def test_episodes_of_an_interrupted_build_of_another_config_are_kept(
    kit, corpus: Path, tmp_path: Path
) -> None:
    # A killed build leaves episodes and no manifest; another config must not overwrite them.
    root = tmp_path / "interrupted"
    shutil.copytree(corpus / "train", root / "train")
    before = {p.name: sha256_file(p) for p in (root / "train").glob("*.mcap")}
    with pytest.raises(BuildError, match="another config"):
        build(kit.config(root, splits=("train",), seed=kit.seed + 1))
    assert {p.name: sha256_file(p) for p in (root / "train").glob("*.mcap")} == before
    assert not (root / MANIFEST_NAME).exists()


# --------------------------------------------------------------------------- split rules


def test_test_splits_share_no_layout_or_formula_with_train(corpus: Path) -> None:
    train = _metadata(corpus, "train")
    train_layouts = {m["layout_id"] for m in train}
    train_formulas = {m["formula"] for m in train}
    train_templates = {m["template_id"] for m in train}
    assert len(train_layouts) == 2  # six episodes, four per layout
    for split in SPLIT_NAMES:
        meta = _metadata(corpus, split)
        assert {m["layout_family"] for m in meta} == {split_spec(split).family}
        if split == "train":
            continue
        assert not {m["layout_id"] for m in meta} & train_layouts, split
        if split in EVAL_SPLITS:
            assert not {m["formula"] for m in meta} & train_formulas, split
            assert not {m["template_id"] for m in meta} & train_templates, split


def test_a_train_and_test_build_is_disjoint(kit, tmp_path: Path) -> None:
    root = tmp_path / "tt"
    build(kit.config(root, splits=("train", "test"), seed=kit.seed + 11, episodes=5))
    train, test = _metadata(root, "train"), _metadata(root, "test")
    assert len(train) == len(test) == 5
    assert not {m["layout_id"] for m in train} & {m["layout_id"] for m in test}
    assert not {m["formula"] for m in train} & {m["formula"] for m in test}
    assert {m["template_id"].split("/", 1)[0] for m in test} == {"heldout"}
    assert {m["template_id"].split("/", 1)[0] for m in train} == {"train"}


def test_ids_are_contiguous_and_subsets_balanced(kit, corpus: Path) -> None:
    manifest = load_manifest(corpus)
    for split in SPLIT_NAMES:
        names = sorted(p.name for p in (corpus / split).glob("*.mcap"))
        assert names == [f"{split}_{i:06d}.mcap" for i in range(kit.episodes)]
        meta = _metadata(corpus, split)
        assert [m["episode_id"] for m in meta] == [n.removesuffix(".mcap") for n in names]
        assert {m["split"] for m in meta} == {split}
        counts = Counter(m["subset"] for m in meta)
        assert set(counts) == set(stl.SUBSETS), (split, counts)
        assert max(counts.values()) - min(counts.values()) <= 1
        for m in meta:
            formula = stl.parse(m["formula"], horizon=int(m["horizon"]))
            assert stl.classify_subset(formula) == m["subset"]
            assert str(formula) == m["formula"]
        per = manifest.splits[split]
        assert per["all"] == kit.episodes
        assert {k: v for k, v in per.items() if k != "all"} == dict(counts)


def test_every_episode_records_the_build(kit, corpus: Path) -> None:
    config_hash = load_manifest(corpus).config["config_hash"]
    assert config_hash == kit.config(corpus).config_hash
    for path in corpus.glob("*/*.mcap"):
        meta = read_metadata(path)
        assert meta["config_hash"] == config_hash
        assert int(meta["horizon"]) == 80 and float(meta["dt"]) == 1.0
    episode = read_episode(corpus / "ood1/ood1_000005.mcap")
    assert len(episode.cameras) == kit.tiny["views"]
    assert {c.width for c in episode.cameras} == {kit.tiny["width"]}
    assert sorted({f.t for f in episode.stream}) == [40, 80]
    assert episode.certificate.robustness >= 0.1 and episode.certificate.collision_free
