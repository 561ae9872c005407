"""``croissant.json`` validated and read with the real ``mlcroissant``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from datagen.build import build
from datagen.release.croissant import (
    CONFORMS_TO,
    CROISSANT_NAME,
    HUB_URL,
    LICENSE_URL,
    RAI,
    update_croissant,
)
from datagen.release.export import export_parquet
from datagen.release.parquet_columns import COLUMNS
from schemas import __version__
from schemas.episode import read_episode
from schemas.manifest import load_manifest, sha256_file

mlc = pytest.importorskip("mlcroissant")


@pytest.fixture(scope="module")
def corpus(kit, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two episodes of val and of test, exported with one row per shard."""
    root = tmp_path_factory.mktemp("croissant") / "corpus"
    build(kit.config(root, splits=("val", "test"), episodes=2, workers=1))
    export_parquet(root, shard_rows=1)
    return root


def test_mlcroissant_validates_the_description_without_issues(corpus):
    ds = mlc.Dataset(jsonld=corpus / CROISSANT_NAME)
    assert not ds.metadata.issues.errors
    assert not ds.metadata.issues.warnings, ds.metadata.issues.report()
    meta = ds.metadata
    assert meta.version == __version__
    assert meta.url == HUB_URL
    assert meta.license == [LICENSE_URL]
    assert "@misc{warehousestl" in meta.cite_as and __version__ in meta.cite_as
    assert meta.personal_sensitive_information
    assert meta.data_collection and meta.data_biases and meta.data_limitations
    assert [r.name for r in meta.record_sets] == ["val", "test"]


def test_records_read_through_mlcroissant_match_read_episode(corpus):
    ds = mlc.Dataset(jsonld=corpus / CROISSANT_NAME)
    for split in ("val", "test"):
        records = list(ds.records(record_set=split))
        assert len(records) == 2
        for record in records:
            episode_id = record[f"{split}/episode_id"].decode()
            ep = read_episode(corpus / split / f"{episode_id}.mcap", stream=False)
            assert record[f"{split}/formula"].decode() == ep.formula
            assert record[f"{split}/robustness"] == ep.certificate.robustness
            np.testing.assert_array_equal(np.array(record[f"{split}/trajectory"]), ep.trajectory)
            zones = record[f"{split}/zones"]
            assert [z[f"{split}/zones/name"].decode() for z in zones] == [
                r.name for r in ep.regions
            ]
            assert record[f"{split}/arena"][f"{split}/arena/x_max"] == ep.arena.x_max
            image = record[f"{split}/image_cam2"]
            assert image.size == (ep.cameras[2].width, ep.cameras[2].height)


def test_every_shard_is_a_file_object_with_its_sha256(corpus):
    data = json.loads((corpus / CROISSANT_NAME).read_text())
    assert data["conformsTo"] == CONFORMS_TO
    assert set(RAI) <= set(data)
    objects = {d["contentUrl"]: d for d in data["distribution"] if d["@type"] == "cr:FileObject"}
    manifest = load_manifest(corpus)
    shards = [e for e in manifest.files if e.path.startswith("data/")]
    assert sorted(objects) == sorted(e.path for e in shards)
    assert len(shards) == 4
    for entry in shards:
        assert objects[entry.path]["sha256"] == entry.sha256 == sha256_file(corpus / entry.path)
        assert objects[entry.path]["contentSize"] == f"{entry.bytes} B"
    sets = {d["@id"]: d for d in data["distribution"] if d["@type"] == "cr:FileSet"}
    assert sets["parquet-test"]["includes"] == ["data/test-*.parquet"]
    fields = [f["name"] for f in data["recordSet"][1]["field"]]
    assert fields == [c.name for c in COLUMNS] + [f"image_cam{i}" for i in range(4)]


def test_a_tampered_shard_fails_mlcroissant_hash_check(corpus, tmp_path):
    root = tmp_path / "corpus"
    shutil.copytree(corpus, root)
    data = json.loads((root / CROISSANT_NAME).read_text())
    data["recordSet"] = [r for r in data["recordSet"] if r["@id"] == "test"]
    # A record set read from the shard's FileObject makes mlcroissant check its digest.
    shard = "data/test-00000-of-00002.parquet"
    data["recordSet"][0]["field"] = [
        {**f, "source": {**f["source"], "fileObject": {"@id": shard}}}
        for f in data["recordSet"][0]["field"][:1]
    ]
    for f in data["recordSet"][0]["field"]:
        del f["source"]["fileSet"]
    (root / "check.json").write_text(json.dumps(data))
    assert [
        r["test/episode_id"] for r in mlc.Dataset(jsonld=root / "check.json").records("test")
    ] == [b"test_000000"]
    with open(root / shard, "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(Exception, match=r"Download\(data/test-00000-of-00002") as caught:
        list(mlc.Dataset(jsonld=root / "check.json").records("test"))
    causes = []
    error: BaseException | None = caught.value
    while error is not None:
        causes.append(str(error))
        error = error.__cause__ or error.__context__
    assert any("Hash of downloaded file" in c for c in causes), causes


def test_the_description_is_stable_and_rewritten_for_the_listed_shards(corpus, tmp_path):
    root = tmp_path / "corpus"
    shutil.copytree(corpus, root)
    before = (root / CROISSANT_NAME).read_bytes()
    (root / CROISSANT_NAME).unlink()
    assert update_croissant(root) == root / CROISSANT_NAME
    assert (root / CROISSANT_NAME).read_bytes() == before
    entry = {e.path: e for e in load_manifest(root).files}[CROISSANT_NAME]
    assert entry.sha256 == sha256_file(root / CROISSANT_NAME)
