"""``datagen verify``: a clean corpus passes; damaged, missing, extra, forged, leaked files fail.

The split rules are checked by tampering with a copy of the session corpus: an episode moved
to a split whose rule it breaks must be reported as exactly that problem.
"""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from datagen.release.croissant import CROISSANT_NAME
from datagen.release.publish import PublishError, publish
from datagen.release.verify import verify_corpus
from datagen.viewer_files import VIEWER_FILES
from schemas.episode import read_episode, write_episode
from schemas.manifest import (
    MANIFEST_NAME,
    FileEntry,
    load_manifest,
    save_manifest,
    sha256_file,
)
from schemas.splits import SPLIT_NAMES
from tests.helpers import fuzz_kit
from tests.helpers.lock_holder import held

TARGET = "train/train_000003.mcap"


def _problems_naming(report, rel: str) -> list[str]:
    return [p for p in report.problems if rel in p]


def test_a_clean_corpus_passes(kit, corpus: Path) -> None:
    report = verify_corpus(corpus)
    assert report.ok, report.format()
    total = kit.episodes * len(SPLIT_NAMES)
    assert report.episodes_decoded == total
    assert report.files_checked == total + len(VIEWER_FILES)  # and the viewer files
    assert set(report.counts) == set(SPLIT_NAMES)
    assert all(sum(c.values()) == kit.episodes for c in report.counts.values())
    result = kit.cli("verify", str(corpus), "--workers", "2", "--quiet")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 problem(s)" in result.stdout


def test_a_truncated_file_is_found(kit, corpus_copy: Path) -> None:
    path = corpus_copy / TARGET
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    report = verify_corpus(corpus_copy)
    assert _problems_naming(report, TARGET) and f"manifest says {len(data)}" in report.format()
    result = kit.cli("verify", str(corpus_copy), "--workers", "1", "--quiet")
    assert result.returncode == 1
    assert TARGET in result.stdout


def test_a_truncated_file_listed_with_its_new_size_does_not_decode(kit, corpus_copy: Path) -> None:
    path = corpus_copy / TARGET
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 100])
    kit.refresh_entry(corpus_copy, TARGET)
    report = verify_corpus(corpus_copy, workers=2)
    found = _problems_naming(report, TARGET)
    assert found and any("truncated" in p or "MCAP" in p for p in found), report.format()
    assert report.episodes_decoded == kit.episodes * len(SPLIT_NAMES) - 1


def test_a_flipped_byte_is_found(kit, corpus_copy: Path) -> None:
    path = corpus_copy / TARGET
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    report = verify_corpus(corpus_copy)
    found = _problems_naming(report, TARGET)
    assert any("sha256 differs" in p for p in found), report.format()
    assert any("CRC" in p for p in found), report.format()  # the decoder sees it too
    result = kit.cli("verify", str(corpus_copy), "--workers", "1", "--quiet")
    assert result.returncode == 1
    assert f"{TARGET}: sha256 differs" in result.stdout


def test_forged_indexes_with_valid_checksums_are_found(kit, corpus_copy: Path) -> None:
    """Index fields forged, every CRC and the manifest's SHA-256 recomputed: each file still
    decodes with the MCAP reader, but the indexes the loader follows are wrong (verify once
    reported 0 problems and publish published)."""
    forged = {
        "train/train_000001.mcap": "chunk_index[0].uncompressed_size",
        "train/train_000002.mcap": "chunk_index[1].message_start_time",
        "train/train_000003.mcap": "chunk_index[0].message_index_offsets[1].channel",
        "train/train_000004.mcap": "message_index[0][0].offset",
        "train/train_000005.mcap": "statistics[0].message_count",
    }
    for rel, name in forged.items():
        path = corpus_copy / rel
        data = path.read_bytes()
        field = fuzz_kit.field_named(data, name)
        value = field.get(data) + (7 if field.fmt == "H" else 1 << 40)
        path.write_bytes(fuzz_kit.forge(data, field, value))
        kit.refresh_entry(corpus_copy, rel)
    report = verify_corpus(corpus_copy, workers=2)
    for rel, name in forged.items():
        assert _problems_naming(report, rel), f"{name} forged in {rel}: {report.format()}"
    assert report.episodes_decoded == kit.episodes * len(SPLIT_NAMES) - len(forged)
    with pytest.raises(PublishError, match="refusing to publish"):
        publish(corpus_copy, str(corpus_copy.parent / "public"), progress=False)
    assert not (corpus_copy.parent / "public").exists()


