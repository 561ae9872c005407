"""``s3://`` publish and download end to end against moto's S3 server on 127.0.0.1.

The endpoint reaches s3fs through ``AWS_ENDPOINT_URL`` (as a user would point it at MinIO or
another S3-compatible store), with moto's test credentials. Interruptions are real: the server
answers one chosen request with 503 and stops while the transfer runs, then is started again on
the same port (its objects survive).
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import boto3
import numpy as np
import pytest
from moto.moto_server.threaded_moto_server import ThreadedMotoServer
from moto.moto_server.werkzeug_app import (
    DomainDispatcherApplication,
    MotoRequestHandler,
    create_backend_app,
)
from s3fs import S3FileSystem
from werkzeug.serving import make_server

from datagen.cli import main
from datagen.release.checkpoints import add_models
from datagen.release.publish import publish
from schemas.manifest import (
    MANIFEST_NAME,
    FileEntry,
    Manifest,
    load_manifest,
    save_manifest,
    sha256_file,
)
from schemas.transfer import DownloadError, download, part_path
from tests.helpers.fake_checkpoint import fake_checkpoint

BUCKET = "corpora"
ENV = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
    "AWS_MAX_ATTEMPTS": "1",  # a stopped server fails fast
    "AWS_RETRY_MODE": "standard",
}


class _DyingServer(ThreadedMotoServer):
    """moto's server, which stops itself at the request ``owner.dies_at`` names."""

    def __init__(self, owner: S3, port: int) -> None:
        super().__init__(ip_address="127.0.0.1", port=port, verbose=False)
        self.owner = owner

    def _server_entry(self) -> None:
        app = DomainDispatcherApplication(create_backend_app)
        self._server = make_server(
            self._ip_address,
            self._port,
            _dying(app, self.owner),
            True,
            request_handler=MotoRequestHandler,
        )
        self._server_ready_event.set()
        self._server.serve_forever()


def _dying(app: Callable, owner: S3) -> Callable:
    def wrapped(environ: dict, start_response: Callable) -> list[bytes]:
        key = environ["PATH_INFO"].strip("/").partition("/")[2]
        if owner.dies_at and key and environ["REQUEST_METHOD"] == owner.dies_at[0]:
            method, left = owner.dies_at
            if left == 0:
                owner.dies_at = None
                threading.Thread(target=owner.stop).start()
                start_response("503 Service Unavailable", [("Connection", "close")])
                return [b""]
            owner.dies_at = (method, left - 1)
        return app(environ, start_response)

    return wrapped


class S3:
    """The moto server on a port kept across a stop and a start; ``dies_at = (METHOD, n)``
    makes it answer the (n+1)-th METHOD request on an object with 503 and stop."""

    def __init__(self) -> None:
        self.dies_at: tuple[str, int] | None = None
        self.server = _DyingServer(self, 0)
        self.server.start()
        self.port = self.server.get_host_and_port()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.stopped = threading.Event()

    def stop(self) -> None:
        self.server.stop()
        self.server._server.server_close()  # free the port for start()
        self.stopped.set()

    def start(self) -> None:
        self.stopped.wait(60)
        self.stopped.clear()
        self.server = _DyingServer(self, self.port)
        self.server.start()

    def client(self):  # noqa: ANN201 - boto3's generated type
        return boto3.client("s3", endpoint_url=self.url)

    def keys(self, prefix: str) -> dict[str, dict]:
        pages = (
            self.client().get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix)
        )
        return {o["Key"][len(prefix) :]: o for p in pages for o in p.get("Contents", [])}


@pytest.fixture(scope="module")
def s3() -> Iterator[S3]:
    with pytest.MonkeyPatch.context() as mp:
        for key, value in ENV.items():
            mp.setenv(key, value)
        server = S3()
        mp.setenv("AWS_ENDPOINT_URL", server.url)
        S3FileSystem.clear_instance_cache()
        server.client().create_bucket(Bucket=BUCKET)
        yield server
        S3FileSystem.clear_instance_cache()
        server.stop()


def make_corpus(root: Path, files: int = 8) -> Manifest:
    rng = np.random.default_rng(7)
    entries = []
    for i in range(files):
        split = "train" if i < files - 2 else "ood2"
        data = rng.integers(0, 256, size=int(rng.integers(20_000, 60_000)), dtype=np.uint8)
        rel = f"{split}/{split}_{i:06d}.mcap"
        (root / split).mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data.tobytes())
        entries.append(FileEntry(rel, data.size, hashlib.sha256(data).hexdigest(), split, "and-or"))
    manifest = Manifest(generator_version="0.3.0", config={"seed": 7}, files=entries)
    save_manifest(root, manifest)
    return manifest


def cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """``datagen ARGS`` through the CLI's entry point: (exit code, stdout, stderr)."""
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_interrupted_s3_publish_resumes_and_downloads_back(s3, tmp_path, capsys):
    root = tmp_path / "corpus"
    manifest = make_corpus(root, files=10)
    url = f"s3://{BUCKET}/publish"
    args = ("publish", str(root), "--to", url, "--files-only", "--quiet")
    # The server goes away at the fifth upload: the run fails, four files are there.
    s3.dies_at = ("PUT", 4)
    code, _, err = cli(capsys, *args)
    s3.start()
    assert code == 2 and err.count("\n") == 1 and "run the same command again" in err, err
    arrived = s3.keys("publish/")
    assert len(arrived) == 4
    assert MANIFEST_NAME not in arrived, "the manifest comes last"

    S3FileSystem.clear_instance_cache()
    code, out, err = cli(capsys, *args)
    assert code == 0, err
    total = len(manifest.files) + 1
    sent = total - len(arrived)
    assert f"{total} files to {url}: {sent} sent" in out
    assert f", {len(arrived)} already there" in out
    client = s3.client()
    for e in manifest.files:
        head = client.head_object(Bucket=BUCKET, Key=f"publish/{e.path}")
        assert head["ContentLength"] == e.bytes and head["Metadata"] == {"sha256": e.sha256}

    # A changed object of the same size is found by its SHA-256 and sent again.
    victim = manifest.files[0]
    client.put_object(
        Bucket=BUCKET,
        Key=f"publish/{victim.path}",
        Body=b"\0" * victim.bytes,
        Metadata={"sha256": "f" * 64},
    )
    S3FileSystem.clear_instance_cache()
    again = publish(root, url, progress=False, deep=False)
    assert (again.uploaded, again.skipped) == (1, total - 1)

    back = tmp_path / "back"
    report = download(url, back, workers=2, progress=False)
    assert report.downloaded == len(manifest.files) and report.manifest_written
    for e in manifest.files:
        assert hashlib.sha256((back / e.path).read_bytes()).hexdigest() == e.sha256


def test_interrupted_s3_download_resumes(s3, tmp_path):
    root = tmp_path / "corpus"
    manifest = make_corpus(root, files=8)
    url = f"s3://{BUCKET}/download"
    assert publish(root, url, progress=False, deep=False).uploaded == len(manifest.files) + 1
    to = tmp_path / "copy"

    s3.dies_at = ("GET", 4)  # the manifest and three files, then the server goes away
    with pytest.raises(DownloadError) as info:
        download(url, to, workers=1, retries=0, progress=False)
    s3.start()
    already = {e.path for e in manifest.files if (to / e.path).is_file()}
    have = len(already)
    assert have == 3
    assert len(info.value.failures) == len(manifest.files) - have
    assert not (to / MANIFEST_NAME).exists()

    # Half of one missing file arrived before the cut: only the rest is asked for.
    missing = next(e for e in manifest.files if not (to / e.path).is_file())
    part = part_path(to / missing.path)
    part.parent.mkdir(parents=True, exist_ok=True)
    part.write_bytes((root / missing.path).read_bytes()[: missing.bytes // 2])
    S3FileSystem.clear_instance_cache()
    report = download(url, to, workers=2, progress=False)
    assert report.skipped == have and report.downloaded == len(manifest.files) - have
    assert report.resumed == 1
    fetched = [e for e in manifest.files if e.path not in already | {missing.path}]
    half = missing.bytes // 2
    assert report.bytes_transferred == sum(e.bytes for e in fetched) + missing.bytes - half
    assert {e.path: e.sha256 for e in load_manifest(to).files} == {
        e.path: e.sha256 for e in manifest.files
    }
    for e in manifest.files:
        assert hashlib.sha256((to / e.path).read_bytes()).hexdigest() == e.sha256


def test_reference_models_go_to_s3_and_come_back_when_asked(s3, tmp_path, capsys):
    root = tmp_path / "corpus"
    make_corpus(root, files=4)
    add_models(root, {"smsp": fake_checkpoint(tmp_path / "best.pt")})
    model = load_manifest(root).models["smsp"]
    url = f"s3://{BUCKET}/models"
    S3FileSystem.clear_instance_cache()
    code, _, err = cli(capsys, "publish", str(root), "--to", url, "--files-only", "--quiet")
    assert code == 0, err
    head = s3.client().head_object(Bucket=BUCKET, Key=f"models/{model.path}")
    assert head["Metadata"] == {"sha256": sha256_file(root / model.path)}
    back = tmp_path / "back"
    code, _, err = cli(capsys, "download", url, "--split", "ood2", "--models", "--to", str(back))
    assert code == 0, err
    assert (back / model.path).read_bytes() == (root / model.path).read_bytes()
    assert load_manifest(back).models == {"smsp": model} and not (back / "train").exists()
