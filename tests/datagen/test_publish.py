"""Publishing to a folder and to fsspec memory://, then downloading back."""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Iterator
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import fsspec
import numpy as np
import pytest
from fsspec.implementations.memory import MemoryFileSystem

from datagen.cli import build_parser, main
from datagen.release.checkpoints import add_models
from datagen.release.publish import (
    CARD_NAME,
    PublishError,
    check_corpus_files,
    parse_hf_target,
    publish,
)
from schemas.locks import LOCK_NAME, LOCK_NAMES, FolderInUseError
from schemas.manifest import (
    MANIFEST_NAME,
    FileEntry,
    Manifest,
    ManifestError,
    load_manifest,
    save_manifest,
    sha256_file,
)
from schemas.transfer import download
from tests.helpers.fake_checkpoint import fake_checkpoint
from tests.helpers.lock_holder import held

CARD = "---\nlicense: cc-by-4.0\npretty_name: WarehouseSTL\n---\n# WarehouseSTL\n"


def make_corpus(root: Path, seed: int = 0) -> Manifest:
    """Small random episode files, a dataset card and a real manifest."""
    rng = np.random.default_rng(seed)
    entries = []
    for split, n in {"train": 4, "ood1": 2}.items():
        for i in range(n):
            data = rng.integers(0, 256, size=int(rng.integers(5_000, 30_000)), dtype=np.uint8)
            rel = f"{split}/{split}_{i:06d}.mcap"
            (root / split).mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(data.tobytes())
            digest = hashlib.sha256(data.tobytes()).hexdigest()
            entries.append(FileEntry(rel, int(data.size), digest, split, "single-F"))
    (root / CARD_NAME).write_text(CARD)
    manifest = Manifest(generator_version="0.1.0", config={"seed": seed}, files=entries)
    save_manifest(root, manifest)
    return manifest


@pytest.fixture
def corpus(tmp_path: Path) -> tuple[Path, Manifest]:
    root = tmp_path / "corpus"
    return root, make_corpus(root)


@pytest.fixture
def memory_url(tmp_path: Path) -> Iterator[str]:
    fs = fsspec.filesystem("memory")
    base = f"/published/{tmp_path.name}"
    yield f"memory://{base}"
    if fs.exists(base):
        fs.rm(base, recursive=True)


class _MemoryHandler(SimpleHTTPRequestHandler):
    """GET with Range straight out of an fsspec memory filesystem."""

    base = ""

    def log_message(self, *args: object) -> None:
        pass

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        fs = fsspec.filesystem("memory")
        path = f"{self.base}{self.path}"
        if not fs.isfile(path):
            self.send_error(404)
            return
        data = fs.cat_file(path)
        start = int(self.headers["Range"][6:].split("-")[0]) if "Range" in self.headers else 0
        self.send_response(206 if start else 200)
        if start:
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        self.send_header("Content-Length", str(len(data) - start))
        self.end_headers()
        self.wfile.write(data[start:])


@pytest.fixture
def http_over_memory() -> Iterator:
    servers: list[ThreadingHTTPServer] = []

    def start(memory_url: str) -> str:
        handler = type("H", (_MemoryHandler,), {"base": memory_url.removeprefix("memory://")})
        httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=httpd.serve_forever, args=(0.05,), daemon=True).start()
        servers.append(httpd)
        return f"http://127.0.0.1:{httpd.server_address[1]}"

    yield start
    for httpd in servers:
        httpd.shutdown()
        httpd.server_close()


def _same_files(a: Path, b: Path, manifest: Manifest) -> None:
    for e in manifest.files:
        assert hashlib.sha256((b / e.path).read_bytes()).hexdigest() == e.sha256
        assert (a / e.path).read_bytes() == (b / e.path).read_bytes()


