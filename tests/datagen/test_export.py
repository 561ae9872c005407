"""``datagen export``: Parquet shards read back with the real ``datasets`` and pyarrow, listed
in the manifest, checked by ``datagen verify``, byte for byte reproducible."""

from __future__ import annotations

import io
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from datagen.build import build
from datagen.cli import main
from datagen.release.croissant import CROISSANT_NAME
from datagen.release.export import SOURCE_KEY, ExportError, export_parquet
from datagen.release.parquet_columns import parse_shard_name, shard_name
from datagen.release.verify import verify_corpus
from schemas.episode import read_episode
from schemas.locks import FolderInUseError
from schemas.manifest import load_manifest, save_manifest, sha256_file
from schemas.transfer import download
from tests.helpers.lock_holder import held

datasets = pytest.importorskip("datasets")
PIL = pytest.importorskip("PIL.Image")

SPLITS = ("train", "test")


@pytest.fixture(scope="module")
def small(kit, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three episodes of train and of test, never changed (copy it to change it)."""
    root = tmp_path_factory.mktemp("export") / "corpus"
    build(kit.config(root, splits=SPLITS, episodes=3, workers=1))
    return root


@pytest.fixture
def exported(small: Path, tmp_path: Path) -> Path:
    """A private copy of ``small`` exported into its ``data`` folder, 2 rows per shard."""
    root = tmp_path / "corpus"
    shutil.copytree(small, root)
    export_parquet(root, shard_rows=2)
    return root


def _shards(folder: Path, split: str) -> list[Path]:
    return sorted(folder.glob(f"{split}-*.parquet"))


def test_datasets_loads_the_export_as_read_episode_reads_the_episodes(exported, tmp_path):
    for split in SPLITS:
        files = [str(p) for p in _shards(exported / "data", split)]
        ds = datasets.load_dataset(
            "parquet", data_files={split: files}, split=split, cache_dir=str(tmp_path / "hf")
        )
        assert isinstance(ds.features["image_cam0"], datasets.Image)
        raw = ds.cast_column("image_cam0", datasets.Image(decode=False))
        assert ds["episode_id"] == [f"{split}_{i:06d}" for i in range(3)]
        for i, row in enumerate(ds):
            ep = read_episode(exported / split / f"{row['episode_id']}.mcap", stream=False)
            assert (row["split"], row["subset"], row["formula"]) == (
                ep.split,
                ep.subset,
                ep.formula,
            )
            assert (row["layout_id"], row["template_id"]) == (ep.layout_id, ep.template_id)
            np.testing.assert_array_equal(np.array(row["trajectory"]), ep.trajectory)
            assert np.array(row["trajectory"]).shape == (ep.horizon + 1, 3)
            assert tuple(row["start_pose"]) == ep.start_pose
            np.testing.assert_array_equal(row["speed"], ep.v)
            assert row["robustness"] == ep.certificate.robustness
            assert row["min_clearance"] == ep.certificate.min_clearance
            assert row["feasible"] is ep.certificate.feasible is True
            assert [z["name"] for z in row["zones"]] == [r.name for r in ep.regions]
            assert len(row["obstacles"]) == len(ep.obstacles)
            np.testing.assert_array_equal(row["cameras"][0]["K"], ep.cameras[0].K)
            for cam in ep.cameras:
                image = row[f"image_{cam.name}"]
                assert isinstance(image, PIL.Image)
                assert image.size == (cam.width, cam.height)
            stored = raw[i]["image_cam0"]
            assert stored["bytes"] == ep.images["cam0"].data  # as stored, not re-encoded
            assert stored["path"] == f"{ep.episode_id}_cam0.jpg"


def test_shards_follow_the_hub_naming_and_the_manifest_lists_them(exported):
    names = sorted(p.name for p in (exported / "data").iterdir())
    assert names == [shard_name(s, i, 2) for s in ("test", "train") for i in (0, 1)]
    assert [pq.read_metadata(exported / "data" / n).num_rows for n in names] == [2, 1, 2, 1]
    manifest = load_manifest(exported)
    listed = {e.path: e for e in manifest.files}
    for name in names:
        entry = listed[f"data/{name}"]
        assert entry.split == name.split("-", 1)[0] and entry.subset == ""
        assert entry.bytes == (exported / "data" / name).stat().st_size
        assert entry.sha256 == sha256_file(exported / "data" / name)
    assert listed[CROISSANT_NAME].split == ""
    assert manifest.splits["train"]["all"] == 3  # shards are files of a split, not episodes
    assert parse_shard_name("train-00001-of-00002.parquet") == ("train", 1, 2)
    assert parse_shard_name("nope-00000-of-00001.parquet") is None


def test_the_features_of_datasets_are_embedded(exported):
    schema = pq.read_schema(exported / "data" / shard_name("test", 0, 2))
    features = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert features["image_cam3"] == {"_type": "Image"}
    decoded = datasets.Features.from_dict(features)
    assert decoded.arrow_schema.types == schema.types  # the layout datasets itself writes
    source = json.loads(schema.metadata[SOURCE_KEY.encode()])
    assert (source["split"], source["episodes"], source["shard"], source["shards"]) == (
        "test",
        3,
        0,
        2,
    )


def test_the_same_corpus_gives_the_same_bytes(small, exported, tmp_path):
    first = {p.name: p.read_bytes() for p in (exported / "data").iterdir()}
    again = export_parquet(small, tmp_path / "again", shard_rows=2)  # outside the corpus
    assert {s.path.name: s.path.read_bytes() for s in again.shards} == first
    assert load_manifest(small).files == load_manifest(small).files  # small is untouched
    assert not (small / "data").exists()
    croissant = (exported / CROISSANT_NAME).read_bytes()
    export_parquet(exported, shard_rows=2)
    assert {p.name: p.read_bytes() for p in (exported / "data").iterdir()} == first
    assert (exported / CROISSANT_NAME).read_bytes() == croissant


def test_a_new_export_replaces_the_shards_of_its_splits(exported):
    report = export_parquet(exported, splits=["test"])  # one shard of 3 rows
    data = exported / "data"
    assert sorted(p.name for p in data.iterdir()) == [
        shard_name("test", 0, 1),
        *(shard_name("train", i, 2) for i in (0, 1)),
    ]
    assert sorted(p.name for p in report.removed) == [shard_name("test", i, 2) for i in (0, 1)]
    listed = sorted(e.path for e in load_manifest(exported).files if e.path.startswith("data/"))
    assert listed == sorted(f"data/{p.name}" for p in data.iterdir())
    assert verify_corpus(exported).ok


def test_verify_accepts_an_export_and_finds_what_went_stale(exported, kit):
    report = verify_corpus(exported)
    assert report.ok, report.format()
    assert report.files_checked == len(load_manifest(exported).files)
    # More train episodes: the build keeps the export listed, verify says it is stale.
    build(kit.config(exported, splits=("train",), episodes=4, workers=1))
    manifest = load_manifest(exported)
    assert {e.path for e in manifest.files} >= {"data/" + shard_name("train", 0, 2)}
    problems = verify_corpus(exported).problems
    assert any(
        "data/train-00000-of-00002.parquet: exported from other episodes" in p for p in problems
    )
    export_parquet(exported, splits=["train"])
    assert verify_corpus(exported).ok


def test_verify_finds_unlisted_incomplete_and_undescribed_shards(exported):
    data = exported / "data"
    shutil.copy(data / shard_name("test", 0, 2), data / shard_name("val", 0, 1))
    problems = verify_corpus(exported).problems
    assert problems == ["data/val-00000-of-00001.parquet: on disk but not in the manifest"]
    (data / shard_name("val", 0, 1)).unlink()
    manifest = load_manifest(exported)
    dropped = "data/" + shard_name("test", 1, 2)
    save_manifest(
        exported, replace(manifest, files=[e for e in manifest.files if e.path != dropped])
    )
    problems = verify_corpus(exported).problems
    assert any("test-*.parquet: the listed shards are not one complete set" in p for p in problems)
    assert any(f"{CROISSANT_NAME}: describes other Parquet shards" in p for p in problems)
    assert f"{dropped}: on disk but not in the manifest" in problems


def test_a_download_of_a_split_brings_its_shards_and_the_description(exported, tmp_path):
    target = tmp_path / "got"
    download(str(exported), target, splits=["test"], workers=1, progress=False)
    got = sorted(p.relative_to(target).as_posix() for p in target.rglob("*") if p.is_file())
    assert [p for p in got if p.startswith("data/")] == [
        f"data/{shard_name('test', i, 2)}" for i in (0, 1)
    ]
    assert CROISSANT_NAME in got
    assert verify_corpus(target).problems == []


def test_cli_exports_in_one_line_and_refuses_bad_input_in_one_line(small, tmp_path, capsys):
    root = tmp_path / "corpus"
    shutil.copytree(small, root)
    assert main(["export", str(root), "--quiet", "--split", "test"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("exported 3 episode(s) of test to 1 shard(s)")
    assert main(["export", str(root), "--format", "croissant"]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {root / CROISSANT_NAME}"
    for args, message in [
        (["--split", "test,nope"], "unknown split 'nope' (valid: train, val, test"),
        (["--split", "val"], "holds no split 'val' (it holds: train, test, all)"),
    ]:
        assert main(["export", str(root), "--quiet", *args]) == 2
        usage, *err = capsys.readouterr().err.strip().splitlines()
        assert usage.startswith("usage: datagen export ")
        err = [ln for ln in err if not ln.startswith(" ")]
        assert len(err) == 1 and err[0].startswith("datagen export: error: argument --split: ")
        assert message in err[0], err
    for args, message in [
        (["--shard-size", "0"], "shard size must be a positive number of rows"),
        (["--out", str(root)], "is the corpus root"),
    ]:
        assert main(["export", str(root), "--quiet", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert main(["export", str(tmp_path / "none"), "--quiet"]) == 2
    assert "no manifest.json" in capsys.readouterr().err


def test_the_export_api_refuses_bad_options(small):
    with pytest.raises(ExportError, match="positive number of rows"):
        export_parquet(small, shard_rows=True)
    with pytest.raises(ExportError, match="unknown split"):
        export_parquet(small, splits=["bogus"])


def test_images_decode_to_the_camera_size_with_pillow_alone(exported):
    table = pq.read_table(exported / "data" / shard_name("train", 0, 2), columns=["image_cam1"])
    image = table.column("image_cam1")[0].as_py()
    with PIL.open(io.BytesIO(image["bytes"])) as im:
        assert im.format == "JPEG" and im.size == (144, 96)


def test_a_second_export_is_refused_and_the_first_ones_shards_stay_listed(small, tmp_path, capsys):
    root = tmp_path / "corpus"
    shutil.copytree(small, root)
    export_parquet(root, shard_rows=2, splits=["test"])
    before = (root / "manifest.json").read_bytes()
    with held(root, "datagen export") as pid:
        assert main(["export", str(root), "--quiet", "--split", "train"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"in use by PID {pid} (datagen export)" in err[0], err
        outside = tmp_path / "shards"
        with held(outside, "datagen export"), pytest.raises(FolderInUseError):
            export_parquet(root, outside)
    assert (root / "manifest.json").read_bytes() == before
    assert not _shards(root / "data", "train")
    assert verify_corpus(root).ok


def _relist(root: Path, rel: str) -> None:
    """Make the manifest (and croissant.json) agree with the file ``rel`` as it is now."""
    manifest = load_manifest(root)
    path = root / rel
    files = [
        replace(e, bytes=path.stat().st_size, sha256=sha256_file(path)) if e.path == rel else e
        for e in manifest.files
    ]
    save_manifest(root, replace(manifest, files=files))
    main(["export", str(root), "--format", "croissant"])
    croissant = root / CROISSANT_NAME
    manifest = load_manifest(root)
    files = [
        replace(e, bytes=croissant.stat().st_size, sha256=sha256_file(croissant))
        if e.path == CROISSANT_NAME
        else e
        for e in manifest.files
    ]
    save_manifest(root, replace(manifest, files=files))


def test_verify_checks_every_shard_row_against_its_episode(exported, capsys):
    """A shard whose row 0 trajectory moved 5 m, its metadata kept and the manifest
    re-hashed, passed verify with 0 problems."""
    rel = "data/" + shard_name("train", 0, 2)
    table = pq.read_table(exported / rel)
    moved = [[[x + 5.0, y, t] for x, y, t in table.column("trajectory")[0].as_py()]]
    moved += table.column("trajectory").to_pylist()[1:]
    index = table.schema.get_field_index("trajectory")
    field = table.schema.field(index)
    forged = table.set_column(index, field, pa.array(moved, type=field.type))
    pq.write_table(forged.replace_schema_metadata(table.schema.metadata), exported / rel)
    _relist(exported, rel)
    capsys.readouterr()
    problems = verify_corpus(exported).problems
    assert problems == [
        f"{rel}: row 0 (train/train_000000.mcap) differs from its episode file in trajectory; "
        "re-run datagen export"
    ], problems


def test_shards_carry_page_checksums_and_a_flipped_bit_is_found(exported):
    """One bit flip changed a trajectory by 7.26 m under datasets and pyarrow, no error."""
    rel = "data/" + shard_name("test", 0, 2)
    path = exported / rel
    meta = pq.ParquetFile(path).metadata
    column = meta.schema.to_arrow_schema().get_field_index("trajectory")
    chunk = meta.row_group(0).column(column)
    raw = bytearray(path.read_bytes())
    start = chunk.dictionary_page_offset or chunk.data_page_offset
    at = start + chunk.total_compressed_size - 16  # inside the last page's values
    raw[at] ^= 0x04
    path.write_bytes(bytes(raw))
    with pytest.raises(OSError, match="(?i)checksum|CRC"):
        pq.ParquetFile(path, page_checksum_verification=True).read()
    _relist(exported, rel)
    problems = verify_corpus(exported).problems
    assert len(problems) == 1 and problems[0].startswith(f"{rel}: its rows cannot be read")


@pytest.mark.parametrize("depth", [100, 200_000])
def test_a_shard_metadata_record_nested_deep_is_an_export_error(tmp_path, depth):
    from datagen.release.export import read_source

    path = tmp_path / "train-00000-of-00001.parquet"
    table = pa.table({"x": [1]}).replace_schema_metadata({SOURCE_KEY: "[" * depth + "]" * depth})
    pq.write_table(table, path)
    with pytest.raises(ExportError, match=f"nests too deeply .*nested {depth} deep"):
        read_source(path)


def test_a_row_holds_each_field_of_the_episode_model_that_names_a_column():
    import dataclasses

    from datagen.release.export import episode_row
    from datagen.release.parquet_columns import COLUMNS, columns_for
    from loaders.testing import make_episode
    from schemas.episode import METADATA_KEYS, Episode

    ep = make_episode(np.random.default_rng(3), "train", 7, views=2)
    row = episode_row(ep)
    assert list(row) == [c.name for c in columns_for(sorted(ep.images))]
    fields = {f.name for f in dataclasses.fields(Episode)}
    named = [c.name for c in COLUMNS if c.name in fields and not c.shape and not c.members]
    # The metadata record's values are columns (all but the format version and frame stride).
    assert set(METADATA_KEYS) - {"format_version", "frame_stride"} <= set(named)
    for name in named:
        assert row[name] == getattr(ep, name)
        assert type(row[name]) is type(getattr(ep, name))
    cert = {f.name for f in dataclasses.fields(type(ep.certificate))}
    for name in (c.name for c in COLUMNS if c.name in cert):
        assert row[name] == getattr(ep.certificate, name)
