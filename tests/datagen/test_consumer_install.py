"""``datagen download`` works with the consumer install: no generator, torch or image extras."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np

from schemas.manifest import FileEntry, Manifest, save_manifest

# Imports of these fail in the child, as if only `warehouse-stl[hub]` were installed.
ABSENT = ("pybullet", "trimesh", "ompl", "cv2", "torch", "PIL", "pyarrow", "rerun")
CHILD = """
import sys
for name in {absent!r}:
    sys.modules[name] = None  # import fails with ModuleNotFoundError
from datagen.cli import main
sys.exit(main(["download", {source!r}, "--split", "val", "--to", {target!r}, "--quiet"]))
"""


def test_download_needs_no_generator_extras(tmp_path: Path) -> None:
    source = tmp_path / "published"
    rng = np.random.default_rng(3)
    entries = []
    for i, split in enumerate(["train", "val", "val"]):
        data = rng.integers(0, 256, size=5000, dtype=np.uint8).tobytes()
        rel = f"{split}/{split}_{i:06d}.mcap"
        (source / split).mkdir(parents=True, exist_ok=True)
        (source / rel).write_bytes(data)
        entries.append(FileEntry(rel, len(data), hashlib.sha256(data).hexdigest(), split, "and-or"))
    save_manifest(source, Manifest(generator_version="0.3.0", config={"seed": 3}, files=entries))
    target = tmp_path / "downloaded"
    child = CHILD.format(absent=ABSENT, source=str(source), target=str(target))
    done = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    got = sorted(p.relative_to(target).as_posix() for p in target.rglob("*.mcap"))
    assert got == ["val/val_000001.mcap", "val/val_000002.mcap"]
