"""Downloads against a real HTTP server on loopback that can be told to misbehave."""

from __future__ import annotations

import hashlib
import json
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

import loaders.download as consumer
import schemas.transfer as core
import schemas.transfer.downloader as downloader
from schemas.locks import LOCK_NAME, FolderInUseError
from schemas.manifest import (
    MANIFEST_NAME,
    FileEntry,
    Manifest,
    ManifestError,
    ModelEntry,
    load_manifest,
    save_manifest,
)
from schemas.transfer import (
    DEFAULT_SOURCE,
    PART_SUFFIX,
    DownloadError,
    default_target,
    download,
    part_path,
    resolve_source,
)
from tests.helpers.lock_holder import held

SUBSETS = ("single-F", "single-G", "only-AND", "only-OR", "and-or")


def make_corpus(root: Path, seed: int = 0, counts: dict[str, int] | None = None) -> Manifest:
    """A corpus of small random files with a real manifest."""
    rng = np.random.default_rng(seed)
    entries = []
    for split, n in (counts or {"train": 3, "test": 2, "ood2": 2}).items():
        for i in range(n):
            data = rng.integers(0, 256, size=int(rng.integers(20_000, 60_000)), dtype=np.uint8)
            rel = f"{split}/{split}_{i:06d}.mcap"
            path = root / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data.tobytes())
            entries.append(
                FileEntry(
                    path=rel,
                    bytes=int(data.size),
                    sha256=hashlib.sha256(data.tobytes()).hexdigest(),
                    split=split,
                    subset=SUBSETS[i % len(SUBSETS)],
                )
            )
    manifest = Manifest(generator_version="0.1.0", config={"seed": seed}, files=entries)
    save_manifest(root, manifest)
    return manifest


@dataclass
class Server:
    """Serves ``root`` under ``prefix`` with Range support, and misbehaves on request."""

    root: Path
    prefix: str = ""
    cut_after: dict[str, int] = field(default_factory=dict)  # path -> bytes sent before the cut
    cuts_left: dict[str, int] = field(default_factory=dict)  # path -> how many responses to cut
    corrupt: set[str] = field(default_factory=set)  # paths served with one byte flipped
    oversize: dict[str, int] = field(default_factory=dict)  # path -> extra bytes appended
    no_length: set[str] = field(default_factory=set)  # paths served without Content-Length
    ignore_range: bool = False  # answer Range requests with 200 and the whole file
    refuse_range: bool = False  # answer Range requests with 416
    redirect_to: str | None = None  # base URL to redirect file requests to (302)
    trickle: dict[str, float] = field(default_factory=dict)  # path -> seconds between bytes
    stall_after: dict[str, int] = field(default_factory=dict)  # path -> bytes, then silence
    reset_after: dict[str, int] = field(default_factory=dict)  # path -> bytes, then a TCP reset
    length_delta: dict[str, int] = field(default_factory=dict)  # path -> Content-Length error
    manifests: list[bytes] = field(default_factory=list)  # served in turn, then the file's
    requests: list[tuple[str, str | None, str | None]] = field(default_factory=list)
    url: str = ""
    lock: threading.Lock = field(default_factory=threading.Lock)
    stop: threading.Event = field(default_factory=threading.Event)  # ends stalls and trickles

    def fetched(self, path: str) -> list[str | None]:
        """Range headers of the requests for ``path`` (None for a plain GET)."""
        return [rng for p, rng, _ in self.requests if p == path]


