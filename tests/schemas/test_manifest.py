import hashlib
import json
import os

import pytest

from schemas.manifest import (
    MANIFEST_FORMAT_VERSION,
    FileEntry,
    Manifest,
    ManifestError,
    ModelEntry,
    dumps_manifest,
    load_manifest,
    loads_manifest,
    model_path,
    resolve_inside,
    safe_relative_path,
    save_manifest,
    sha256_file,
    write_atomic,
)

SHA = "0" * 64


@pytest.mark.parametrize(
    "path",
    [
        "../x",
        "../../x",
        "/etc/passwd",
        "a/../b",
        "a//b",
        "./a",
        "C:/x",
        "a\\b",
        "",
        ".hidden/x",
        "a/b\x00",
    ],
)
def test_unsafe_paths_are_refused(path):
    with pytest.raises(ManifestError):
        safe_relative_path(path)


def test_safe_paths_pass():
    assert str(safe_relative_path("ood2/ood2_000004.mcap")) == "ood2/ood2_000004.mcap"


def test_resolve_inside_refuses_links(tmp_path):
    (tmp_path / "outside").mkdir()
    root = tmp_path / "root"
    root.mkdir()
    os.symlink(tmp_path / "outside", root / "train")
    with pytest.raises(ManifestError, match="link"):
        resolve_inside(root, "train/x.mcap")
    assert resolve_inside(root, "val/x.mcap") == root.resolve() / "val" / "x.mcap"


def test_round_trip_and_counts(tmp_path):
    files = [
        FileEntry("train/train_000001.mcap", 10, SHA, "train", "single-F"),
        FileEntry("train/train_000000.mcap", 12, SHA, "train", "only-OR"),
        FileEntry("ood2/ood2_000000.mcap", 5, SHA, "ood2", "single-F"),
    ]
    m = Manifest(generator_version="0.1.0", config={"seed": 0}, files=files)
    save_manifest(tmp_path, m)
    back = load_manifest(tmp_path)
    assert {e.path for e in back.files} == {e.path for e in files}
    assert back.splits == {
        "train": {"all": 2, "single-F": 1, "only-OR": 1},
        "ood2": {"all": 1, "single-F": 1},
    }
    assert [e.split for e in back.select(["ood2"])] == ["ood2"]
    with pytest.raises(ManifestError, match="not in manifest"):
        back.select(["ood3"])
    # Canonical text is stable: sorted paths and keys.
    assert dumps_manifest(back) == dumps_manifest(m)
    data = json.loads(dumps_manifest(m))
    assert [f["path"] for f in data["files"]] == sorted(f.path for f in files)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["files"][0].update(path="../../x"), "unsafe"),
        (lambda d: d["files"][0].update(bytes=-1), "non-negative"),
        (lambda d: d["files"][0].update(sha256="xyz"), "sha256"),
        (lambda d: d.update(format_version=99), "format_version"),
        (lambda d: d["files"].append(dict(d["files"][0])), "duplicate"),
        (lambda d: d["files"][0].pop("sha256"), "missing"),
        # Once stringified: a split "['x']" that no consumer asks for.
        (lambda d: d["files"][0].update(split=["x"]), "split must be a string"),
        (lambda d: d["files"][0].update(split=None), "split must be a string"),
        (lambda d: d["files"][0].update(subset={"a": 1}), "subset must be a string"),
        (lambda d: d["files"].append({**d["files"][0], "path": "manifest.json"}), "reserved"),
        (lambda d: d["files"].append({**d["files"][0], "path": "train/A.mcap"}), "duplicate"),
        (lambda d: d["files"].append({**d["files"][0], "path": "train/a.mcap/b"}), "folder"),
        (lambda d: d.update(format_version=2.0), "format_version"),
        (lambda d: d.update(files=[1]), "objects"),
        (lambda d: d.update(generator_version=[1]), "generator_version"),
        (
            lambda d: d["files"][0].update(split=json.loads("[" * 500 + "]" * 500)),
            "nests too deeply",
        ),
        (lambda d: d["files"][0].update(split="12"), "unknown split '12'"),
        (lambda d: d["files"][0].update(path="train/" + "x" * 300), "longer than 255"),
        (lambda d: d["files"][0].update(path="a/" * 600 + "x"), "longer than 1024"),
    ],
)
def test_bad_manifests_are_refused(mutate, message):
    data = {
        "format_version": MANIFEST_FORMAT_VERSION,
        "generator_version": "0.1.0",
        "config": {},
        "files": [{"path": "train/a.mcap", "bytes": 1, "sha256": SHA}],
    }
    mutate(data)
    with pytest.raises(ManifestError, match=message):
        loads_manifest(json.dumps(data))


def test_not_json_is_refused():
    with pytest.raises(ManifestError, match="JSON"):
        loads_manifest(b"\x80not json")
    with pytest.raises(ManifestError, match="nests too deeply"):
        loads_manifest(b'{"files": ' + b"[" * 200_000 + b"]" * 200_000 + b"}")


