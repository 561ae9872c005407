"""The consumer install (``[hub]`` only): ``datagen download`` and ``datagen verify
--files-only`` work without the generator, torch or image extras, and every verb that needs
the generator says so in one line."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from datagen.extras import GEN_MODULES
from schemas.manifest import FileEntry, Manifest, save_manifest
from schemas.transfer import DEFAULT_SOURCE

# Imports of these fail in the child, as if only `warehouse-stl[hub]` were installed.
ABSENT = ("pybullet", "trimesh", "ompl", "cv2", "torch", "PIL", "pyarrow", "rerun")
CHILD = """
import sys
for name in {absent!r}:
    sys.modules[name] = None  # import fails with ModuleNotFoundError
from datagen.cli import main
sys.exit(main(["download", {source!r}, "--split", "val", "--to", {target!r}, "--quiet"]))
"""


def _published(source: Path) -> None:
    """A small published folder: three files of random bytes and their manifest."""
    rng = np.random.default_rng(3)
    entries = []
    for i, split in enumerate(["train", "val", "val"]):
        data = rng.integers(0, 256, size=5000, dtype=np.uint8).tobytes()
        rel = f"{split}/{split}_{i:06d}.mcap"
        (source / split).mkdir(parents=True, exist_ok=True)
        (source / rel).write_bytes(data)
        entries.append(FileEntry(rel, len(data), hashlib.sha256(data).hexdigest(), split, "and-or"))
    save_manifest(source, Manifest(generator_version="0.3.0", config={"seed": 3}, files=entries))


def test_download_needs_no_generator_extras(tmp_path: Path) -> None:
    source = tmp_path / "published"
    _published(source)
    target = tmp_path / "downloaded"
    child = CHILD.format(absent=ABSENT, source=str(source), target=str(target))
    done = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    got = sorted(p.relative_to(target).as_posix() for p in target.rglob("*.mcap"))
    assert got == ["val/val_000001.mcap", "val/val_000002.mcap"]


# The CLI in a child process where each named module's import fails (sys.modules[name] = None).
VERB = """
import sys
for name in {absent!r}:
    sys.modules[name] = None
from datagen.cli import main
sys.exit(main({argv!r}))
"""


def _datagen(argv: list[str], absent: tuple[str, ...]) -> subprocess.CompletedProcess[str]:
    child = VERB.format(absent=absent, argv=argv)
    return subprocess.run([sys.executable, "-c", child], capture_output=True, text=True)


LAYOUT = ["layout", "--family", "ood2", "--seed", "3", "--out", "{tmp}/preview.png"]
BUILD = ["build", "--preset", "mini", "--episodes", "1", "--out", "{tmp}/corpus", "--quiet"]
VERIFY = ["verify", "{tmp}/published", "--quiet"]
PUBLISH = ["publish", "{tmp}/published", "--to", "{tmp}/copy", "--quiet"]


@pytest.mark.parametrize(
    ("verb", "absent"),
    [
        *((verb, "cv2") for verb in (LAYOUT, BUILD, VERIFY, PUBLISH)),
        (LAYOUT, "trimesh"),
        (BUILD, "ompl"),
        (BUILD, "pybullet"),
    ],
    ids=lambda v: v[0] if isinstance(v, list) else v,
)
def test_a_verb_without_the_gen_extra_names_it_in_one_line(
    tmp_path: Path, verb: list[str], absent: str
) -> None:
    _published(tmp_path / "published")
    done = _datagen([a.format(tmp=tmp_path) for a in verb], (absent,))
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(f"datagen {verb[0]}: error: ")
    assert f"needs the [gen] extra ({absent} is not installed)" in lines[0]
    assert "pip install 'warehouse-stl[gen]'" in lines[0]
    assert not (tmp_path / "corpus").exists() and not (tmp_path / "copy").exists()


def test_the_gen_extra_is_what_installs_the_modules() -> None:
    pyproject = (Path(__file__).resolve().parents[2] / "pyproject.toml").read_text()
    gen = pyproject.split("\ngen = [", 1)[1].split("]", 1)[0]
    distributions = {"cv2": "opencv-python-headless", "trimesh": "trimesh", "ompl": "ompl"}
    for module in GEN_MODULES:
        assert f'"{distributions.get(module, module)}>=' in gen


def test_a_geometry_only_build_does_not_ask_for_pybullet(tmp_path: Path) -> None:
    # Past the extras check to the build's own validation: the error is that one, not pybullet.
    argv = ["build", "--no-render", "--out", str(tmp_path / "c"), "--train-layouts", "0"]
    done = _datagen(argv, ("pybullet",))
    assert done.returncode == 2 and "extra" not in done.stderr, done.stderr
    assert "--train-layouts must be at least 1" in done.stderr
    rendered = _datagen(
        ["build", "--out", str(tmp_path / "c"), "--train-layouts", "0"], ("pybullet",)
    )
    assert rendered.returncode == 2 and "[gen] extra" in rendered.stderr  # rendering needs it


def test_verify_and_publish_files_only_need_no_generator_extras(tmp_path: Path) -> None:
    source = tmp_path / "published"
    _published(source)
    done = _datagen(["verify", str(source), "--files-only", "--quiet"], ABSENT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"{source}: 3 files, 0 episodes decoded, 0 problem(s)")
    assert "files only: 3 episode(s) not decoded" in done.stdout
    (source / "val" / "val_000002.mcap").write_bytes(b"changed")
    done = _datagen(["verify", str(source), "--files-only", "--quiet"], ABSENT)
    assert done.returncode == 1 and "val/val_000002.mcap" in done.stdout, done.stdout
    copy = tmp_path / "copy"
    done = _datagen(["publish", str(source), "--to", str(copy), "--files-only"], ABSENT)
    assert done.returncode == 2 and "val/val_000002.mcap" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("source", [None, "hf://datasets/org/other"], ids=["default", "named"])
def test_the_default_source_says_it_is_not_published_yet(tmp_path: Path, source: str | None):
    env = os.environ | {"HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")}
    argv = ["download", *([source] if source else []), "--to", str(tmp_path / "d"), "--quiet"]
    child = VERB.format(absent=(), argv=argv)
    done = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, env=env)
    assert done.returncode == 2 and len(done.stderr.splitlines()) == 1, done.stderr
    hint = f"the corpus is not published at the default source {DEFAULT_SOURCE} yet"
    assert (hint in done.stderr) == (source is None)
    assert ("name a source, e.g. datagen download FOLDER" in done.stderr) == (source is None)