def _handler(server: Server) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_GET(self) -> None:  # noqa: N802 - http.server's naming
            if not self.path.startswith(server.prefix + "/"):
                self.send_error(404)
                return
            rel = self.path[len(server.prefix) + 1 :]
            rng = self.headers.get("Range")
            with server.lock:
                server.requests.append((rel, rng, self.headers.get("Authorization")))
            if server.redirect_to and rel != MANIFEST_NAME:
                self.send_response(302)
                self.send_header("Location", f"{server.redirect_to}/{rel}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            path = server.root / rel
            if rel == MANIFEST_NAME and server.manifests:
                with server.lock:
                    data = server.manifests.pop(0)
            elif not path.is_file():
                self.send_error(404)
                return
            else:
                data = path.read_bytes()
            if rel in server.corrupt:
                data = bytes([data[0] ^ 0xFF]) + data[1:]
            data += b"\0" * server.oversize.get(rel, 0)
            start = 0
            if rng and not server.ignore_range:
                start = int(rng.removeprefix("bytes=").split("-")[0])
                if server.refuse_range or start >= len(data):
                    self.send_error(416)
                    return
                self.send_response(206)
                self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
            else:
                self.send_response(200)
            body = data[start:]
            if rel not in server.no_length:
                length = len(body) + server.length_delta.get(rel, 0)
                self.send_header("Content-Length", str(length))
            self.end_headers()
            if rel in server.trickle:
                for k in range(len(body)):
                    if server.stop.wait(server.trickle[rel]):
                        return
                    self.wfile.write(body[k : k + 1])
                    self.wfile.flush()
                return
            if rel in server.stall_after:
                self.wfile.write(body[: server.stall_after[rel]])
                self.wfile.flush()
                server.stop.wait(30)
                return
            if rel in server.reset_after:
                self.wfile.write(body[: server.reset_after[rel]])
                self.wfile.flush()
                # SO_LINGER with a zero timeout: close() sends a reset, not a FIN.
                self.connection.setsockopt(
                    socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0)
                )
                self.connection.close()
                self.close_connection = True
                return
            with server.lock:
                cut = server.cuts_left.get(rel, 0) > 0
                if cut:
                    server.cuts_left[rel] -= 1
            if cut:
                self.wfile.write(body[: server.cut_after[rel]])
                self.wfile.flush()
                self.close_connection = True
                return
            self.wfile.write(body)

    return Handler


@pytest.fixture
def serve() -> Iterator:
    started: list[tuple[Server, ThreadingHTTPServer]] = []

    def start(root: Path, prefix: str = "") -> Server:
        server = Server(root=root, prefix=prefix)
        httpd = ThreadingHTTPServer(("127.0.0.1", 0), _handler(server))
        httpd.daemon_threads = True
        threading.Thread(target=httpd.serve_forever, args=(0.05,), daemon=True).start()
        started.append((server, httpd))
        server.url = f"http://127.0.0.1:{httpd.server_address[1]}{prefix}"
        return server

    yield start
    for server, httpd in started:
        server.stop.set()
        httpd.shutdown()
        httpd.server_close()


@pytest.fixture
def corpus(tmp_path: Path) -> tuple[Path, Manifest]:
    root = tmp_path / "published"
    return root, make_corpus(root)


def _assert_identical(root: Path, copy: Path, entries: list[FileEntry]) -> None:
    for e in entries:
        assert (copy / e.path).read_bytes() == (root / e.path).read_bytes(), e.path
        assert hashlib.sha256((copy / e.path).read_bytes()).hexdigest() == e.sha256


def _quick(source: str, to: Path, **kw) -> object:
    kw.setdefault("progress", False)
    kw.setdefault("backoff_s", 0.0)
    return download(source, to, **kw)


def test_download_everything_and_second_run_transfers_nothing(serve, corpus, tmp_path):
    root, manifest = corpus
    server = serve(root)
    to = tmp_path / "copy"
    report = _quick(server.url, to)
    _assert_identical(root, to, manifest.files)
    assert report.files == len(manifest.files) == report.downloaded
    assert report.bytes_transferred == sum(e.bytes for e in manifest.files)
    assert report.manifest_written
    assert (to / MANIFEST_NAME).read_bytes() == (root / MANIFEST_NAME).read_bytes()
    assert not list(to.rglob(f"*{PART_SUFFIX}"))

    server.requests.clear()
    again = _quick(server.url, to)
    assert again.bytes_transferred == 0 and again.downloaded == 0
    assert again.skipped == len(manifest.files)
    assert [p for p, _, _ in server.requests] == [MANIFEST_NAME]


def test_only_the_requested_split_is_fetched(serve, corpus, tmp_path):
    root, manifest = corpus
    server = serve(root)
    to = tmp_path / "copy"
    report = _quick(server.url, to, splits=["ood2"])
    ood2 = [e for e in manifest.files if e.split == "ood2"]
    assert sorted(p for p, _, _ in server.requests) == sorted(
        [MANIFEST_NAME] + [e.path for e in ood2]
    )
    assert report.files == len(ood2) and not (to / "train").exists()
    assert set(load_manifest(to).splits) == {"ood2"}
    _assert_identical(root, to, ood2)

    # A later split joins the earlier one in the local manifest; ood2 is checked, not re-fetched.
    server.requests.clear()
    report = _quick(server.url, to, splits=["test"])
    assert set(load_manifest(to).splits) == {"ood2", "test"}
    assert report.skipped == len(ood2)
    assert all(p.startswith(("test/", MANIFEST_NAME)) for p, _, _ in server.requests)


def test_unknown_split_names_the_available_ones_and_writes_nothing(serve, corpus, tmp_path):
    root, _ = corpus
    server = serve(root)
    to = tmp_path / "copy"
    with pytest.raises(ManifestError, match=r"ood9.*ood2, test, train"):
        _quick(server.url, to, splits=["ood9"])
    assert not to.exists()


