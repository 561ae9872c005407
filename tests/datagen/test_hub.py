"""``datagen publish --to hf://`` and ``datagen download hf://`` end to end, over real HTTP.

The Hub is :class:`tests.helpers.hub_server.HubServer` on 127.0.0.1 (``HF_ENDPOINT``); the
CLI runs in a fresh interpreter with its own ``HF_HOME``, as a user would run it, through the
real ``huggingface_hub`` client. Xet storage cannot be served here, so ``HF_HUB_DISABLE_XET=1``
makes the client use the Hub's LFS protocol.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from datagen.release.card import episode_count
from datagen.release.checkpoints import add_models
from datagen.release.hub_publish import COMMIT_FILES, NO_PARQUET_NOTE
from schemas.manifest import (
    MANIFEST_NAME,
    FileEntry,
    Manifest,
    load_manifest,
    save_manifest,
    sha256_file,
)
from tests.helpers.fake_checkpoint import fake_checkpoint
from tests.helpers.hub_server import HubServer

REPO = "org/wstl"
TOKEN = "hf_test_token"
PNG = b"\x89PNG\r\n\x1a\n" + bytes(range(256))  # binary, enough for the Hub to store in LFS
CARD = """---
license: cc-by-4.0
pretty_name: WarehouseSTL
size_categories:
- 10K<n<100K
configs:
- config_name: default
  data_files:
  - split: train
    path: train/*.mcap
  - split: ood3
    path: ood3/*.mcap
tags:
- robotics
---

# WarehouseSTL

![layout](figs/plot.png) ![outside](../outside.png "from elsewhere")
The [format](notes.md#splits), the [site](https://example.org) and [here](#top).
"""


def _parquet(rows: int) -> bytes:
    table = pa.table({"episode": np.arange(rows, dtype=np.int64), "split": ["train"] * rows})
    sink = io.BytesIO()
    pq.write_table(table, sink)
    return sink.getvalue()


def make_hub_corpus(root: Path, seed: int = 0, train: int = COMMIT_FILES + 3) -> Manifest:
    """Tiny random episode files (more train files than one commit takes), a Parquet shard of
    ``train``, a corpus-level ``croissant.json`` and a real manifest."""
    rng = np.random.default_rng(seed)
    entries = []

    def add(rel: str, data: bytes, split: str, subset: str = "") -> None:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
        entries.append(FileEntry(rel, len(data), hashlib.sha256(data).hexdigest(), split, subset))

    for split, n in {"train": train, "ood1": 2}.items():
        for i in range(n):
            data = rng.integers(0, 256, size=int(rng.integers(200, 2_000)), dtype=np.uint8)
            add(f"{split}/{split}_{i:06d}.mcap", data.tobytes(), split, "single-F")
    add("data/train-00000-of-00001.parquet", _parquet(train), "train")
    add("croissant.json", b'{"@type": "sc:Dataset"}\n', "")
    manifest = Manifest(generator_version="0.1.0", config={"seed": seed}, files=entries)
    save_manifest(root, manifest)
    return manifest


@pytest.fixture
def hub():
    server = HubServer(token=TOKEN, page_size=40).start()  # the tree listing is paginated
    yield server
    server.stop()


@pytest.fixture
def corpus(tmp_path: Path) -> tuple[Path, Manifest]:
    root = tmp_path / "corpus"
    return root, make_hub_corpus(root)


@pytest.fixture
def card(tmp_path: Path) -> Path:
    folder = tmp_path / "cards"
    (folder / "figs").mkdir(parents=True)
    (folder / "figs" / "plot.png").write_bytes(PNG)
    (tmp_path / "outside.png").write_bytes(PNG[::-1])
    (folder / "notes.md").write_text("# Splits\n")
    path = folder / "card.md"
    path.write_text(CARD)
    return path


def hf(hub: HubServer, home: Path, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """``datagen ARGS`` in a fresh interpreter pointed at ``hub`` with ``HF_HOME=home``."""
    base = {k: v for k, v in os.environ.items() if not k.startswith(("HF_", "HUGGINGFACE_"))}
    base.update(
        HF_ENDPOINT=hub.url,
        HF_HOME=str(home),
        HF_HUB_DISABLE_XET="1",
        HF_HUB_DISABLE_TELEMETRY="1",
        NO_PROXY="127.0.0.1,localhost",
        no_proxy="127.0.0.1,localhost",
    )
    base.update(env)
    return subprocess.run(
        [sys.executable, "-m", "datagen.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env=base,
    )


def publish(hub, home, root, *extra, token=TOKEN):
    return hf(hub, home, "publish", str(root), "--to", f"hf://datasets/{REPO}", "--quiet",
              "--files-only", *extra, HF_TOKEN=token)  # fmt: skip


def front_matter(text: str) -> dict:
    return yaml.safe_load(text.split("---\n")[1])


def test_publish_to_the_hub_then_download_back(hub, corpus, card, tmp_path):
    root, manifest = corpus
    home = tmp_path / "home"
    done = publish(hub, home, root, "--card", str(card))
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    files = len(manifest.files) + 1 + 3 + 1  # corpus, README, three linked files, manifest
    assert lines[0].startswith(f"published {files} files to hf://datasets/{REPO}: {files} sent")
    assert " 0 already there" in lines[0]
    repo = hub.repos[REPO]
    assert lines[1] == f"note: tagged {repo.branches['main'][:12]} as v0.1.0"
    assert repo.tags == {"v0.1.0": repo.branches["main"]}

    remote = repo.files("main")
    for e in manifest.files:
        assert remote[e.path].sha256 == e.sha256, e.path
    assert remote[MANIFEST_NAME].data == (root / MANIFEST_NAME).read_bytes()
    # Corpus files in commits of at most COMMIT_FILES, then the card, then the manifest alone.
    messages = [repo.messages[c] for c in repo.log[1:]]
    assert len(messages) == 4 and messages[-1] == "Add manifest.json"
    assert messages[2] == "Update the dataset card (1-4 of 4)"
    assert MANIFEST_NAME not in repo.commits[repo.log[-2]]
    assert len(repo.commits[repo.log[1]]) == 1 + COMMIT_FILES

    readme = remote["README.md"].data.decode()
    meta = front_matter(readme)
    train = {"split": "train", "path": "data/train-*.parquet"}
    assert meta["configs"] == [{"config_name": "default", "data_files": [train]}]
    assert meta["size_categories"] == ["n<1K"] and meta["license"] == "cc-by-4.0"
    # The linked files are in the repository, at the paths the README links.
    assert remote["figs/plot.png"].data == PNG and remote["figs/plot.png"].lfs
    assert remote["figures/outside.png"].data == PNG[::-1]
    assert remote["notes.md"].data == b"# Splits\n"
    assert '![outside](figures/outside.png "from elsewhere")' in readme
    assert "](figs/plot.png)" in readme and "](notes.md#splits)" in readme
    assert "](https://example.org)" in readme and "](#top)" in readme

    # The `datasets` library reads the repository as the Hub viewer would: rows of train.
    import datasets

    mirror = tmp_path / "mirror"
    for path, blob in remote.items():
        (mirror / path).parent.mkdir(parents=True, exist_ok=True)
        (mirror / path).write_bytes(blob.data)
    rows = datasets.load_dataset(str(mirror), split="train", cache_dir=str(tmp_path / "ds"))
    assert rows.num_rows == sum(e.split == "train" for e in manifest.files) - 1
    assert rows.column_names == ["episode", "split"]

    # Published again: nothing is sent, the tag is kept.
    again = publish(hub, home, root, "--card", str(card))
    assert again.returncode == 0, again.stderr
    assert f": 0 sent (0.0 MiB), {files} already there" in again.stdout
    assert "tag v0.1.0 already names" in again.stdout
    assert len(repo.log) == 5

    # Downloaded back: one split, at the commit the revision named when the download began.
    hub.requests.clear()
    back = tmp_path / "back"
    got = hf(hub, home / "reader", "download", f"hf://datasets/{REPO}", "--split", "ood1",
             "--to", str(back), "--quiet")  # fmt: skip
    assert got.returncode == 0, got.stderr
    wanted = [e for e in manifest.files if e.split in ("ood1", "")]
    assert f"{len(wanted)} files in {back}: {len(wanted)} downloaded" in got.stdout
    for e in wanted:
        assert hashlib.sha256((back / e.path).read_bytes()).hexdigest() == e.sha256
    assert not (back / "train").exists()
    assert {e.path for e in load_manifest(back).files} == {e.path for e in wanted}
    commit = repo.branches["main"]
    resolves = [p for m, p, _ in hub.requests if "/resolve/" in p]
    assert resolves and all(f"/resolve/{commit}/" in p for p in resolves)
    # The CDN (another origin) never sees the token; no token was needed for a public repo.
    assert all(auth is None for _, p, auth in hub.requests if p.startswith("/cdn/"))


def test_interrupted_hub_publish_resumes_where_it_stopped(hub, corpus, card, tmp_path):
    root, manifest = corpus
    home = tmp_path / "home"
    hub.fail_commits_after = 1  # the second commit is refused
    failed = publish(hub, home, root, "--card", str(card))
    assert failed.returncode == 2
    assert failed.stderr.count("\n") == 1 and "503" in failed.stderr, failed.stderr
    repo = hub.repos[REPO]
    assert MANIFEST_NAME not in repo.files("main") and not repo.tags
    first = len(repo.files("main")) - 1  # less .gitattributes
    assert first == COMMIT_FILES
    puts = sum(1 for m, p, _ in hub.requests if m == "PUT")

    hub.fail_commits_after = None
    done = publish(hub, home, root, "--card", str(card))
    assert done.returncode == 0, done.stderr
    total = len(manifest.files) + 5
    assert f": {total - first} sent" in done.stdout and f", {first} already there" in done.stdout
    # LFS objects that arrived before the refusal are not sent again.
    lfs_files = [p for p, b in repo.files("main").items() if b.lfs]
    assert sum(1 for m, p, _ in hub.requests if m == "PUT") == len(lfs_files)
    assert puts > first  # the refused batch had uploaded its objects already
    for e in manifest.files:
        assert repo.files("main")[e.path].sha256 == e.sha256


def test_a_card_linking_missing_files_is_refused_before_any_network(hub, corpus, card, tmp_path):
    root, _ = corpus
    (card.parent / "figs" / "plot.png").unlink()
    failed = publish(hub, tmp_path / "home", root, "--card", str(card))
    assert failed.returncode == 2
    assert failed.stderr.count("\n") == 1
    assert "links 1 missing file(s): figs/plot.png (not found" in failed.stderr
    assert not hub.requests


def test_without_parquet_shards_the_card_has_no_configs_and_the_report_says_so(hub, tmp_path, card):
    root = tmp_path / "corpus"
    manifest = make_hub_corpus(root, train=3)
    kept = [e for e in manifest.files if not e.path.startswith("data/")]
    save_manifest(root, replace(manifest, files=kept))
    done = publish(hub, tmp_path / "home", root, "--card", str(card))
    assert done.returncode == 0, done.stderr
    assert f"note: {NO_PARQUET_NOTE}" in done.stdout.splitlines()
    meta = front_matter(hub.repos[REPO].files("main")["README.md"].data.decode())
    assert "configs" not in meta and meta["size_categories"] == ["n<1K"]


def test_the_default_card_is_the_template_filled_with_this_corpus(hub, built, tmp_path):
    """A real corpus: the README is DATASET_CARD.md with this corpus's statistics, its figures
    and the format spec it links go up, and the missing Parquet export is reported."""
    root, _ = built
    done = publish(hub, tmp_path / "home", root)
    assert done.returncode == 0, done.stderr
    assert f"note: {NO_PARQUET_NOTE}" in done.stdout
    remote = hub.repos[REPO].files("main")
    readme = remote["README.md"].data.decode()
    manifest = load_manifest(root)
    assert f"Corpus `{root.name}`: {episode_count(manifest)} episodes" in readme
    meta = front_matter(readme)
    assert meta["size_categories"] == ["n<1K"] and "configs" not in meta
    template = Path(__file__).resolve().parents[2]
    for name in ("id", "ood1", "ood2", "ood3"):
        rel = f"docs/layouts/{name}.png"
        assert f"]({rel})" in readme
        assert remote[rel].data == (template / rel).read_bytes()
    assert remote["docs/format.md"].data == (template / "docs/format.md").read_bytes()


def test_hub_download_is_pinned_to_the_commit_it_resolved(hub, corpus, tmp_path):
    """Another publish lands between the manifest and the files: the files still come from
    the commit the manifest was read at, and match it."""
    root, manifest = corpus
    home = tmp_path / "home"
    assert publish(hub, home, root, "--card", str(_plain_card(tmp_path))).returncode == 0
    first = hub.repos[REPO].branches["main"]
    victim = next(e for e in manifest.files if e.split == "ood1")

    def concurrent_publish(server: HubServer, repo_id: str) -> None:
        server.put_file(repo_id, victim.path, b"another corpus version" * 50)

    hub.on_manifest = concurrent_publish
    back = tmp_path / "back"
    got = hf(hub, home / "reader", "download", f"hf://datasets/{REPO}", "--split", "ood1",
             "--to", str(back), "--quiet")  # fmt: skip
    assert got.returncode == 0, got.stderr
    assert hub.repos[REPO].branches["main"] != first  # the other publish did land
    assert hashlib.sha256((back / victim.path).read_bytes()).hexdigest() == victim.sha256

    # At the new head the file no longer matches the manifest: refused, unfetched, named.
    hub.requests.clear()
    again = hf(hub, home / "reader", "download", f"hf://datasets/{REPO}", "--split", "ood1",
               "--to", str(tmp_path / "other"), "--quiet", "--retries", "0")  # fmt: skip
    assert again.returncode == 2 and again.stderr.count("\n") == 1
    assert f"{victim.path}: 1100 bytes in hf://datasets/{REPO}" in again.stderr
    assert not (tmp_path / "other" / MANIFEST_NAME).exists()
    assert not [p for _, p, _ in hub.requests if p.endswith(victim.path)]


def _plain_card(tmp_path: Path) -> Path:
    path = tmp_path / "plain.md"
    path.write_text("---\nlicense: cc-by-4.0\n---\n# WarehouseSTL\n")
    return path


def test_private_repo_token_from_hf_auth_login_and_hf_token(hub, corpus, tmp_path):
    root, manifest = corpus
    writer = tmp_path / "writer"
    assert publish(hub, writer, root, "--card", str(_plain_card(tmp_path))).returncode == 0
    hub.repos[REPO].private = True
    source = f"hf://datasets/{REPO}@v0.1.0"

    def download(home: Path, to: str, **env: str) -> subprocess.CompletedProcess[str]:
        return hf(hub, home, "download", source, "--split", "ood1", "--to",
                  str(tmp_path / to), "--quiet", "--retries", "0", **env)  # fmt: skip

    anonymous = download(tmp_path / "anon", "a")
    assert anonymous.returncode == 2 and anonymous.stderr.count("\n") == 1
    assert "hf auth login" in anonymous.stderr

    logged_in = tmp_path / "logged-in"  # what `hf auth login` leaves behind
    logged_in.mkdir()
    (logged_in / "token").write_text(TOKEN)
    assert download(logged_in, "b").returncode == 0
    wrong = tmp_path / "wrong-login"
    wrong.mkdir()
    (wrong / "token").write_text("hf_wrong")
    assert download(wrong, "c").returncode == 2
    assert download(wrong, "d", HF_TOKEN=TOKEN).returncode == 0  # HF_TOKEN wins
    assert {e.path for e in load_manifest(tmp_path / "d").files} == {
        e.path for e in manifest.files if e.split in ("ood1", "")
    }


def test_offline_downloads_come_from_the_cache(hub, corpus, tmp_path):
    root, manifest = corpus
    home = tmp_path / "home"
    assert publish(hub, home, root, "--card", str(_plain_card(tmp_path))).returncode == 0
    reader = tmp_path / "reader"
    source = f"hf://datasets/{REPO}"
    args = ("download", source, "--quiet", "--retries", "0", "--split", "ood1", "--to")
    assert hf(hub, reader, *args, str(tmp_path / "online")).returncode == 0
    hub.stop()  # nothing may be asked of the Hub any more

    offline = hf(hub, reader, *args, str(tmp_path / "offline"), HF_HUB_OFFLINE="1")
    assert offline.returncode == 0, offline.stderr
    for e in manifest.files:
        if e.split in ("ood1", ""):
            assert (tmp_path / "offline" / e.path).read_bytes() == (root / e.path).read_bytes()
    # Hard links into the cache, not a second copy.
    e = next(e for e in manifest.files if e.split == "ood1")
    assert (tmp_path / "offline" / e.path).stat().st_nlink >= 2

    train = hf(hub, reader, *args[:-3], "--split", "train", "--to", str(tmp_path / "t"),
               HF_HUB_OFFLINE="1")  # fmt: skip
    assert train.returncode == 2
    assert "HF_HUB_OFFLINE is set and it is not in the Hugging Face cache" in train.stderr
    assert not (tmp_path / "t" / MANIFEST_NAME).exists()

    never = hf(hub, tmp_path / "empty", *args, str(tmp_path / "n"), HF_HUB_OFFLINE="1")
    assert never.returncode == 2 and never.stderr.count("\n") == 1
    assert re.search(r"HF_HUB_OFFLINE is set and revision 'main' of org/wstl is not", never.stderr)


def test_reference_models_go_to_the_hub_and_come_back_when_asked(hub, tmp_path):
    root = tmp_path / "corpus"
    make_hub_corpus(root, train=3)
    add_models(root, {"smsp": fake_checkpoint(tmp_path / "best.pt")})
    model = load_manifest(root).models["smsp"]
    home = tmp_path / "home"
    done = publish(hub, home, root, "--card", str(_plain_card(tmp_path)))
    assert done.returncode == 0, done.stderr
    remote = hub.repos[REPO].files("main")
    assert remote[model.path].data == (root / model.path).read_bytes()
    assert remote[model.path].sha256 == sha256_file(root / model.path)
    split, both = tmp_path / "split", tmp_path / "both"
    got = hf(hub, home / "reader", "download", f"hf://datasets/{REPO}", "--split", "ood1",
             "--to", str(split), "--quiet")  # fmt: skip
    assert got.returncode == 0, got.stderr
    assert not (split / "models").exists() and load_manifest(split).models == {}
    got = hf(hub, home / "reader", "download", f"hf://datasets/{REPO}", "--split", "ood1",
             "--models", "--to", str(both), "--quiet")  # fmt: skip
    assert got.returncode == 0, got.stderr
    assert (both / model.path).read_bytes() == (root / model.path).read_bytes()
    assert load_manifest(both).models == {"smsp": model}


def test_a_republish_deletes_what_the_new_manifest_no_longer_lists(hub, tmp_path, card):
    """Republishing once never deleted: 7 stale shards, load_dataset got 20 rows for 10."""
    root = tmp_path / "corpus"
    manifest = make_hub_corpus(root, train=5)
    home = tmp_path / "home"
    assert publish(hub, home, root, "--card", str(card)).returncode == 0
    before = set(hub.repos[REPO].files("main"))
    gone = ["train/train_000004.mcap", "ood1/ood1_000001.mcap", "croissant.json"]
    save_manifest(root, replace(manifest, files=[e for e in manifest.files if e.path not in gone]))

    kept = publish(hub, home, root, "--card", str(card), "--keep-stale")
    assert kept.returncode == 0, kept.stderr
    assert "removed" not in kept.stdout and set(hub.repos[REPO].files("main")) == before

    done = publish(hub, home, root, "--card", str(card))
    assert done.returncode == 0, done.stderr
    assert "3 no longer listed removed" in done.stdout, done.stdout
    assert set(hub.repos[REPO].files("main")) == before - set(gone)
    again = publish(hub, home, root, "--card", str(card))
    assert again.returncode == 0 and "removed" not in again.stdout
