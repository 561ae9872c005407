"""docs/packages.md lists every module of the four packages, one line each, and no other."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "packages.md"
HEADING = re.compile(r"^### `(?P<folder>[a-z_/]+)/`")
ROW = re.compile(r"^\| `(?P<module>[a-z_/]+)` \|")


def documented() -> dict[str, list[str]]:
    """Package folder → the modules its table lists, in order."""
    tables: dict[str, list[str]] = {}
    folder = None
    for line in DOC.read_text(encoding="utf-8").splitlines():
        if m := HEADING.match(line):
            folder = m["folder"]
            tables[folder] = []
        elif folder is not None and (m := ROW.match(line)):
            tables[folder].append(m["module"])
    return tables


def on_disk(folder: str, listed_subfolders: set[str]) -> set[str]:
    """The modules of ``folder`` as the doc names them: ``name`` for ``name.py``,
    ``sub/name`` for a subpackage without a table of its own, ``sub/`` for a folder of
    generated files."""
    base = ROOT / folder
    names = {p.stem for p in base.glob("*.py") if p.stem != "__init__"}
    for sub in base.iterdir():
        if not sub.is_dir() or sub.name.startswith(("_", ".")):
            continue
        if f"{folder}/{sub.name}" in listed_subfolders:
            continue
        if (sub / "__init__.py").is_file() and sub.name != "proto":
            names |= {f"{sub.name}/{p.stem}" for p in sub.glob("*.py") if p.stem != "__init__"}
        else:
            names.add(f"{sub.name}/")
    return names


def test_every_module_has_one_line_and_every_line_a_module() -> None:
    tables = documented()
    assert {"schemas", "datagen", "loaders", "models"} <= set(tables)
    for folder, listed in tables.items():
        assert len(listed) == len(set(listed)), f"{folder}: a module listed twice"
        actual = on_disk(folder, set(tables))
        assert set(listed) == actual, (
            f"docs/packages.md, {folder}/: missing {sorted(actual - set(listed))}, "
            f"no such module {sorted(set(listed) - actual)}"
        )