def test_cut_connection_resumes_with_a_range_request(serve, corpus, tmp_path):
    root, manifest = corpus
    server = serve(root)
    victim = manifest.files[0].path
    server.cut_after[victim] = 7_000
    server.cuts_left[victim] = 1
    to = tmp_path / "copy"
    report = _quick(server.url, to, splits=[manifest.files[0].split])
    assert server.fetched(victim) == [None, "bytes=7000-"]
    assert report.resumed == 1
    _assert_identical(root, to, [e for e in manifest.files if e.split == manifest.files[0].split])


def test_interrupted_run_is_resumed_by_the_next_run(serve, corpus, tmp_path):
    root, manifest = corpus
    server = serve(root)
    victim = next(e for e in manifest.files if e.split == "ood2")
    server.cut_after[victim.path] = 12_345
    server.cuts_left[victim.path] = 1
    to = tmp_path / "copy"
    with pytest.raises(DownloadError, match=victim.path) as info:
        _quick(server.url, to, splits=["ood2"], retries=0)
    assert set(info.value.failures) == {victim.path}
    part = part_path(to / victim.path)
    assert part.stat().st_size == 12_345
    assert not (to / MANIFEST_NAME).exists(), "an incomplete download must not get a manifest"
    report = _quick(server.url, to, splits=["ood2"], retries=0)
    assert server.fetched(victim.path)[-1] == "bytes=12345-"
    assert report.resumed == 1 and report.skipped == 1
    assert report.bytes_transferred == victim.bytes - 12_345
    _assert_identical(root, to, [e for e in manifest.files if e.split == "ood2"])
    assert not part.exists()


@pytest.mark.parametrize("mode", ["ignore_range", "refuse_range"])
def test_server_without_ranges_restarts_the_file(serve, corpus, tmp_path, mode):
    root, manifest = corpus
    server = serve(root)
    setattr(server, mode, True)
    entry = manifest.files[0]
    to = tmp_path / "copy"
    part = part_path(to / entry.path)
    part.parent.mkdir(parents=True)
    part.write_bytes((root / entry.path).read_bytes()[:5_000])
    _quick(server.url, to, splits=[entry.split])
    _assert_identical(root, to, [entry])
    assert server.fetched(entry.path)[0] == "bytes=5000-"


def test_corrupted_file_on_the_server_is_reported_not_kept(serve, corpus, tmp_path):
    root, manifest = corpus
    server = serve(root)
    bad = next(e for e in manifest.files if e.split == "test")
    server.corrupt.add(bad.path)
    to = tmp_path / "copy"
    with pytest.raises(DownloadError, match="sha256 mismatch") as info:
        _quick(server.url, to, splits=["test"], retries=2)
    assert list(info.value.failures) == [bad.path]
    assert len(server.fetched(bad.path)) == 3, "a mismatch is retried, then reported"
    assert not (to / bad.path).exists() and not part_path(to / bad.path).exists()
    assert not (to / MANIFEST_NAME).exists()
    # The other files of the split did complete.
    good = [e for e in manifest.files if e.split == "test" and e.path != bad.path]
    _assert_identical(root, to, good)
    assert info.value.report is not None and info.value.report.downloaded == len(good)


def test_corrupted_local_part_is_discarded(serve, corpus, tmp_path):
    root, manifest = corpus
    server = serve(root)
    entry = manifest.files[1]
    to = tmp_path / "copy"
    part = part_path(to / entry.path)
    part.parent.mkdir(parents=True)
    part.write_bytes(b"\xaa" * 4_000)  # not a prefix of the real file
    _quick(server.url, to, splits=[entry.split])
    _assert_identical(root, to, [entry])
    assert server.fetched(entry.path) == ["bytes=4000-", None]


def test_existing_file_with_wrong_content_is_replaced(serve, corpus, tmp_path):
    root, manifest = corpus
    server = serve(root)
    entry = manifest.files[0]
    to = tmp_path / "copy"
    (to / entry.path).parent.mkdir(parents=True)
    (to / entry.path).write_bytes(b"\0" * entry.bytes)
    report = _quick(server.url, to, splits=[entry.split])
    _assert_identical(root, to, [entry])
    assert report.skipped == 0