def test_check_corpus_files_names_every_problem(corpus):
    root, manifest = corpus
    assert check_corpus_files(root) == []
    missing, short, flipped = (e.path for e in manifest.files[:3])
    (root / missing).unlink()
    (root / short).write_bytes((root / short).read_bytes()[:-1])
    data = bytearray((root / flipped).read_bytes())
    data[10] ^= 1
    (root / flipped).write_bytes(bytes(data))
    problems = check_corpus_files(root)
    assert len(problems) == 3
    assert any(missing in p and "missing" in p for p in problems)
    assert any(short in p and "bytes" in p for p in problems)
    assert any(flipped in p and "sha256" in p for p in problems)
    assert len(check_corpus_files(root, hashes=False)) == 2
    (root / MANIFEST_NAME).unlink()
    assert check_corpus_files(root)[0].startswith("manifest:")


def test_corpus_with_problems_is_not_published(corpus, tmp_path):
    root, manifest = corpus
    data = bytearray((root / manifest.files[0].path).read_bytes())
    data[0] ^= 1
    (root / manifest.files[0].path).write_bytes(bytes(data))
    target = tmp_path / "public"
    with pytest.raises(PublishError, match="1 problem") as info:
        publish(root, str(target), progress=False, deep=False)
    assert info.value.problems == [f"{manifest.files[0].path}: sha256 differs from the manifest"]
    assert "\n" not in str(info.value)
    assert not target.exists()


def test_publish_to_a_folder_then_download_back(corpus, tmp_path):
    root, manifest = corpus
    target = tmp_path / "public"
    report = publish(root, str(target), progress=False, deep=False)
    assert report.files == len(manifest.files) + 2  # episodes, card, manifest
    assert report.uploaded == report.files and report.skipped == 0
    assert (target / CARD_NAME).read_text() == CARD
    assert (target / MANIFEST_NAME).read_bytes() == (root / MANIFEST_NAME).read_bytes()
    assert not [p for p in target.rglob("*") if p.name.endswith(".tmp")]

    back = tmp_path / "back"
    download(str(target), back, progress=False)
    _same_files(root, back, manifest)

    again = publish(root, target.as_uri(), progress=False, deep=False)
    assert again.uploaded == 0 and again.skipped == again.files and again.bytes_uploaded == 0


def test_interrupted_folder_publish_finishes_on_rerun(corpus, tmp_path):
    root, _ = corpus
    manifest = load_manifest(root)  # publish order: the manifest's, sorted by path
    target = tmp_path / "public"
    k = 3
    blocker = target / manifest.files[k].path  # a folder where the k-th file must go
    blocker.mkdir(parents=True)
    with pytest.raises(OSError):
        publish(root, str(target), progress=False, deep=False)
    assert not (target / MANIFEST_NAME).exists(), "the manifest must come last"
    assert all((target / e.path).is_file() for e in manifest.files[:k])
    blocker.rmdir()
    report = publish(root, str(target), progress=False, deep=False)
    assert report.skipped == k and report.uploaded == report.files - k
    back = tmp_path / "back"
    download(str(target), back, progress=False)
    _same_files(root, back, manifest)


def test_publish_to_memory_then_download_back_over_http(
    corpus, tmp_path, memory_url, http_over_memory
):
    root, manifest = corpus
    report = publish(root, memory_url, progress=False, deep=False)
    assert report.uploaded == len(manifest.files) + 2
    fs = fsspec.filesystem("memory")
    base = memory_url.removeprefix("memory://")
    assert not [p for p in fs.find(base) if p.endswith(".uploading")]

    back = tmp_path / "back"
    download(http_over_memory(memory_url), back, progress=False)
    _same_files(root, back, manifest)
    assert (back / MANIFEST_NAME).read_bytes() == (root / MANIFEST_NAME).read_bytes()

    # Same size but other content remotely: the cheap hash catches it and it is sent again.
    victim = f"{base}/{manifest.files[0].path}"
    fs.pipe_file(victim, b"\0" * manifest.files[0].bytes)
    again = publish(root, memory_url, progress=False, deep=False)
    assert again.uploaded == 1 and again.skipped == again.files - 1
    assert fs.cat_file(victim) == (root / manifest.files[0].path).read_bytes()


