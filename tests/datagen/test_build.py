"""The corpus builder: determinism, resume after kill -9, the lock, config checks, split rules."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest

from datagen.build import BuildConfig, BuildError, BuildReport, Executor, build, build_lock
from datagen.release.verify import verify_corpus
from datagen.viewer_files import VIEWER_FILES
from schemas import stl
from schemas.episode import read_episode, read_metadata
from schemas.locks import LOCK_NAMES
from schemas.manifest import MANIFEST_NAME, load_manifest, sha256_file
from schemas.splits import EVAL_SPLITS, SPLIT_NAMES, in_val_share, split_spec
from tests.helpers import small_disk

STAGES = ("layout", "render", "plan", "stream", "encode", "write")
DOCS = Path(__file__).resolve().parents[2] / "docs"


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
    files = load_manifest(root).files
    assert len(files) == total + len(VIEWER_FILES)
    viewers = {e.path: e for e in files if not e.split}
    assert sorted(viewers) == sorted(VIEWER_FILES)
    for name, entry in viewers.items():  # the shipped files, as in docs/
        assert entry.sha256 == sha256_file(DOCS / name) == sha256_file(root / name)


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
    assert kit.hashes(tmp_path / "w1", splits) == kit.hashes(corpus, splits)


def test_same_seed_same_bytes_on_ray(kit, corpus: Path, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    splits = ("val", "ood3")
    # Without train, the training layouts follow the train split of the corpus the splits join
    # (here the session corpus's): as if added to it.
    config = kit.config(
        tmp_path / "ray", splits=splits, workers=2, executor=Executor.RAY, corpus_train=kit.episodes
    )
    report = build(config)
    assert report.built == kit.episodes * len(splits)
    assert kit.hashes(tmp_path / "ray", splits) == kit.hashes(corpus, splits)


def test_another_seed_gives_other_bytes(kit, corpus: Path, tmp_path: Path) -> None:
    out = tmp_path / "seed"
    build(kit.config(out, splits=("train",), episodes=2, seed=kit.seed + 1))
    ours, theirs = kit.hashes(out, ("train",)), kit.hashes(corpus, ("train",))
    assert set(ours) == {"train/train_000000.mcap", "train/train_000001.mcap"}
    assert all(ours[p] != theirs[p] for p in ours)
    assert (
        read_metadata(out / "train/train_000000.mcap")["layout_id"]
        != read_metadata(corpus / "train/train_000000.mcap")["layout_id"]
    )


def test_a_geometry_only_build_is_the_rendered_build_without_images(
    kit, corpus: Path, tmp_path: Path
) -> None:
    out = tmp_path / "geometry"
    splits = ("train", "test")
    result = kit.cli(
        "build", "--out", str(out), "--split", "train", "--episodes", str(kit.episodes),
        "--seed", str(kit.seed), "--workers", "1", "--no-render", "--quiet", *kit.tiny_args,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    build(kit.config(out, splits=("test",), render=False))
    manifest = load_manifest(out)
    assert manifest.config["render"] is False and load_manifest(corpus).config["render"] is True
    for split in splits:
        for path in sorted((out / split).glob("*.mcap")):
            geometry = read_episode(path)
            rendered = read_episode(corpus / split / path.name)
            assert geometry.geometry_only and geometry.stream == []
            assert geometry == replace(
                rendered, images={}, stream=[], config_hash=manifest.config["config_hash"]
            )
            assert path.stat().st_size < (corpus / split / path.name).stat().st_size
    report = verify_corpus(out)
    assert report.ok and report.episodes_decoded == kit.episodes * len(splits), report.format()
    pq = pytest.importorskip("pyarrow.parquet")
    from datagen.release.export import export_parquet

    export_parquet(out, splits=["train"])
    shard = next((out / "data").glob("train-*.parquet"))
    columns = pq.read_schema(shard).names
    assert "cameras" in columns and not any(c.startswith("image_") for c in columns)
    assert verify_corpus(out).ok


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


def test_workers_stop_when_the_builder_is_killed(kit, tmp_path: Path) -> None:
    """kill -9 of the builder alone (not its process group): its workers once went on
    writing episodes for about 2 s while the corpus lock was already free."""
    root = tmp_path / "orphaned"
    args = ["build", "--split", "all", "--episodes", str(kit.episodes), "--out", str(root)]
    args += ["--seed", str(kit.seed), "--workers", "2", "--quiet", *kit.tiny_args]
    proc = subprocess.Popen(
        [sys.executable, "-m", "datagen.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        _wait_for_episodes(root, proc, time.monotonic() + 240)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        at_kill = sorted(root.glob("*/*.mcap"))
        _wait_group_gone(proc.pid, time.monotonic() + 1.0)
        time.sleep(0.5)
        assert sorted(root.glob("*/*.mcap")) == at_kill, "an episode was written after the kill"
    finally:
        for pid in _live_members(proc.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait()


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
        args = ("build", "--split", "train", "--episodes", "1", "--out", str(root))
        result = kit.cli(*args, "--seed", str(kit.seed), "--quiet", *kit.tiny_args)
    assert result.returncode != 0
    lines = kit.error_lines(result.stderr)
    assert len(lines) == 1 and f"in use by PID {os.getpid()} (datagen build)" in lines[0], (
        result.stderr
    )
    assert "Traceback" not in result.stderr
    assert not (root / "train").exists()
    # Released: the next build goes ahead.
    assert build(config).built == 1


def test_a_symlinked_lock_file_is_refused_and_its_target_untouched(kit, tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("outside the corpus\n")
    root = tmp_path / "c"
    root.mkdir()
    for name in LOCK_NAMES:
        (root / name).symlink_to("../victim.txt")
    args = ("build", "--split", "train", "--episodes", "1", "--out", str(root))
    result = kit.cli(*args, "--seed", str(kit.seed), "--quiet", *kit.tiny_args)
    assert result.returncode != 0
    lines = kit.error_lines(result.stderr)
    assert len(lines) == 1 and "symbolic link" in lines[0], result.stderr
    assert victim.read_text() == "outside the corpus\n"
    assert not (root / "train").exists()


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


def test_splits_follow_their_layout_and_formula_rules(corpus: Path) -> None:
    train = _metadata(corpus, "train")
    train_layouts = {m["layout_id"] for m in train}
    train_formulas = {m["formula"] for m in train}
    train_templates = {m["template_id"] for m in train}
    assert len(train_layouts) == 2  # six episodes, four per layout block
    assert not any(in_val_share(f) for f in train_formulas)
    for split in SPLIT_NAMES:
        meta = _metadata(corpus, split)
        spec = split_spec(split)
        assert {m["layout_family"] for m in meta} == {spec.family}
        if split == "train":
            continue
        layouts = [m["layout_id"] for m in meta]
        if spec.layouts == "train":  # val, test: the same layout blocks as train
            assert layouts == [m["layout_id"] for m in train], split
        else:
            assert not set(layouts) & train_layouts, split
        assert not {m["formula"] for m in meta} & train_formulas, split
        if split in EVAL_SPLITS:
            assert not {m["template_id"] for m in meta} & train_templates, split
    assert all(in_val_share(m["formula"]) for m in _metadata(corpus, "val"))
    assert {m["template_id"].split("/", 1)[0] for m in _metadata(corpus, "val")} == {"train"}


def test_train_blocks_cycle_through_the_training_layouts(kit, tmp_path: Path) -> None:
    # Six episodes in blocks of two on two layouts: blocks 0, 1, 2 on layouts 0, 1, 0.
    root = tmp_path / "cycle"
    config = kit.config(root, splits=("train", "test"), seed=kit.seed + 11, train_layouts=2)
    config = replace(config, episodes_per_layout=2)
    assert build(config).built == 12
    train, test = _metadata(root, "train"), _metadata(root, "test")
    first, second = train[0]["layout_id"], train[2]["layout_id"]
    assert first != second
    assert [m["layout_id"] for m in train] == [first] * 2 + [second] * 2 + [first] * 2
    assert [m["layout_id"] for m in test] == [m["layout_id"] for m in train]
    assert not {m["formula"] for m in train} & {m["formula"] for m in test}
    assert {m["template_id"].split("/", 1)[0] for m in test} == {"heldout"}
    assert {m["template_id"].split("/", 1)[0] for m in train} == {"train"}
    assert load_manifest(root).config["train_layouts"] == 2
    # More train episodes leave the built ones as they are; the blocks go on cycling.
    before = kit.hashes(root, ("train",))
    report = build(replace(config, splits=("train",), episodes=7))
    assert (report.built, report.skipped) == (1, 6)
    assert _metadata(root, "train")[6]["layout_id"] == second
    assert {p: d for p, d in kit.hashes(root, ("train",)).items() if p in before} == before


def test_layout_groups_and_the_training_layout_count() -> None:
    config = BuildConfig(episodes=40, episodes_per_layout=4, train_layouts=3)
    assert config.layouts_in_train == 3 and config.train_blocks == 10
    assert [config.layout_group("train", i) for i in range(0, 40, 4)] == [0, 1, 2] * 3 + [0]
    assert [config.layout_group("test", i) for i in (0, 3, 4, 12)] == [0, 0, 1, 0]
    assert [config.layout_group("ood0", i) for i in (0, 3, 4, 12)] == [0, 0, 1, 3]
    # The preset's value, lowered to what a small train split holds.
    assert BuildConfig(preset="cpu").layouts_in_train == 20
    assert BuildConfig(preset="v1").layouts_in_train == 100
    assert BuildConfig(episodes=6, episodes_per_layout=4).layouts_in_train == 2
    assert BuildConfig(preset="cpu").content()["train_layouts"] == 20
    with pytest.raises(ValueError, match="--train-layouts must be at least 1"):
        BuildConfig(train_layouts=0)
    with pytest.raises(ValueError, match=r"at most 250\); lower it"):
        BuildConfig(preset="cpu", train_layouts=251)
    assert BuildConfig(preset="cpu", train_layouts=250).layouts_in_train == 250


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


def test_a_full_disk_ends_the_build_in_one_line(kit, tmp_path: Path) -> None:
    """On a 200 kB disk the episode writer's OSError 28 came out as a traceback."""
    small_disk.require()
    disk = tmp_path / "disk"
    argv = ["build", "--split", "train", "--episodes", "2", "--out", str(disk / "c")]
    argv += ["--seed", str(kit.seed), "--quiet", "--workers", "1", *kit.tiny_args]
    script = (
        "import subprocess, sys\n"
        f"r = subprocess.run([sys.executable, '-m', 'datagen.cli', *{argv!r}])\n"
        "sys.exit(r.returncode)\n"
    )
    result = small_disk.run(disk, "200k", script)
    assert result.returncode == 2, result.stderr[-2000:]
    lines = kit.error_lines(result.stderr)
    assert len(lines) == 1 and "no space left" in lines[0], result.stderr[-2000:]


def test_a_copy_in_a_split_folder_is_left_out_of_the_manifest(kit, corpus_copy: Path) -> None:
    """'train/train_000000 (copy).mcap' made the build trace back after building, with no
    manifest written."""
    copy = corpus_copy / "train" / "train_000000 (copy).mcap"
    shutil.copy(corpus_copy / "train" / "train_000000.mcap", copy)
    (corpus_copy / MANIFEST_NAME).unlink()
    report = build(kit.config(corpus_copy))
    assert report.manifest is not None and report.built == 0
    listed = {e.path for e in load_manifest(corpus_copy).files}
    assert "train/train_000000.mcap" in listed and not any("copy" in p for p in listed)
    problems = verify_corpus(corpus_copy).problems
    assert problems == ["train/train_000000 (copy).mcap: on disk but not in the manifest"]