@pytest.mark.parametrize("with_length", [True, False])
def test_file_larger_than_manifest_is_refused(serve, corpus, tmp_path, with_length):
    root, manifest = corpus
    server = serve(root)
    big = manifest.files[0]
    server.oversize[big.path] = 3 << 20
    if not with_length:
        server.no_length.add(big.path)
    to = tmp_path / "copy"
    with pytest.raises(DownloadError, match="larger than manifest"):
        _quick(server.url, to, splits=[big.split], retries=3)
    assert len(server.fetched(big.path)) == 1, "an oversize file is not worth another try"
    assert not (to / big.path).exists() and not part_path(to / big.path).exists()


def _raw_manifest(root: Path, path: str) -> None:
    text = json.loads((root / MANIFEST_NAME).read_text())
    text["files"][0]["path"] = path
    (root / MANIFEST_NAME).write_text(json.dumps(text))


@pytest.mark.parametrize("path", ["../../x", "/etc/passwd", "train/../../../x", "a\\..\\x"])
def test_unsafe_manifest_path_is_refused_before_any_transfer(serve, corpus, tmp_path, path):
    root, _ = corpus
    _raw_manifest(root, path)
    server = serve(root)
    to = tmp_path / "deep" / "copy"
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(ManifestError):
        _quick(server.url, to)
    assert [p for p, _, _ in server.requests] == [MANIFEST_NAME]
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_link_in_the_target_is_refused(serve, corpus, tmp_path):
    root, _ = corpus
    server = serve(root)
    outside = tmp_path / "outside"
    outside.mkdir()
    to = tmp_path / "copy"
    to.mkdir()
    (to / "train").symlink_to(outside, target_is_directory=True)
    with pytest.raises(ManifestError, match="link"):
        _quick(server.url, to)
    assert not list(outside.iterdir())
    assert [p for p, _, _ in server.requests] == [MANIFEST_NAME]


def test_planted_part_link_is_not_written_through(serve, corpus, tmp_path):
    root, manifest = corpus
    server = serve(root)
    entry = manifest.files[0]
    victim = tmp_path / "victim.txt"
    victim.write_bytes(b"keep me")
    to = tmp_path / "copy"
    (to / entry.path).parent.mkdir(parents=True)
    (part_path(to / entry.path)).symlink_to(victim)
    with pytest.raises(DownloadError, match="link"):
        _quick(server.url, to, splits=[entry.split])
    assert victim.read_bytes() == b"keep me"


def test_local_folder_and_file_url_sources(corpus, tmp_path):
    root, manifest = corpus
    for i, source in enumerate([str(root), root.as_uri()]):
        to = tmp_path / f"copy{i}"
        report = _quick(source, to, workers=2)
        _assert_identical(root, to, manifest.files)
        assert report.downloaded == len(manifest.files)


def test_link_in_a_local_source_is_not_followed(corpus, tmp_path):
    root, manifest = corpus
    secret = tmp_path / "secret.bin"
    entry = manifest.files[0]
    secret.write_bytes((root / entry.path).read_bytes())
    (root / entry.path).unlink()
    (root / entry.path).symlink_to(secret)
    with pytest.raises(DownloadError, match="link") as info:
        _quick(str(root), tmp_path / "copy", retries=0)
    assert list(info.value.failures) == [entry.path]


def test_resolve_source(monkeypatch):
    monkeypatch.delenv("HF_ENDPOINT", raising=False)
    monkeypatch.delenv("HF_TOKEN", raising=False)
    assert resolve_source(DEFAULT_SOURCE) == (
        "https://huggingface.co/datasets/warehouse-stl/warehouse-stl-v1/resolve/main",
        {},
    )
    monkeypatch.setenv("HF_ENDPOINT", "http://mirror.local/")
    base, headers = resolve_source("hf://datasets/a/b@v1.0")
    assert base == "http://mirror.local/datasets/a/b/resolve/v1.0" and headers == {}
    assert resolve_source("https://x.org/corpus/") == ("https://x.org/corpus", {})
    assert resolve_source("file:///data/c") == ("/data/c", {})
    assert resolve_source("s3://bucket/corpus/") == ("s3://bucket/corpus", {})
    for bad in ["hf://models/a/b", "hf://datasets/a", "hf://datasets/a/../b", "ftp://x/y"]:
        with pytest.raises(DownloadError):
            resolve_source(bad)
    assert default_target(DEFAULT_SOURCE) == "warehouse-stl-v1"
    assert default_target("hf://datasets/a/b@v2") == "b"
    # A URL's folder is the last part of its path, never its host and port.
    assert default_target("http://127.0.0.1:8765") == "warehouse-stl"
    assert default_target("http://127.0.0.1:8765/") == "warehouse-stl"
    assert default_target("https://x.org:8443/corpora/my%20corpus/") == "my corpus"
    assert default_target("https://x.org/c/..") == "warehouse-stl"