class FlakyMemoryFileSystem(MemoryFileSystem):
    """An in-memory store whose connection drops after a number of uploads."""

    protocol = "flakymem"
    puts_left = 0

    @classmethod
    def _strip_protocol(cls, path):
        return super()._strip_protocol(path.replace("flakymem://", "memory://", 1))

    def put_file(self, lpath, rpath, *args, **kwargs):
        if FlakyMemoryFileSystem.puts_left <= 0:
            raise ConnectionError("connection to the store dropped")
        FlakyMemoryFileSystem.puts_left -= 1
        return super().put_file(lpath, rpath, *args, **kwargs)


def test_interrupted_fsspec_publish_finishes_on_rerun(corpus, memory_url):
    root, manifest = corpus
    fsspec.register_implementation("flakymem", FlakyMemoryFileSystem, clobber=True)
    url = memory_url.replace("memory://", "flakymem://")
    FlakyMemoryFileSystem.puts_left = 2
    with pytest.raises(PublishError, match="ConnectionError: connection to the store dropped"):
        publish(root, url, progress=False, deep=False)
    fs = fsspec.filesystem("memory")
    base = memory_url.removeprefix("memory://")
    assert not fs.exists(f"{base}/{MANIFEST_NAME}")
    FlakyMemoryFileSystem.puts_left = 100
    report = publish(root, url, progress=False, deep=False)
    assert report.skipped == 2 and report.uploaded == report.files - 2
    for e in manifest.files:
        assert fs.cat_file(f"{base}/{e.path}") == (root / e.path).read_bytes()
    assert fs.cat_file(f"{base}/{MANIFEST_NAME}") == (root / MANIFEST_NAME).read_bytes()


def test_hub_targets_are_validated_before_any_network(corpus):
    root, _ = corpus
    assert parse_hf_target("hf://datasets/warehouse-stl/warehouse-stl-v1") == (
        "warehouse-stl/warehouse-stl-v1",
        None,
    )
    assert parse_hf_target("hf://datasets/org/name@v1") == ("org/name", "v1")
    for bad in ["hf://datasets/org", "hf://models/org/name", "hf://datasets/o/n/extra"]:
        with pytest.raises(PublishError, match="expected hf://datasets/ORG/NAME"):
            publish(root, bad, progress=False, deep=False)


def test_link_in_the_target_folder_is_refused(corpus, tmp_path):
    root, _ = corpus
    outside = tmp_path / "outside"
    outside.mkdir()
    target = tmp_path / "public"
    target.mkdir()
    (target / "train").symlink_to(outside, target_is_directory=True)
    with pytest.raises(ManifestError, match="link"):
        publish(root, str(target), progress=False, deep=False)
    assert not list(outside.iterdir())


@pytest.mark.parametrize("where", ["itself", "ood2", "deeper/still", "file_url"])
def test_a_target_inside_the_corpus_is_refused(corpus, where):
    """``publish c --to c/ood2`` once published the corpus into itself."""
    root, _ = corpus
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    target = root if where in ("itself", "file_url") else root / where
    to = target.as_uri() if where == "file_url" else str(target)
    with pytest.raises(PublishError, match="corpus folder"):
        publish(root, to, progress=False, deep=False)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before
    assert main(["publish", str(root), "--to", str(root / "ood2"), "--quiet"]) == 2


