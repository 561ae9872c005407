"""Predictions files: written from any predictor, scored by ``smsp eval --predictions`` with the
figures of the predictor itself; bad files refused in one line."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from datagen.build import BuildConfig, build
from models.cli import main
from models.evaluate import EvalError, evaluate
from models.predict import (
    PredictionsError,
    PredictionsPredictor,
    load_predictions,
    predict_to_file,
    write_predictions,
)
from models.predictors import ExpertPredictor, StandStillPredictor, make_predictor
from schemas.episode import read_episode

SPLITS = ("test", "ood1")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real corpus: train 4 (for retrieval), test 3, ood1 2, tiny views."""
    root = tmp_path_factory.mktemp("predictions") / "corpus"
    for split, n in (("train", 4), ("test", 3), ("ood1", 2)):
        config = BuildConfig(
            out=root, splits=(split,), episodes=n, seed=5, views=4, height=48, width=72,
            frame_stride=80, episodes_per_layout=4, workers=1, progress=False,
        )  # fmt: skip
        build(config)
    return root


def _figures(result) -> dict:
    """results.json without the two fields that name where the trajectories came from."""
    data = result.to_dict() if not isinstance(result, dict) else result
    return {k: v for k, v in data.items() if k not in ("predictor", "checkpoint")}


@pytest.mark.parametrize("suffix", [".npz", ".parquet"])
@pytest.mark.parametrize("kind", ["expert", "retrieval"])
def test_scoring_the_exported_file_gives_the_predictors_figures(corpus, tmp_path, kind, suffix):
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    predictor = make_predictor(kind, data_root=corpus)
    path = predict_to_file(predictor, corpus, tmp_path / f"p{suffix}", SPLITS)
    direct = evaluate(predictor, corpus, splits=SPLITS, progress=False)
    scored = evaluate(PredictionsPredictor(path), corpus, splits=SPLITS, progress=False)
    assert _figures(scored) == _figures(direct)
    assert scored.checkpoint == str(path) and scored.predictor == "p"
    loaded = load_predictions(path)
    assert sorted(loaded) == [f"ood1_{i:06d}" for i in range(2)] + [
        f"test_{i:06d}" for i in range(3)
    ]
    ep = read_episode(corpus / "test" / "test_000001.mcap", stream=False)
    if kind == "expert":
        np.testing.assert_array_equal(loaded["test_000001"], ep.trajectory)  # exact, float64
        assert scored.rate("success")["test"]["all"] == 100.0


def test_the_cli_round_trip_writes_identical_results(corpus, tmp_path, capsys):
    preds = tmp_path / "retrieval.npz"
    assert main(["predict", "--predictor", "retrieval", str(corpus), "--split",
                 "test,ood1", "--out", str(preds), "--quiet"]) == 0  # fmt: skip
    assert capsys.readouterr().out.strip() == (
        f"wrote 5 Retrieval trajectories of test, ood1 to {preds}"
    )
    common = ["eval", str(corpus), "--split", "test,ood1", "--tsp", "--quiet"]
    assert main([*common, "--predictor", "retrieval", "--out", str(tmp_path / "a")]) == 0
    assert main([*common, "--predictions", str(preds), "--name", "Retrieval",
                 "--out", str(tmp_path / "b")]) == 0  # fmt: skip
    a = json.loads((tmp_path / "a" / "results.json").read_text())
    b = json.loads((tmp_path / "b" / "results.json").read_text())
    assert _figures(a) == _figures(b) and b["predictor"] == "Retrieval"
    assert b["tsp"] is not None
    assert (tmp_path / "a" / "results.md").read_text() == (
        tmp_path / "b" / "results.md"
    ).read_text()
    written = preds.read_bytes()
    predict_to_file(make_predictor("retrieval", data_root=corpus), corpus, preds, SPLITS)
    assert preds.read_bytes() == written  # the same predictions, the same bytes


def _expert(corpus: Path, splits=SPLITS) -> dict[str, np.ndarray]:
    out = {}
    for split in splits:
        for path in sorted((corpus / split).glob("*.mcap")):
            out[path.stem] = read_episode(path, stream=False).trajectory.copy()
    return out