def test_bad_arguments_and_missing_source(tmp_path):
    with pytest.raises(DownloadError, match="does not exist"):
        _quick(str(tmp_path / "nowhere"), tmp_path / "copy")
    with pytest.raises(ValueError, match="workers"):
        _quick(str(tmp_path), tmp_path / "copy", workers=0)


def test_progress_bar_reaches_the_end(serve, corpus, tmp_path, capsys):
    root, manifest = corpus
    server = serve(root)
    download(server.url, tmp_path / "copy", splits=["ood2"], progress=True)
    assert (tmp_path / "copy" / MANIFEST_NAME).exists()
    err = capsys.readouterr().err
    assert "100%" in err and "download: " in err and " MiB" in err and " MB" not in err
    # Before the first byte: one line of files, bytes and what is already there.
    entries = [e for e in manifest.files if e.split in ("ood2", "")]
    size = sum(e.bytes for e in entries) / 2**20
    assert err.startswith(f"{len(entries)} files ({size:.1f} MiB) from ")
    assert "0 already present (0.0 MiB" in err.splitlines()[0]
    download(server.url, tmp_path / "copy", progress=True)
    first = capsys.readouterr().err.splitlines()[0]
    assert f"{len(manifest.files)} files (" in first
    assert f"{len(entries)} already present ({size:.1f} MiB" in first


def test_consumer_entry_point_reuses_the_core_without_torch(serve, corpus, tmp_path, capsys):
    assert consumer.download is core.download and consumer.DownloadError is core.DownloadError
    code = "import sys, loaders.download; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0

    root, manifest = corpus
    server = serve(root)
    to = tmp_path / "copy"
    assert consumer.ensure_corpus(to, ["ood2"], server.url, progress=False) == to
    first = len(server.requests)
    assert consumer.ensure_corpus(to, ["ood2"], server.url, progress=False) == to
    assert len(server.requests) == first, "a complete local split needs no network"
    consumer.ensure_corpus(to, ["ood2", "test"], server.url, progress=False)
    assert set(load_manifest(to).splits) == {"ood2", "test"}

    assert consumer.main([server.url, "--split", "train", "--to", str(to), "--quiet"]) == 0
    assert "downloaded" in capsys.readouterr().out
    assert consumer.main([server.url, "--split", "ood7", "--to", str(to)]) == 2
    assert "ood7" in capsys.readouterr().err


# --------------------------------------------------------------------------- hostile sources


def _fast(**kw: object) -> dict[str, object]:
    """Download options that give up on slow transfers within a second."""
    return {"stall_timeout_s": 0.5, "min_rate": 2_000.0, "rate_window_s": 0.4, **kw}


def _entry_for(root: Path, rel: str, data: bytes, split: str = "ood2") -> dict[str, object]:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return {
        "path": rel,
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "split": split,
        "subset": "",
    }


def _write_raw_manifest(root: Path, files: list[dict[str, object]]) -> bytes:
    text = json.dumps({"format_version": 2, "generator_version": "x", "config": {}, "files": files})
    (root / MANIFEST_NAME).write_text(text)
    return text.encode()


@pytest.mark.parametrize("workers", [1, 4])
def test_entries_named_like_temporary_files_do_not_collide(serve, tmp_path, workers):
    """Entries X.part (listed first) and X: the downloader's own temporary name of X once
    was X.part, so X's transfer took the other entry's file for its partial download, deleted
    it and reported '2 downloaded, 0 failed'."""
    root = tmp_path / "published"
    rng = np.random.default_rng(7)
    a = rng.integers(0, 256, 30_000, dtype=np.uint8).tobytes()
    b = rng.integers(0, 256, 30_000, dtype=np.uint8).tobytes()
    files = [
        _entry_for(root, "ood2/a.mcap.part", b),
        _entry_for(root, "ood2/a.mcap", a),
        _entry_for(root, "ood2/a.mcap.part.part", a[:5_000]),
    ]
    _write_raw_manifest(root, files)
    server = serve(root)
    to = tmp_path / "copy"
    report = _quick(server.url, to, workers=workers)
    assert report.downloaded == 3 and not report.failed
    for f in files:
        assert (to / str(f["path"])).read_bytes() == (root / str(f["path"])).read_bytes()
    assert load_manifest(to).files  # and the local manifest lists them all
    assert not [p for p in to.rglob("*") if p.name.startswith(".") and p.name != LOCK_NAME]