def test_cli_publish_and_download(corpus, tmp_path, capsys):
    root, manifest = corpus
    target = tmp_path / "public"
    assert main(["publish", str(root), "--to", str(target), "--quiet", "--files-only"]) == 0
    assert capsys.readouterr().out.startswith(f"published {len(manifest.files) + 2} files")

    back = tmp_path / "back"
    argv = ["download", str(target), "--split", "ood1", "--to", str(back), "--workers", "2"]
    assert main([*argv, "--quiet"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and "2 downloaded" in out
    assert sorted(p.name for p in (back / "ood1").iterdir()) == [
        e.path.split("/")[1] for e in manifest.files if e.split == "ood1"
    ]

    assert main(["download", str(target), "--split", "ood3", "--to", str(back)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "ood3" in err and "ood1, train" in err
    assert main(["download", str(target), "--split", "nope", "--to", str(back)]) == 2
    usage, err = capsys.readouterr().err.split("\ndatagen download: error: ")
    assert usage.startswith("usage: datagen download ") and err.count("\n") == 1
    assert "unknown split 'nope' (valid: train, val, test, ood0, ood1, ood2, ood3, all)" in err

    assert main(["publish", str(tmp_path / "nothing"), "--to", str(target)]) == 2
    assert "no manifest.json" in capsys.readouterr().err


def test_cli_download_defaults_to_the_published_corpus():
    args = build_parser().parse_args(["download"])
    assert args.source == "hf://datasets/warehouse-stl/warehouse-stl-v1"
    assert args.splits is None and args.workers == 4


def test_a_real_corpus_published_then_downloaded_over_http_verifies(built, tmp_path):
    """Deep verification before publishing, then a download that verifies with equal hashes."""
    import functools
    import threading
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

    from datagen.release.verify import verify_corpus

    root, _ = built
    site = tmp_path / "site"
    report = publish(root, str(site), progress=False)
    assert report.files == len(load_manifest(root).files) + 1 + (root / CARD_NAME).is_file()
    handler = functools.partial(SimpleHTTPRequestHandler, directory=str(site))
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}"
        got = download(url, tmp_path / "down", workers=2, progress=False)
    finally:
        server.shutdown()
    assert not got.failed
    assert verify_corpus(tmp_path / "down").ok
    ours = {e.path: e.sha256 for e in load_manifest(root).files}
    theirs = {e.path: e.sha256 for e in load_manifest(tmp_path / "down").files}
    assert ours == theirs
    for path, digest in ours.items():
        assert sha256_file(tmp_path / "down" / path) == digest


def test_deep_verification_refuses_a_train_episode_copied_into_test(built, kit, tmp_path):
    """Files that match their manifest but break the splits are not published."""
    import shutil

    root = tmp_path / "corpus"
    shutil.copytree(built[0], root)
    target = root / "test" / "test_000000.mcap"
    shutil.copyfile(root / "train" / "train_000000.mcap", target)
    kit.refresh_entry(root, "test/test_000000.mcap")
    assert publish(root, str(tmp_path / "ok"), progress=False, deep=False).files > 0
    with pytest.raises(PublishError, match="problem"):
        publish(root, str(tmp_path / "site"), progress=False)
    assert not (tmp_path / "site" / "manifest.json").exists()


def _files(folder: Path) -> set[str]:
    return {
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.is_file() and p.name not in LOCK_NAMES
    }


def test_a_republish_leaves_exactly_the_new_manifests_files(corpus, tmp_path):
    root, _ = corpus
    target = tmp_path / "public"
    publish(root, str(target), progress=False, deep=False)
    # A smaller corpus, published over the first: its dropped files must go.
    manifest = load_manifest(root)
    kept = [e for e in manifest.files if e.split == "train"]
    (root / "ood1").rename(tmp_path / "ood1-gone")
    save_manifest(root, Manifest(manifest.generator_version, manifest.config, kept))
    (target / "train" / ".train_000001.mcap.abc123.tmp").write_bytes(b"half a file")
    report = publish(root, str(target), progress=False, deep=False)
    want = {e.path for e in kept} | {CARD_NAME, MANIFEST_NAME}
    assert _files(target) == want
    assert not (target / "ood1").exists()
    assert sorted(report.removed) == [
        "ood1/ood1_000000.mcap",
        "ood1/ood1_000001.mcap",
        "train/.train_000001.mcap.abc123.tmp",
    ]
    assert "3 no longer listed removed" in report.summary()
    back = tmp_path / "back"
    download(str(target), back, progress=False)
    assert {e.path for e in load_manifest(back).files} == {e.path for e in kept}


def test_keep_stale_keeps_an_earlier_publishs_files(corpus, tmp_path, capsys):
    root, manifest = corpus
    target = tmp_path / "public"
    publish(root, str(target), progress=False, deep=False)
    (target / "ood1" / "ood1_000009.mcap").write_bytes(b"from an older corpus")
    argv = ["publish", str(root), "--to", str(target), "--files-only", "--quiet"]
    assert main([*argv, "--keep-stale"]) == 0
    assert (target / "ood1" / "ood1_000009.mcap").exists()
    assert main(argv) == 0
    assert "1 no longer listed removed" in capsys.readouterr().out
    assert not (target / "ood1" / "ood1_000009.mcap").exists()


def test_a_first_publish_leaves_a_folders_other_files(corpus, tmp_path):
    root, _ = corpus
    target = tmp_path / "public"
    target.mkdir()
    (target / "notes.txt").write_text("mine")
    (target / ".manifest.json.x1y2z3.tmp").write_text("left by a kill -9")
    report = publish(root, str(target), progress=False, deep=False)
    assert (target / "notes.txt").read_text() == "mine"
    assert report.removed == [".manifest.json.x1y2z3.tmp"]


def test_a_publish_into_a_folder_in_use_is_refused(corpus, tmp_path, capsys):
    root, _ = corpus
    target = tmp_path / "public"
    with held(target, "datagen publish") as pid:
        argv = ["publish", str(root), "--to", str(target), "--files-only", "--quiet"]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"in use by PID {pid} (datagen publish)" in err[0], err
    assert not (target / MANIFEST_NAME).exists()
    (root / LOCK_NAME).touch()  # a built corpus has one
    with held(root, "datagen build"), pytest.raises(FolderInUseError, match="cannot read it"):
        publish(root, str(target), progress=False, deep=False)


def test_reference_models_are_published_and_downloaded_when_asked(
    corpus, tmp_path, memory_url, http_over_memory
):
    root, _ = corpus
    add_models(root, {"smsp": fake_checkpoint(tmp_path / "runs" / "best.pt")})
    manifest = load_manifest(root)
    model = manifest.models["smsp"].path
    target = tmp_path / "published"
    publish(root, str(target), progress=False, deep=False)
    publish(root, memory_url, progress=False, deep=False)
    fs = fsspec.filesystem("memory")
    assert (
        fs.cat_file(f"{memory_url.removeprefix('memory://')}/{model}")
        == (root / model).read_bytes()
    )
    assert (target / model).read_bytes() == (root / model).read_bytes()
    for source in (str(target), http_over_memory(memory_url)):
        back = tmp_path / f"back-{source.split(':', 1)[0]}"
        download(source, back, splits=["ood1"], progress=False)
        assert not (back / "models").exists() and load_manifest(back).models == {}
        download(source, back, splits=["ood1"], models=True, progress=False)
        assert (back / model).read_bytes() == (root / model).read_bytes()
        assert load_manifest(back).models == manifest.models
    # The CLI: ``--models`` with a split, and a whole-corpus download brings them too.
    whole = tmp_path / "whole"
    assert main(["download", str(target), "--to", str(whole), "--quiet"]) == 0
    assert (whole / MANIFEST_NAME).read_bytes() == (root / MANIFEST_NAME).read_bytes()
    some = tmp_path / "some"
    assert (
        main(["download", str(target), "--split", "ood1", "--models", "--to", str(some), "--quiet"])
        == 0
    )
    assert (some / model).is_file() and not (some / "train").exists()


def test_the_publish_bar_is_labelled_and_counts_mib_as_the_summary(corpus, tmp_path, capsys):
    root, _ = corpus
    report = publish(root, str(tmp_path / "public"), deep=False)
    err = capsys.readouterr().err
    assert "publish: " in err and "100%" in err
    assert " MiB" in err and " MB" not in err and "MiB" in report.summary()