def test_a_formula_the_parser_refuses_is_a_problem_not_a_crash(
    kit, corpus_copy: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import datagen.release.verify

    real = datagen.release.verify.read_episode
    deep = "(" * 330 + "agent in A" + ")" * 330  # once a RecursionError that stopped verify

    def read(path, **kw):  # type: ignore[no-untyped-def]
        ep = real(path, **kw)
        return replace(ep, formula=deep) if str(path).endswith(TARGET) else ep

    monkeypatch.setattr(datagen.release.verify, "read_episode", read)
    report = verify_corpus(corpus_copy)
    found = _problems_naming(report, TARGET)
    assert any("formula does not parse" in p and "nests deeper" in p for p in found), found
    assert report.episodes_decoded == kit.episodes * len(SPLIT_NAMES)


def test_a_missing_and_an_extra_file_are_found(corpus_copy: Path) -> None:
    (corpus_copy / TARGET).unlink()
    shutil.copy(corpus_copy / "val/val_000001.mcap", corpus_copy / "val/val_000099.mcap")
    report = verify_corpus(corpus_copy)
    assert f"{TARGET}: listed in the manifest but missing" in report.problems
    assert "val/val_000099.mcap: on disk but not in the manifest" in report.problems
    assert any(p.startswith("split train is incomplete") for p in report.problems)
    assert not any("val" in p for p in report.problems[2:]), report.format()


def test_a_changed_or_unlisted_viewer_file_is_found(kit, corpus_copy: Path) -> None:
    layout, blueprint = VIEWER_FILES
    text = (corpus_copy / layout).read_text()
    (corpus_copy / layout).write_text(text.replace('"pointSize": 3', '"pointSize": 9'))
    assert len(text) == len((corpus_copy / layout).read_text())
    kit.drop_entry(corpus_copy, blueprint)
    report = verify_corpus(corpus_copy)
    assert report.problems == [
        f"{layout}: sha256 differs from the manifest (file changed)",
        f"{blueprint}: on disk but not in the manifest",
    ], report.format()


def test_a_gap_in_the_indices_is_found(kit, corpus_copy: Path) -> None:
    (corpus_copy / "ood1/ood1_000002.mcap").unlink()
    kit.drop_entry(corpus_copy, "ood1/ood1_000002.mcap")
    report = verify_corpus(corpus_copy)
    assert any("split ood1 is incomplete" in p and "ood1_000002" in p for p in report.problems)
    assert any("split ood1 subsets are unbalanced" in p for p in report.problems)


def test_a_tampered_certificate_is_found(kit, corpus_copy: Path) -> None:
    path = corpus_copy / TARGET
    episode = read_episode(path)
    forged = replace(episode.certificate, robustness=episode.certificate.robustness + 0.5)
    write_episode(path, replace(episode, certificate=forged))
    kit.refresh_entry(corpus_copy, TARGET)  # a consistent manifest: only the contents are wrong
    report = verify_corpus(corpus_copy)
    found = _problems_naming(report, TARGET)
    assert len(report.problems) == 1 and "stored certificate differs" in found[0], report.format()


def test_a_tampered_trajectory_is_found(kit, corpus_copy: Path) -> None:
    path = corpus_copy / TARGET
    episode = read_episode(path)
    trajectory = np.array(episode.trajectory)
    trajectory[40, 0] += 2.0  # a 2 m jump: more than d_max, whatever the obstacles
    write_episode(path, replace(episode, trajectory=trajectory))
    kit.refresh_entry(corpus_copy, TARGET)
    report = verify_corpus(corpus_copy)
    found = _problems_naming(report, TARGET)
    assert any("expert fails its certificate" in p and "feasible False" in p for p in found)
    assert any("stored certificate differs" in p for p in found), report.format()


def _relabel(kit, root: Path, source: str, split: str, index: int, **changes: object) -> str:
    """Store the episode ``source`` as episode ``index`` of ``split`` (metadata to match)."""
    episode = read_episode(root / source)
    episode_id = f"{split}_{index:06d}"
    rel = f"{split}/{episode_id}.mcap"
    write_episode(root / rel, replace(episode, split=split, episode_id=episode_id, **changes))
    kit.refresh_entry(root, rel, subset=episode.subset)
    return rel


def test_the_split_rules_hold_in_a_clean_corpus(corpus: Path) -> None:
    report = verify_corpus(corpus)
    assert report.ok and not report.notes, report.format()
    meta = {
        s: [read_episode(p, stream=False) for p in (corpus / s).glob("*.mcap")] for s in SPLIT_NAMES
    }
    layouts = {s: {e.layout_id for e in eps} for s, eps in meta.items()}
    formulas = {s: {e.formula for e in eps} for s, eps in meta.items()}
    # val and test are on the training layouts; ood0 on new id layouts.
    assert layouts["test"] <= layouts["train"] and layouts["val"] <= layouts["train"]
    assert not layouts["ood0"] & layouts["train"]
    assert {e.layout_family for e in meta["ood0"]} == {"id"}
    for split in SPLIT_NAMES[1:]:
        assert not formulas[split] & formulas["train"], split


def test_a_test_episode_on_a_layout_not_in_train_is_found(kit, corpus_copy: Path) -> None:
    # An ood0 episode (id family, held-out template) passes every rule of test but one.
    moved = _relabel(kit, corpus_copy, "ood0/ood0_000001.mcap", "test", 6)
    layout = read_episode(corpus_copy / moved, stream=False).layout_id
    report = verify_corpus(corpus_copy)
    assert report.problems == [
        f"split test has 1 layout(s) that are not train layouts, e.g. {layout}"
    ], report.format()
    result = kit.cli("verify", str(corpus_copy), "--workers", "1", "--quiet")
    assert result.returncode == 1 and "not train layouts" in result.stdout


def test_a_test_episode_on_another_layout_under_a_train_layout_id_is_found(
    kit, corpus_copy: Path
) -> None:
    # The id is a train layout's, the geometry is not: the id alone proves nothing.
    train_layout = read_episode(corpus_copy / "train/train_000000.mcap", stream=False).layout_id
    moved = _relabel(kit, corpus_copy, "ood0/ood0_000001.mcap", "test", 6, layout_id=train_layout)
    report = verify_corpus(corpus_copy)
    assert report.problems == [
        f"{moved}: layout {train_layout} differs from the layout of that id in "
        "train/train_000000.mcap"
    ], report.format()


def test_a_test_formula_seen_in_train_is_found(kit, corpus_copy: Path) -> None:
    # A train episode stored as a test one: a train layout (allowed), a train formula (not).
    moved = _relabel(kit, corpus_copy, "train/train_000001.mcap", "test", 6)
    formula = read_episode(corpus_copy / moved, stream=False).formula
    report = verify_corpus(corpus_copy)
    assert f"split test has 1 canonical formula(s) seen in train, e.g. {formula}" in (
        report.problems
    )
    assert not any("layout" in p for p in report.problems), report.format()
    assert any(f"{moved}: template" in p and "'heldout' pool" in p for p in report.problems)


def test_a_held_out_window_beyond_the_training_lengths_is_found(kit, corpus_copy: Path) -> None:
    rel = "test/test_000000.mcap"  # index 0: single-F, a held-out single-F template
    episode = read_episode(corpus_copy / rel)
    assert episode.template_id == "heldout/single-F/00", episode.template_id
    zone = episode.formula.rsplit("agent in ", 1)[1].rstrip(")")
    write_episode(corpus_copy / rel, replace(episode, formula=f"F[0,80](agent in {zone})"))
    kit.refresh_entry(corpus_copy, rel)
    found = _problems_naming(verify_corpus(corpus_copy), rel)
    assert f"{rel}: formula is not one that template heldout/single-F/00 draws" in found
    assert (
        f"{rel}: window F[0,80] of length 80 lies outside the training lengths of single-F F "
        "windows (3..45)"
    ) in found


def test_a_val_formula_seen_in_train_is_found(kit, corpus_copy: Path) -> None:
    moved = _relabel(kit, corpus_copy, "train/train_000001.mcap", "val", 6)
    formula = read_episode(corpus_copy / moved, stream=False).formula
    report = verify_corpus(corpus_copy)
    assert sorted(report.problems) == sorted(
        [
            f"split val has 1 canonical formula(s) seen in train, e.g. {formula}",
            f"{moved}: formula lies outside the validation share of the training pool, "
            "which split 'val' does not draw from",
        ]
    ), report.format()


def test_a_train_episode_copied_into_ood0_is_found(kit, corpus_copy: Path) -> None:
    leaked = "ood0/ood0_000006.mcap"
    shutil.copy(corpus_copy / "train/train_000001.mcap", corpus_copy / leaked)
    subset = read_episode(corpus_copy / leaked, stream=False).subset
    kit.refresh_entry(corpus_copy, leaked, subset=subset)
    report = verify_corpus(corpus_copy)
    found = _problems_naming(report, leaked)
    assert any("episode of split 'train' stored under 'ood0'" in p for p in found)
    assert any("does not match the file name" in p for p in found)
    assert any(p.startswith("split ood0 shares 1 layout(s) with train") for p in report.problems)
    assert any("split ood0 has 1 canonical formula(s) seen in train" in p for p in report.problems)


def test_without_train_the_split_rules_are_a_note(kit, corpus_copy: Path) -> None:
    for path in (corpus_copy / "train").glob("*.mcap"):
        path.unlink()
        kit.drop_entry(corpus_copy, f"train/{path.name}")
    report = verify_corpus(corpus_copy)
    assert report.ok, report.format()
    assert len(report.notes) == 1 and "no train split" in report.notes[0]
    assert f"note: {report.notes[0]}" in report.format()


def test_a_layout_of_the_wrong_family_is_found(kit, corpus_copy: Path) -> None:
    # An ood2 episode relabelled as an ood0 episode of the id family: the geometry gives it away.
    moved = _relabel(kit, corpus_copy, "ood2/ood2_000001.mcap", "ood0", 6, layout_family="id")
    report = verify_corpus(corpus_copy)
    found = _problems_naming(report, moved)
    assert len(report.problems) == len(found) == 1, report.format()
    assert "needs family 'id'" in found[0] and "geometry says 'ood2'" in found[0]


def test_a_damaged_manifest_is_reported(corpus_copy: Path) -> None:
    (corpus_copy / MANIFEST_NAME).write_text("{ not json")
    report = verify_corpus(corpus_copy)
    assert not report.ok and "manifest is not valid JSON" in report.problems[0]


def test_a_missing_folder_is_an_error(kit, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no corpus folder"):
        verify_corpus(tmp_path / "absent")


@pytest.mark.parametrize(
    "rel",
    [
        "extra.mcap",
        "train/foo.mcap",
        "train/train_abc.mcap",
        "train/train_99999999999.mcap",
        "train/test_000001.mcap",
    ],
)
def test_a_listed_file_with_an_odd_name_is_one_problem(kit, corpus_copy: Path, rel: str) -> None:
    """Each of these names once crashed verify (ValueError, IndexError), or built
    set(range(max + 1)) from an 11-digit index."""
    shutil.copy(corpus_copy / TARGET, corpus_copy / rel)
    manifest = load_manifest(corpus_copy)
    path = corpus_copy / rel
    entry = FileEntry(rel, path.stat().st_size, sha256_file(path), "train", "single-F")
    save_manifest(corpus_copy, replace(manifest, files=[*manifest.files, entry]))
    report = verify_corpus(corpus_copy)
    named = _problems_naming(report, rel)
    assert len(named) == 1 and "listed as an episode, but" in named[0], report.format()
    assert report.episodes_decoded == kit.episodes * len(SPLIT_NAMES)
    result = kit.cli("verify", str(corpus_copy), "--workers", "1", "--quiet")
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr


def test_unlisted_files_are_reported_and_fix_removes_them(kit, corpus_copy: Path) -> None:
    """kill -9 of a publish or a build left hidden .NAME.XXXX.tmp files that verify ignored,
    and unlisted copies under any name but <split>_*.mcap went unseen."""
    planted = [
        "train/.train_000001.mcap.k2j3h4.tmp",
        f".{MANIFEST_NAME}.a1b2c3.tmp",
        "train/train_000000 (copy).mcap",
        "val/notes.txt",
        "data/train-00000-of-00009.parquet",
    ]
    for rel in planted:
        (corpus_copy / rel).parent.mkdir(parents=True, exist_ok=True)
        (corpus_copy / rel).write_bytes(b"stale")
    (corpus_copy / "ood1" / "elsewhere").symlink_to(corpus_copy / "train")
    report = verify_corpus(corpus_copy)
    unlisted = sorted(p.split(":")[0] for p in report.problems if "not in the manifest" in p)
    assert unlisted == sorted([*planted, "ood1/elsewhere"]), report.format()
    assert any("interrupted write" in p for p in _problems_naming(report, planted[0]))
    result = kit.cli("verify", str(corpus_copy), "--fix", "--workers", "1", "--quiet")
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.count("removed (not in the manifest)") == len(planted) + 1
    assert not any((corpus_copy / rel).exists() for rel in planted)
    assert (corpus_copy / "train" / "train_000000.mcap").is_file()  # the link, not its target
    assert verify_corpus(corpus_copy).ok


def test_verify_refuses_a_corpus_a_writer_holds(kit, corpus_copy: Path) -> None:
    with held(corpus_copy, "datagen build") as pid:
        result = kit.cli("verify", str(corpus_copy), "--workers", "1", "--quiet")
    lines = kit.error_lines(result.stderr)
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert f"in use by PID {pid} (datagen build)" in lines[0]


def test_a_croissant_nested_200000_deep_is_a_problem(kit, corpus_copy: Path) -> None:
    """RecursionError in verify."""
    path = corpus_copy / CROISSANT_NAME
    path.write_text("[" * 200_000 + "]" * 200_000)
    manifest = load_manifest(corpus_copy)
    entry = FileEntry(CROISSANT_NAME, path.stat().st_size, sha256_file(path))
    save_manifest(corpus_copy, replace(manifest, files=[*manifest.files, entry]))
    report = verify_corpus(corpus_copy)
    assert any("nests too deeply" in p for p in report.problems), report.format()


def test_a_padded_stream_frame_is_one_problem(kit, corpus_copy: Path) -> None:
    """Stream JPEGs padded with 40 MiB of zeros once passed verify (0 problems, 2.7 GB)."""
    path = corpus_copy / TARGET
    fuzz_kit.write_padded(path, read_episode(path), {0: 40 << 20, 1: 40 << 20})
    kit.refresh_entry(corpus_copy, TARGET)
    report = verify_corpus(corpus_copy)
    found = _problems_naming(report, f"{TARGET}: ")
    assert len(found) == 1 and "at most" in found[0] and "\n" not in found[0], report.format()
    assert report.episodes_decoded == kit.episodes * len(SPLIT_NAMES) - 1