def test_write_atomic_leaves_no_temp_files(tmp_path):
    target = tmp_path / "sub" / "f.bin"
    write_atomic(target, b"hello")
    assert target.read_bytes() == b"hello"
    assert sha256_file(target) == hashlib.sha256(b"hello").hexdigest()
    assert os.listdir(target.parent) == ["f.bin"]
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask


# -- reference models ----------------------------------------------------------------------------


def _with_model() -> Manifest:
    files = [
        FileEntry("train/train_000000.mcap", 12, SHA, "train", "only-OR"),
        FileEntry("models/smsp/best.pt", 7, "1" * 64),
    ]
    model = ModelEntry(
        name="smsp",
        path=model_path("smsp"),
        model="smsp",
        config="cpu",
        step=3000,
        selected_by="success",
        selection_value=81.25,
        description="smsp (config cpu), step 3000, selected on success 81.2 %",
    )
    return Manifest(generator_version="0.4.0", config={}, files=files, models={"smsp": model})


def test_models_round_trip_as_files_of_no_split(tmp_path):
    m = _with_model()
    save_manifest(tmp_path, m)
    back = load_manifest(tmp_path)
    assert back.models == m.models and back.model_paths == {"models/smsp/best.pt"}
    data = json.loads(dumps_manifest(m))
    assert data["models"]["smsp"]["path"] == "models/smsp/best.pt"
    assert data["models"]["smsp"]["selection_value"] == 81.25
    assert {"path": "models/smsp/best.pt", "bytes": 7, "sha256": "1" * 64, "split": ""}.items() <= {
        **data["files"][0]
    }.items()
    # Models belong to no split: a split's selection and its counts leave them out.
    assert [e.path for e in back.select(["train"])] == ["train/train_000000.mcap"]
    assert back.splits == {"train": {"all": 1, "only-OR": 1}}
    # Keeping only the episodes drops the model whose checkpoint is no longer listed.
    assert back.with_files(back.select(["train"])).models == {}


def test_a_manifest_without_models_reads_and_writes_as_before():
    data = {
        "format_version": MANIFEST_FORMAT_VERSION,
        "generator_version": "0.4.0",
        "config": {},
        "files": [{"path": "train/a.mcap", "bytes": 1, "sha256": SHA, "split": "train"}],
    }
    m = loads_manifest(json.dumps(data))
    assert m.models == {} and m.model_paths == set()
    assert "models" not in json.loads(dumps_manifest(m))


def _model_json() -> dict:
    return json.loads(dumps_manifest(_with_model()))


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.update(models=[1]), "'models' must be an object"),
        (lambda d: d["models"].update(smsp=1), "must be an object"),
        (lambda d: d["models"]["smsp"].pop("path"), "no 'path'"),
        (lambda d: d["models"]["smsp"].update(path="models/x/best.pt"), "not listed"),
        (lambda d: d["models"]["smsp"].update(path="train/train_000000.mcap"), "no split"),
        (lambda d: d["models"]["smsp"].update(path="../x"), "unsafe"),
        (lambda d: d["models"].update({"a b": d["models"]["smsp"]}), "model name"),
        (lambda d: d["models"].update({"other": d["models"]["smsp"]}), "name one checkpoint"),
        (lambda d: d["models"]["smsp"].update(step=-1), "step"),
        (lambda d: d["models"]["smsp"].update(step=1.5), "step"),
        (lambda d: d["models"]["smsp"].update(selection_value="81"), "selection_value"),
        (lambda d: d["models"]["smsp"].update(selection_value=float("nan")), "selection_value"),
        (lambda d: d["models"]["smsp"].update(description="two\nlines"), "one line"),
        (lambda d: d["models"]["smsp"].update(model=["smsp"]), "model must be a string"),
        (lambda d: d["models"]["smsp"].update(config="x" * 500), "at most"),
    ],
)
def test_bad_model_entries_are_refused(mutate, message):
    data = _model_json()
    mutate(data)
    with pytest.raises(ManifestError, match=message):
        loads_manifest(json.dumps(data))


def test_a_manifest_nested_deeper_than_the_bound_is_refused_as_such():
    """100 levels: within Python's recursion limit, beyond any manifest's nesting."""
    with pytest.raises(ManifestError, match="nests too deeply: JSON nested 101 deep"):
        loads_manifest(b'{"files": ' + b"[" * 100 + b"]" * 100 + b"}")


def test_saving_the_same_manifest_leaves_the_file_and_its_time_alone(tmp_path):
    files = [FileEntry("train/train_000000.mcap", 12, SHA, "train", "only-OR")]
    m = Manifest(generator_version="0.1.0", config={"seed": 0}, files=files)
    path = save_manifest(tmp_path, m)
    os.utime(path, (1_000, 1_000))
    save_manifest(tmp_path, m)
    assert path.stat().st_mtime == 1_000  # unchanged: not rewritten
    more = [*files, FileEntry("val/val_000000.mcap", 5, SHA, "val", "single-F")]
    save_manifest(tmp_path, Manifest(generator_version="0.1.0", config={"seed": 0}, files=more))
    assert path.stat().st_mtime > 1_000
    assert {e.path for e in load_manifest(tmp_path).files} == {e.path for e in more}