def _eval_error(corpus: Path, path: Path, capsys, *extra: str) -> str:
    code = main(["eval", str(corpus), "--split", "test,ood1", "--predictions",
                 str(path), "--quiet", *extra])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_missing_extra_and_short_entries_are_named_in_one_line(corpus, tmp_path, capsys):
    preds = _expert(corpus)
    for key in ("test_000000", "test_000002", "ood1_000001"):
        del preds[key]
    preds["val_000007"] = preds["test_000001"]
    preds["test_000001"] = preds["test_000001"][1:]  # 80 poses: pose 0 left out
    path = write_predictions(tmp_path / "p.npz", preds)
    line = _eval_error(corpus, path, capsys)
    assert "3 missing: ood1_000001, test_000000, test_000002" in line
    assert "1 not in the evaluated splits test, ood1: val_000007" in line
    assert "test_000001 (shape (80, 3), expected (81, 3))" in line
    # Past --limit an episode of an evaluated split may be there: it is not scored.
    full = write_predictions(tmp_path / "full.npz", _expert(corpus, ["test"]))
    assert main(["eval", str(corpus), "--split", "test", "--limit", "1",
                 "--predictions", str(full), "--quiet"]) == 0  # fmt: skip
    assert "| full | strict |" in capsys.readouterr().out


def _raw_npz(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return path


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array, allow_pickle=True)
    return buf.getvalue()


def test_malformed_and_duplicated_entries_are_named(corpus, tmp_path, capsys):
    good = _expert(corpus)
    members = {f"{k}.npy": _npy(v) for k, v in good.items()}
    members["test_000000.npy"] = _npy(good["test_000000"].astype(np.int64))
    bad = good["test_000001"].copy()
    bad[5, 0] = np.nan
    members["test_000001.npy"] = _npy(bad)
    members["test_000002.npy"] = _npy(np.zeros((81, 2)))
    members["ood1_000000.npy"] = _npy(np.array([{"x": 1}], dtype=object))
    path = _raw_npz(tmp_path / "bad.npz", members)
    line = _eval_error(corpus, path, capsys)
    assert "4 malformed:" in line
    assert "test_000000 (dtype int64, expected float32 or float64)" in line
    assert "test_000001 (non-finite values)" in line
    assert "test_000002 (shape (81, 2), expected (T+1, 3))" in line
    assert "ood1_000000 (" in line
    duplicated = _raw_npz(tmp_path / "dup.npz", {f"{k}.npy": _npy(v) for k, v in good.items()})
    with zipfile.ZipFile(duplicated, "a") as archive, pytest.warns(UserWarning, match="Duplicate"):
        archive.writestr("test_000000.npy", _npy(good["test_000000"]))
    assert "1 duplicated: test_000000" in _eval_error(corpus, duplicated, capsys)


def test_unreadable_files_and_options_are_one_line_errors(corpus, tmp_path, capsys):
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    junk = _eval_error(corpus, tmp_path / "junk.npz", capsys)
    assert "not a readable .npz predictions file" in junk
    assert "no predictions file at" in _eval_error(corpus, tmp_path / "none.npz", capsys)
    (tmp_path / "p.csv").write_text("x")
    assert "must be a .npz or .parquet file" in _eval_error(corpus, tmp_path / "p.csv", capsys)
    ok = write_predictions(tmp_path / "ok.npz", _expert(corpus))
    line = _eval_error(corpus, ok, capsys, "--predictor", "expert")
    assert "give no --predictor or --checkpoint" in line
    with pytest.raises(PredictionsError, match="malformed"):
        write_predictions(tmp_path / "w.npz", {"test_000000": np.zeros((81, 4))})


def test_parquet_predictions_are_checked_alike(corpus, tmp_path, capsys):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    good = _expert(corpus)
    ids = list(good) + ["test_000000"]
    poses = [v.tolist() for v in good.values()] + [good["test_000000"].tolist()]
    poses[1] = [[1.0, 2.0]] * 81
    pq.write_table(pa.table({"episode_id": ids, "poses": poses}), tmp_path / "p.parquet")
    line = _eval_error(corpus, tmp_path / "p.parquet", capsys)
    assert "1 duplicated: test_000000" in line
    assert f"{ids[1]} (" in line and "malformed" in line
    pq.write_table(pa.table({"episode_id": ids}), tmp_path / "q.parquet")
    assert "needs the columns episode_id and poses" in _eval_error(
        corpus, tmp_path / "q.parquet", capsys
    )