@pytest.mark.parametrize("name", ["manifest.json", "MANIFEST.json", "Manifest.JSON"])
def test_a_manifest_listing_itself_is_refused(serve, corpus, tmp_path, name):
    """A source that serves another manifest on a second request could plant the local
    manifest through such an entry, and ensure_corpus then trusted the folder."""
    root, _ = corpus
    planted = _write_raw_manifest(tmp_path, [])  # what the second request would serve
    entries = json.loads((root / MANIFEST_NAME).read_text())["files"]
    entries.append(
        {
            "path": name,
            "bytes": len(planted),
            "sha256": hashlib.sha256(planted).hexdigest(),
            "split": "",
            "subset": "",
        }
    )
    first = json.dumps(
        {"format_version": 2, "generator_version": "x", "config": {}, "files": entries}
    )
    server = serve(root)
    server.manifests = [first.encode(), planted]
    to = tmp_path / "copy"
    with pytest.raises(ManifestError, match="reserved"):
        _quick(server.url, to)
    assert [p for p, _, _ in server.requests] == [MANIFEST_NAME]
    assert not (to / MANIFEST_NAME).exists()


def test_case_and_folder_collisions_are_refused(tmp_path):
    for files in (
        [("train/A.mcap", "train"), ("train/a.mcap", "train")],
        [("train", ""), ("train/a.mcap", "train")],
    ):
        entries = [FileEntry(p, 1, "0" * 64, split) for p, split in files]
        with pytest.raises(ManifestError):
            Manifest(generator_version="x", config={}, files=entries)


def test_ensure_corpus_trusts_a_local_manifest_only_when_its_files_check(serve, corpus, tmp_path):
    root, manifest = corpus
    server = serve(root)
    to = tmp_path / "copy"
    ood2 = [e for e in manifest.files if e.split == "ood2"]
    # A manifest planted without its files (or with a file cut short): the folder is not
    # complete, so the source is asked and the files fetched.
    save_manifest(to, Manifest(generator_version="x", config={}, files=ood2))
    (to / ood2[0].path).parent.mkdir(parents=True)
    (to / ood2[0].path).write_bytes(b"short")
    assert consumer.ensure_corpus(to, ["ood2"], server.url, progress=False) == to
    _assert_identical(root, to, ood2)
    assert server.requests
    # Complete now: no network. With verify=True a changed byte is noticed.
    server.requests.clear()
    consumer.ensure_corpus(to, ["ood2"], server.url, progress=False)
    assert not server.requests
    data = bytearray((to / ood2[1].path).read_bytes())
    data[0] ^= 1
    (to / ood2[1].path).write_bytes(bytes(data))
    consumer.ensure_corpus(to, ["ood2"], server.url, progress=False)
    assert not server.requests, "sizes alone are checked by default"
    consumer.ensure_corpus(to, ["ood2"], server.url, progress=False, verify=True)
    _assert_identical(root, to, ood2)


def test_a_trickling_server_is_given_up_with_the_bytes_kept(serve, corpus, tmp_path):
    """One byte every 50 ms kept a transfer open for ever (only a per-read timeout)."""
    root, manifest = corpus
    entry = manifest.files[0]
    server = serve(root)
    server.trickle[entry.path] = 0.05
    to = tmp_path / "copy"
    started = time.monotonic()
    with pytest.raises(DownloadError, match="too slow") as info:
        _quick(server.url, to, splits=[entry.split], retries=0, **_fast())
    assert time.monotonic() - started < 10
    assert "kept to resume from" in info.value.failures[entry.path]
    kept = part_path(to / entry.path).stat().st_size
    assert 0 < kept < entry.bytes
    del server.trickle[entry.path]
    _quick(server.url, to, splits=[entry.split], **_fast())
    assert server.fetched(entry.path)[-1] == f"bytes={kept}-"
    _assert_identical(root, to, [e for e in manifest.files if e.split == entry.split])


def test_a_stall_after_half_a_file_keeps_the_half(serve, corpus, tmp_path):
    """The half received was lost (a 0-byte .part) when a stall ended the transfer."""
    root, manifest = corpus
    entry = manifest.files[0]
    half = entry.bytes // 2
    server = serve(root)
    server.stall_after[entry.path] = half
    to = tmp_path / "copy"
    with pytest.raises(DownloadError, match="stalled") as info:
        _quick(server.url, to, splits=[entry.split], retries=0, **_fast(min_rate=0.0))
    assert f"{half} bytes kept" in str(info.value)
    assert part_path(to / entry.path).stat().st_size == half
    del server.stall_after[entry.path]
    report = _quick(server.url, to, splits=[entry.split], **_fast())
    assert report.resumed == 1 and server.fetched(entry.path)[-1] == f"bytes={half}-"
    _assert_identical(root, to, [e for e in manifest.files if e.split == entry.split])


