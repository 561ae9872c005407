"""``datagen models``: reference checkpoints shipped with a corpus, verified, kept by a
rebuild; their metadata read without torch and without running code."""

from __future__ import annotations

import json
import os
import pickle
import zipfile
from pathlib import Path

import pytest

from datagen.build import write_manifest
from datagen.cli import main
from datagen.release.checkpoints import (
    CheckpointInfoError,
    add_models,
    model_lines,
    parse_model_args,
    read_checkpoint_info,
)
from datagen.release.verify import verify_corpus
from schemas.locks import FolderInUseError
from schemas.manifest import (
    MANIFEST_NAME,
    FileEntry,
    Manifest,
    ManifestError,
    load_manifest,
    save_manifest,
    sha256_file,
)
from tests.helpers.fake_checkpoint import fake_checkpoint
from tests.helpers.lock_holder import held


@pytest.fixture()
def tiny_corpus(tmp_path: Path) -> Path:
    """A manifest of one listed file: enough for what add-models does to a corpus."""
    root = tmp_path / "corpus"
    (root / "train").mkdir(parents=True)
    episode = root / "train" / "train_000000.mcap"
    episode.write_bytes(b"episode")
    entry = FileEntry("train/train_000000.mcap", 7, sha256_file(episode), "train", "single-F")
    save_manifest(root, Manifest(generator_version="0.4.0", config={}, files=[entry]))
    return root


def test_checkpoint_metadata_is_read_without_torch(tmp_path):
    info = read_checkpoint_info(fake_checkpoint(tmp_path / "a.pt"))
    assert (info.model, info.config, info.step) == ("smsp", "cpu", 40)
    assert (info.selected_by, info.selection_value) == ("success", 62.5)
    assert info.description() == "smsp (config cpu), step 40, selected on success 62.5 %"
    loss = read_checkpoint_info(
        fake_checkpoint(tmp_path / "b.pt", best=(0.5, -10.0), select_by="loss")
    )
    assert loss.selection_value == 0.5 and loss.description().endswith("selected on loss 0.5")


class _Boom:
    def __reduce__(self):
        return (os.system, ("echo pwned > boom",))