def test_a_predictions_file_scores_like_any_predictor(corpus, tmp_path):
    starts = {
        k: np.repeat(v[:1], len(v), axis=0) for k, v in _expert(corpus).items()
    }  # standing still, written by hand
    path = write_predictions(tmp_path / "still.npz", starts)
    by_hand = evaluate(
        PredictionsPredictor(path, name="Stand-still"), corpus, SPLITS, progress=False
    )
    builtin = evaluate(StandStillPredictor(), corpus, SPLITS, progress=False)
    assert by_hand.to_dict() == {**builtin.to_dict(), "checkpoint": str(path)}
    assert (
        evaluate(ExpertPredictor(), corpus, SPLITS, progress=False).rate("success")["test"]["all"]
        == 100.0
    )
    with pytest.raises(EvalError):
        evaluate(PredictionsPredictor(path), corpus, ["nope"], progress=False)


def _npy_header(shape: tuple[int, ...]) -> bytes:
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        out, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return out.getvalue()


def _bomb(path: Path, name: str, shape: tuple[int, int], zeros: int) -> Path:
    """An .npz whose member ``name`` declares ``shape`` and holds ``zeros`` zero bytes,
    deflated (a few KB on disk)."""
    archive = zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED)
    with archive, archive.open(f"{name}.npy", "w", force_zip64=True) as fh:
        fh.write(_npy_header(shape))
        block = bytes(1 << 20)
        for _ in range(zeros >> 20):
            fh.write(block)
    return path


def test_a_member_declaring_gigabytes_is_refused_before_it_is_read(tmp_path):
    """A 0.9 MB .npz took smsp eval to 1.3 GB, a header of (1e11, 3) to MemoryError."""
    big = _bomb(tmp_path / "big.npz", "test_000000", (4_000_000, 3), 96 << 20)
    assert big.stat().st_size < 1 << 20
    with pytest.raises(PredictionsError, match="declares .* bytes, more than"):
        load_predictions(big)
    huge = _bomb(tmp_path / "huge.npz", "test_000000", (100_000_000_000, 3), 0)
    with pytest.raises(PredictionsError, match=r"more than 100000 poses"):
        load_predictions(huge)
    # Only the episodes scored are read: the bomb under another id costs nothing.
    with zipfile.ZipFile(big, "a", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("test_000001.npy", _npy_header((81, 3)) + bytes(81 * 3 * 8))
    assert set(load_predictions(big, ["test_000001"])) == {"test_000001"}


@pytest.mark.parametrize("damage", ["encrypted", "method 98", "not utf-8"])
def test_foreign_npz_members_are_one_line_errors(tmp_path, damage):
    path = write_predictions(tmp_path / "p.npz", {"test_000000": np.zeros((81, 3))})
    raw = bytearray(path.read_bytes())
    central = raw.rfind(b"PK\x01\x02")
    local = raw.find(b"PK\x03\x04")
    if damage == "encrypted":
        raw[central + 8] |= 0x01
        raw[local + 6] |= 0x01
    elif damage == "method 98":
        raw[central + 10 : central + 12] = (98).to_bytes(2, "little")
        raw[local + 8 : local + 10] = (98).to_bytes(2, "little")
    else:
        raw[central + 8 : central + 10] = (
            int.from_bytes(raw[central + 8 : central + 10], "little") | 0x800
        ).to_bytes(2, "little")
        name_at = central + 46
        raw[name_at] = 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(PredictionsError) as info:
        load_predictions(path)
    assert "\n" not in str(info.value)


def test_parquet_rows_past_the_pose_limit_and_ids_not_utf8_are_refused(tmp_path):
    """A 5.7 KB Parquet row of 5 M poses took smsp eval to 1.8 GB; ids that are not UTF-8
    traced back."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    long = pa.array([[[0.0, 0.0, 0.0]] * 200_000], type=pa.list_(pa.list_(pa.float64())))
    table = pa.table({"episode_id": ["test_000000"], "poses": long})
    pq.write_table(table, tmp_path / "long.parquet", compression="zstd")
    with pytest.raises(PredictionsError, match="more than 100000"):
        load_predictions(tmp_path / "long.parquet")
    data = b"\xff\xfe"
    ids = pa.Array.from_buffers(
        pa.string(), 1, [None, pa.py_buffer(np.array([0, 2], np.int32)), pa.py_buffer(data)]
    )
    poses = pa.array([[[0.0, 0.0, 0.0]] * 81], type=pa.list_(pa.list_(pa.float64())))
    pq.write_table(pa.table({"episode_id": ids, "poses": poses}), tmp_path / "ids.parquet")
    with pytest.raises(PredictionsError, match="not UTF-8"):
        load_predictions(tmp_path / "ids.parquet")