def test_a_reset_connection_keeps_the_bytes_and_resumes(serve, corpus, tmp_path):
    root, manifest = corpus
    entry = manifest.files[0]
    server = serve(root)
    server.reset_after[entry.path] = 9_000
    to = tmp_path / "copy"
    with pytest.raises(DownloadError, match="kept to resume from|connection ended"):
        _quick(server.url, to, splits=[entry.split], retries=0, **_fast())
    assert 0 < part_path(to / entry.path).stat().st_size <= 9_000
    del server.reset_after[entry.path]
    _quick(server.url, to, splits=[entry.split], **_fast())
    _assert_identical(root, to, [e for e in manifest.files if e.split == entry.split])


@pytest.mark.parametrize("delta", [-1000, 1000, 3 << 20])
def test_a_wrong_content_length_ends_in_the_file_or_a_clear_error(serve, corpus, tmp_path, delta):
    root, manifest = corpus
    entry = manifest.files[0]
    server = serve(root)
    server.length_delta[entry.path] = delta
    to = tmp_path / "copy"
    try:
        _quick(server.url, to, splits=[entry.split], retries=2, **_fast())
    except DownloadError as exc:
        assert entry.path in exc.failures and not (to / MANIFEST_NAME).exists()
        assert "larger than manifest" in str(exc) or "connection ended" in str(exc)
    else:
        _assert_identical(root, to, [e for e in manifest.files if e.split == entry.split])


@pytest.mark.parametrize("where", ["file:///etc/passwd", "ftp://127.0.0.1/x", "loop"])
def test_redirects_elsewhere_than_http_are_refused(serve, corpus, tmp_path, where):
    root, manifest = corpus
    server = serve(root)
    server.redirect_to = server.url if where == "loop" else where
    to = tmp_path / "copy"
    with pytest.raises(DownloadError) as info:
        _quick(server.url, to, splits=["ood2"], retries=1, **_fast())
    assert set(info.value.failures) == {e.path for e in manifest.files if e.split == "ood2"}
    assert not (to / MANIFEST_NAME).exists()
    assert not [p for p in to.rglob("*") if p.is_file() and p.name != LOCK_NAME]


def test_free_space_counts_the_bytes_already_received(serve, corpus, tmp_path, monkeypatch):
    """Resuming on a nearly full disk was refused: the check ignored the .part on disk."""
    root, manifest = corpus
    entry = next(e for e in manifest.files if e.split == "ood2")
    rest = sum(e.bytes for e in manifest.files if e.split == "ood2") - entry.bytes
    to = tmp_path / "copy"
    part = part_path(to / entry.path)
    part.parent.mkdir(parents=True)
    part.write_bytes((root / entry.path).read_bytes()[: entry.bytes - 100])
    server = serve(root)
    real = downloader.shutil.disk_usage

    def nearly_full(path):  # type: ignore[no-untyped-def]
        return real(path)._replace(free=rest + 100)

    monkeypatch.setattr(downloader.shutil, "disk_usage", nearly_full)
    report = _quick(server.url, to, splits=["ood2"])
    assert report.resumed == 1
    # The others are present now: only this file is needed, one byte more than is free.
    monkeypatch.setattr(
        downloader.shutil, "disk_usage", lambda p: real(p)._replace(free=entry.bytes - 1)
    )
    (to / entry.path).unlink()
    with pytest.raises(DownloadError, match="not enough free space"):
        _quick(server.url, to, splits=["ood2"])


def test_a_manifest_cut_short_is_fetched_again(serve, corpus, tmp_path):
    root, manifest = corpus
    server = serve(root)
    server.cut_after[MANIFEST_NAME] = 100
    server.cuts_left[MANIFEST_NAME] = 1
    report = _quick(server.url, tmp_path / "copy", splits=["ood2"])
    assert server.fetched(MANIFEST_NAME) == [None, None] and report.manifest_written


def test_a_server_that_trickles_every_file_is_given_up_within_the_budget(serve, corpus, tmp_path):
    """Each file got its own tries of a full rate window: 6 files, 2 workers, 4 tries held a
    download for 16 minutes, and the message named each file twice."""
    root, manifest = corpus
    server = serve(root)
    for e in manifest.files:
        server.trickle[e.path] = 0.05
    to = tmp_path / "copy"
    started = time.monotonic()
    with pytest.raises(DownloadError) as info:
        _quick(server.url, to, workers=2, retries=3, stall_budget_s=1.5, **_fast())
    took = time.monotonic() - started
    # Without the budget: 4 tries of ~0.4 s for each file, two at a time (> 4.8 s).
    assert took < 4.0, took
    message = str(info.value)
    assert message.startswith(f"{server.url} stayed too slow for 1.5 s"), message
    assert "run the same command again to resume" in message
    for path in info.value.failures:
        assert f"{path}: {path}:" not in message
        assert message.count(f"{path}:") <= 1
    kept = [p for p in to.rglob("*.part") if p.stat().st_size > 0]
    assert kept, "the bytes received are kept for the next run"
    for e in manifest.files:
        del server.trickle[e.path]
    report = _quick(server.url, to, **_fast())
    assert report.manifest_written and report.resumed >= len(kept)
    _assert_identical(root, to, manifest.files)


