"""The documentation holds together: every relative link and image of README.md,
DATASET_CARD.md and docs/*.md names a file of the repository, every ``#anchor`` names a
heading of its markdown file, marked blocks are closed, and the Table I the documents show is
the one of ``results/cpu/table1.md``."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", ROOT / "DATASET_CARD.md", *(ROOT / "docs").glob("*.md")])

FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.M | re.S)
CODE_SPAN = re.compile(r"`[^`\n]*`")
# [text](target) and ![alt](target "title"); a target with spaces is no link in CommonMark.
LINK = re.compile(r"!?\[[^\]\n]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
HEADING = re.compile(r"^(#{1,6})[ \t]+(.+?)[ \t]*#*[ \t]*$", re.M)
MARK = re.compile(r"<!-- ([\w:.-]+):(start|end) -->")


def prose(text: str) -> str:
    """The text without fenced code blocks (kept as blank lines) and inline code spans."""
    text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    return CODE_SPAN.sub("``", text)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: its text without markup, lowercased, punctuation dropped
    and spaces turned into hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links keep their text
    text = text.replace("`", "").replace("*", "")
    return re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor of a markdown file's headings, repeated ones numbered as GitHub does."""
    text = FENCE.sub("", path.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    out = set()
    for m in HEADING.finditer(text):
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> list[tuple[int, str]]:
    """``(line, target)`` of every link and image of a markdown file outside code."""
    text = prose(path.read_text(encoding="utf-8"))
    return [(text.count("\n", 0, m.start()) + 1, m.group(1)) for m in LINK.finditer(text)]


def broken(path: Path, root: Path = ROOT) -> list[str]:
    """What in a markdown file's links names no file of ``root`` or no heading, one line each."""
    out = []
    for line, target in links(path):
        if re.match(r"[a-z][a-z0-9+.-]*:", target, re.I):  # https:, mailto:, …
            continue
        ref, _, anchor = target.partition("#")
        dest = (path.parent / unquote(ref)).resolve() if ref else path
        where = f"{path.relative_to(root)}:{line}: {target}"
        if not dest.is_relative_to(root) or not dest.exists():
            out.append(f"{where} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            out.append(f"{where} (no such heading in {dest.relative_to(root)})")
    return out


def test_the_documents_are_there():
    names = {p.relative_to(ROOT).as_posix() for p in DOCS}
    assert {"README.md", "DATASET_CARD.md", "docs/format.md", "docs/benchmarks.md"} <= names


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_and_image_names_a_file_and_heading(doc):
    assert links(doc) or doc.name != "README.md"  # the README links its documentation
    assert broken(doc) == []


def test_the_checker_sees_broken_links(tmp_path):
    """The check itself: a missing file, a missing heading and a link inside code."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# A page\n\n## Parquet, `datasets` and more\n")
    doc = tmp_path / "README.md"
    doc.write_text(
        "# Top\n\n[ok](docs/a.md#parquet-datasets-and-more) [self](#top) [web](https://x.org)\n"
        "![gone](docs/gone.png) [bad](docs/a.md#nothing)\n"
        "`[code](docs/none.md)`\n\n```\n[fenced](docs/none.md)\n```\n"
    )
    assert broken(doc, tmp_path) == [
        "README.md:4: docs/gone.png (no such file)",
        "README.md:4: docs/a.md#nothing (no such heading in docs/a.md)",
    ]


def test_slugs_follow_github():
    assert slug("Building and releasing the full corpus (`v1`)") == (
        "building-and-releasing-the-full-corpus-v1"
    )
    assert slug("Reproducing the paper's tables") == "reproducing-the-papers-tables"
    assert slug("Metadata record `episode` (string → string)") == (
        "metadata-record-episode-string--string"
    )


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_marked_blocks_are_closed(doc):
    """Blocks that tools fill (``<!-- name:start -->`` … ``<!-- name:end -->``) come in pairs."""
    marks = [(m.group(1), m.group(2)) for m in MARK.finditer(doc.read_text(encoding="utf-8"))]
    names = [name for name, _ in marks]
    for name in set(names):
        assert [kind for n, kind in marks if n == name] == ["start", "end"], name


def block(path: Path, name: str) -> str:
    text = path.read_text(encoding="utf-8")
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    assert text.count(start) == 1 and text.count(end) == 1, (path, name)
    return text[text.index(start) + len(start) : text.index(end)]


@pytest.mark.parametrize(
    ("doc", "name"), [("README.md", "results:cpu"), ("docs/training.md", "benchmark")]
)
def test_table_one_is_the_measured_one(doc, name):
    table = (ROOT / "results/cpu/table1.md").read_text(encoding="utf-8").strip()
    assert table.startswith("| Method | Criterion |")
    assert table in block(ROOT / doc, name)