def test_a_file_that_is_no_checkpoint_is_refused_and_never_runs_code(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    text = tmp_path / "notes.txt"
    text.write_text("not a checkpoint")
    with pytest.raises(CheckpointInfoError, match="not a torch checkpoint"):
        read_checkpoint_info(text)
    empty = tmp_path / "empty.pt"
    with zipfile.ZipFile(empty, "w") as archive:
        archive.writestr("x/other", b"")
    with pytest.raises(CheckpointInfoError, match="no data.pkl"):
        read_checkpoint_info(empty)
    evil = tmp_path / "evil.pt"
    with zipfile.ZipFile(evil, "w") as archive:
        archive.writestr("evil/data.pkl", pickle.dumps({"model_name": _Boom()}))
    with pytest.raises(CheckpointInfoError, match="cannot read its metadata.*posix.system"):
        read_checkpoint_info(evil)
    assert not (tmp_path / "boom").exists()
    plain = tmp_path / "plain.pt"
    with zipfile.ZipFile(plain, "w") as archive:
        archive.writestr("plain/data.pkl", pickle.dumps([1, 2]))
    with pytest.raises(CheckpointInfoError, match="no model_name"):
        read_checkpoint_info(plain)
    with pytest.raises(CheckpointInfoError, match="no checkpoint"):
        read_checkpoint_info(tmp_path / "missing.pt")


def test_add_models_copies_hashes_and_lists_them(tiny_corpus, tmp_path):
    smsp = fake_checkpoint(tmp_path / "runs" / "smsp" / "checkpoints" / "best.pt")
    base = fake_checkpoint(tmp_path / "runs" / "base" / "best.pt", "baseline", step=12)
    report = add_models(tiny_corpus, {"smsp": smsp, "baseline": base})
    manifest = load_manifest(tiny_corpus)
    assert sorted(manifest.models) == ["baseline", "smsp"] and report.replaced == []
    for name, src in (("smsp", smsp), ("baseline", base)):
        dest = tiny_corpus / "models" / name / "best.pt"
        assert dest.read_bytes() == src.read_bytes()
        (entry,) = [e for e in manifest.files if e.path == f"models/{name}/best.pt"]
        assert (entry.bytes, entry.sha256, entry.split) == (
            dest.stat().st_size,
            sha256_file(dest),
            "",
        )
        assert os.listdir(dest.parent) == ["best.pt"]  # no temporary file left
    model = manifest.models["baseline"]
    assert (model.model, model.config, model.step, model.selection_value) == (
        "baseline",
        "cpu",
        12,
        62.5,
    )
    assert model.description == "baseline (config cpu), step 12, selected on success 62.5 %"
    assert "models/smsp/best.pt: smsp (config cpu), step 40" in report.lines()[0]
    # The episodes' entries are untouched; adding again replaces the checkpoint of that name.
    assert [e for e in manifest.files if e.split] == [
        e for e in load_manifest(tiny_corpus).select(["train"])
    ]
    again = add_models(tiny_corpus, {"smsp": fake_checkpoint(tmp_path / "new.pt", step=80)})
    assert again.replaced == ["smsp"] and load_manifest(tiny_corpus).models["smsp"].step == 80
    assert sorted(load_manifest(tiny_corpus).models) == ["baseline", "smsp"]


def test_refused_models_leave_the_corpus_as_it_was(tiny_corpus, tmp_path):
    before = (tiny_corpus / MANIFEST_NAME).read_bytes()
    good = fake_checkpoint(tmp_path / "good.pt")
    text = tmp_path / "metrics.csv"
    text.write_text("step,loss\n")
    with pytest.raises(CheckpointInfoError, match="metrics.csv: not a torch checkpoint"):
        add_models(tiny_corpus, {"smsp": good, "baseline": text})  # checked before any copy
    with pytest.raises(ManifestError, match="model name"):
        add_models(tiny_corpus, {"../x": good})
    with pytest.raises(CheckpointInfoError, match="no checkpoint file"):
        add_models(tiny_corpus, {"smsp": tmp_path / "missing.pt"})
    with pytest.raises(CheckpointInfoError, match="no model given"):
        add_models(tiny_corpus, {})
    with pytest.raises(ManifestError, match="no manifest.json"):
        add_models(tmp_path / "nothing", {"smsp": good})
    assert not (tmp_path / "nothing").exists()
    assert (tiny_corpus / MANIFEST_NAME).read_bytes() == before
    assert not (tiny_corpus / "models").exists()
    # A listed file where the model's folder would be: refused before a byte is written.
    (tiny_corpus / "models").write_bytes(b"x")
    manifest = load_manifest(tiny_corpus)
    clash = FileEntry("models", 1, sha256_file(tiny_corpus / "models"))
    save_manifest(tiny_corpus, Manifest("0.4.0", {}, [*manifest.files, clash]))
    with pytest.raises(ManifestError, match="cannot add the models.*a file and a folder"):
        add_models(tiny_corpus, {"smsp": good})


def test_add_models_takes_the_corpus_lock(tiny_corpus, tmp_path):
    good = fake_checkpoint(tmp_path / "good.pt")
    with held(tiny_corpus, "datagen export") as pid, pytest.raises(FolderInUseError) as exc:
        add_models(tiny_corpus, {"smsp": good})
    assert f"in use by PID {pid} (datagen export)" in str(exc.value)
    assert not (tiny_corpus / "models").exists()


def test_cli_grammar_and_one_line_errors(tiny_corpus, tmp_path, capsys):
    good = fake_checkpoint(tmp_path / "good.pt")
    assert main(["models", str(tiny_corpus)]) == 0
    assert "no reference models" in capsys.readouterr().out
    assert main(["models", str(tiny_corpus), "--add", f"smsp={good}", "--add", f"b={good}"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("models/smsp/best.pt: smsp (config cpu), step 40") and "manifest" in out
    assert main(["models", str(tiny_corpus)]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert listed[0].startswith("b: models/b/best.pt (0.0 MiB) smsp (config cpu), step 40")
    assert listed[1].startswith("smsp: models/smsp/best.pt") and len(listed) == 2
    assert model_lines(tiny_corpus) == listed
    assert main(["models", str(tiny_corpus), "--add", str(good)]) == 2
    err = capsys.readouterr().err.strip()
    assert "expected NAME=CHECKPOINT" in err and "\n" not in err
    with pytest.raises(CheckpointInfoError, match="given twice"):
        parse_model_args(["a=x.pt", "a=y.pt"])
    assert parse_model_args(["smsp=runs/a=b/best.pt"]) == {"smsp": Path("runs/a=b/best.pt")}


def test_verify_checks_the_models_and_a_rebuild_keeps_them(corpus_copy, kit, tmp_path):
    add_models(corpus_copy, {"smsp": fake_checkpoint(tmp_path / "best.pt")})
    report = verify_corpus(corpus_copy)
    assert report.ok, report.format()
    # What a resumed build writes keeps the models it finds intact.
    write_manifest(kit.config(corpus_copy), {})
    assert "smsp" in load_manifest(corpus_copy).models
    data = json.loads((corpus_copy / MANIFEST_NAME).read_text())
    assert data["models"]["smsp"]["path"] == "models/smsp/best.pt"
    ckpt = corpus_copy / "models" / "smsp" / "best.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:-1] + b"!")
    problems = verify_corpus(corpus_copy).problems
    assert problems == ["models/smsp/best.pt: sha256 differs from the manifest (file changed)"]
    ckpt.unlink()
    problems = verify_corpus(corpus_copy).problems
    assert problems == ["models/smsp/best.pt: listed in the manifest but missing"]