def test_a_second_download_into_one_folder_is_refused(serve, corpus, tmp_path, capsys):
    root, manifest = corpus
    server = serve(root)
    to = tmp_path / "copy"
    in_use = r"in use by PID \d+ \(datagen download\)"
    with held(to, "datagen download"), pytest.raises(FolderInUseError, match=in_use):
        _quick(server.url, to)
    assert not (to / MANIFEST_NAME).exists()
    assert _quick(server.url, to).manifest_written


# --------------------------------------------------------------------------- reference models


def _with_models(root: Path) -> Manifest:
    """The corpus of :func:`make_corpus` plus a viewer file and one reference model."""
    manifest = make_corpus(root)
    files = list(manifest.files)
    for rel, data in (("rerun_blueprint.rbl", b"blueprint"), ("models/smsp/best.pt", b"w" * 5000)):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
        files.append(FileEntry(rel, len(data), hashlib.sha256(data).hexdigest()))
    model = ModelEntry("smsp", "models/smsp/best.pt", model="smsp", step=40, description="x")
    manifest = Manifest(manifest.generator_version, manifest.config, files, models={"smsp": model})
    save_manifest(root, manifest)
    return manifest


def test_models_come_with_everything_or_when_asked(serve, tmp_path, capsys):
    root = tmp_path / "published"
    manifest = _with_models(root)
    server = serve(root)
    model = "models/smsp/best.pt"
    # A split alone: its files and the viewer file, not the models.
    split = tmp_path / "split"
    _quick(server.url, split, splits=["ood2"])
    assert (split / "rerun_blueprint.rbl").is_file() and not (split / "models").exists()
    assert load_manifest(split).models == {}
    # Asked for: fetched, checked and described in the local manifest; kept by a later split.
    server.requests.clear()
    _quick(server.url, split, splits=["ood2"], models=True)
    assert [p for p, _, _ in server.requests] == [MANIFEST_NAME, model]
    assert load_manifest(split).models == manifest.models
    _quick(server.url, split, splits=["test"])
    local = load_manifest(split)
    assert local.models == manifest.models and set(local.splits) == {"ood2", "test"}
    # The models alone (no split), and everything (every split and the models).
    alone = tmp_path / "alone"
    assert consumer.main([server.url, "--models", "--to", str(alone), "--quiet"]) == 0
    capsys.readouterr()
    local = load_manifest(alone)
    assert sorted(e.path for e in local.files) == [model, "rerun_blueprint.rbl"]
    assert not any(alone.glob("*/*.mcap")) and (alone / model).read_bytes() == b"w" * 5000
    assert load_manifest(alone).models == manifest.models and load_manifest(alone).splits == {}
    everything = tmp_path / "all"
    _quick(server.url, everything)
    assert (everything / MANIFEST_NAME).read_bytes() == (root / MANIFEST_NAME).read_bytes()
    _assert_identical(root, everything, manifest.files)


def test_a_damaged_model_is_refused_like_any_file(serve, tmp_path):
    root = tmp_path / "published"
    _with_models(root)
    server = serve(root)
    server.corrupt.add("models/smsp/best.pt")
    to = tmp_path / "copy"
    with pytest.raises(DownloadError, match="sha256 mismatch") as info:
        _quick(server.url, to, splits=["test"], models=True, retries=1)
    assert list(info.value.failures) == ["models/smsp/best.pt"]
    assert not (to / "models" / "smsp" / "best.pt").exists() and not (to / MANIFEST_NAME).exists()


def test_models_asked_of_a_corpus_without_any_is_one_line_and_writes_nothing(
    serve, corpus, tmp_path, capsys
):
    root, _ = corpus
    server = serve(root)
    to = tmp_path / "copy"
    with pytest.raises(DownloadError, match="ships no reference models"):
        _quick(server.url, to, splits=["test"], models=True)
    assert not to.exists()
    assert consumer.main([server.url, "--models", "--to", str(to)]) == 2
    assert "ships no reference models (--models)" in capsys.readouterr().err
