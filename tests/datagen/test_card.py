"""The card's YAML front matter: ``size_categories`` and ``configs`` describe the corpus."""

from __future__ import annotations

import hashlib
import io
import shutil
from dataclasses import replace
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import yaml

from datagen.release.card import (
    card_for_corpus,
    episode_count,
    fill_card,
    hub_configs,
    parquet_splits,
    set_front_matter,
)
from schemas.manifest import FileEntry, Manifest, load_manifest, save_manifest

TEMPLATE = Path(__file__).resolve().parents[2] / "DATASET_CARD.md"
DIGEST = "0" * 64


def meta(text: str) -> dict:
    return yaml.safe_load(text.split("---\n")[1])


def test_set_front_matter_replaces_removes_and_appends_keys():
    text = "---\na: 1\nlist:\n- x\n- y\nnested:\n  deep: [1]\nb: 2\n---\n# Body\n---\nnot yaml\n"
    out = set_front_matter(text, {"list": ["list:", "- z"], "nested": None, "c": ["c: 3"]})
    assert meta(out) == {"a": 1, "list": ["z"], "b": 2, "c": 3}
    assert out.endswith("---\n# Body\n---\nnot yaml\n")
    assert set_front_matter("# Only a body\n", {"k": ["k: v"]}) == "---\nk: v\n---\n# Only a body\n"
    assert set_front_matter("# Body\n", {"gone": None}) == "# Body\n"


def test_configs_name_the_parquet_shards_of_each_split_in_split_order():
    files = [
        FileEntry("test/test_000000.mcap", 1, DIGEST, "test", "single-F"),
        FileEntry("data/test-00000-of-00002.parquet", 1, DIGEST, "test"),
        FileEntry("data/test-00001-of-00002.parquet", 1, DIGEST, "test"),
        FileEntry("data/train-00000-of-00001.parquet", 1, DIGEST, "train"),
        FileEntry("data/ood1-00000-of-00001.parquet", 1, DIGEST, "ood2"),  # not ood1's
        FileEntry("data/notes.parquet", 1, DIGEST, "val"),  # not a shard
    ]
    manifest = Manifest("0.3.0", {}, files)
    assert parquet_splits(manifest) == ["train", "test"]
    assert hub_configs(manifest) == [
        {
            "config_name": "default",
            "data_files": [
                {"split": "train", "path": "data/train-*.parquet"},
                {"split": "test", "path": "data/test-*.parquet"},
            ],
        }
    ]
    assert hub_configs(Manifest("0.3.0", {}, files[:1])) == []


def test_set_size_on_a_small_corpus_sets_its_size_and_drops_mcap_configs(corpus, tmp_path):
    """``datagen card --set-size`` on a six-episode corpus once kept all seven splits in
    ``configs``, pointing at MCAP files the Hub cannot read."""
    card = tmp_path / "DATASET_CARD.md"
    shutil.copyfile(TEMPLATE, card)
    assert "configs" in meta(card.read_text())
    fill_card(corpus, card, set_size=True)
    filled = meta(card.read_text())
    assert filled["size_categories"] == ["n<1K"] and "configs" not in filled
    assert filled["license"] == "cc-by-4.0" and "signal-temporal-logic" in filled["tags"]

    # With a Parquet shard of `test`, the card's configs name it and nothing else.
    root = tmp_path / "corpus"
    shutil.copytree(corpus, root)
    table = pa.table({"episode": [0, 1]})
    sink = io.BytesIO()
    pq.write_table(table, sink)
    shard = root / "data" / "test-00000-of-00001.parquet"
    shard.parent.mkdir()
    shard.write_bytes(sink.getvalue())
    manifest = load_manifest(root)
    entry = FileEntry(
        "data/test-00000-of-00001.parquet",
        shard.stat().st_size,
        hashlib.sha256(shard.read_bytes()).hexdigest(),
        "test",
    )
    save_manifest(root, replace(manifest, files=[*manifest.files, entry]))
    text = card_for_corpus(TEMPLATE.read_text(encoding="utf-8"), root)
    assert meta(text)["configs"] == [
        {"config_name": "default", "data_files": [{"split": "test", "path": "data/test-*.parquet"}]}
    ]
    assert f"Corpus `corpus`: {episode_count(manifest)} episodes" in text
