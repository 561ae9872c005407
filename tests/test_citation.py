"""``CITATION.cff``, ``pyproject.toml`` and the BibTeX entries of the README and the card say
the same thing as the code: version, what was built and when, what is not published, URLs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from datagen.release.croissant import HUB_URL, RELEASE_STATUS, TITLE, V1_BUILT, V1_GENERATOR, bibtex
from schemas import __version__
from schemas.transfer import DEFAULT_SOURCE, HF_DEFAULT_ENDPOINT

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[1]


def test_citation_cff_parses_and_carries_the_package_version():
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text(encoding="utf-8"))
    pyproject = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    project_version = re.search(r'^version = "([^"]+)"$', pyproject, re.M)
    assert cff["cff-version"] == "1.2.0"
    assert cff["version"] == __version__ == project_version.group(1)
    assert "date-released" not in cff  # nothing is released yet
    assert "Nothing is published yet" in cff["message"]
    assert f"generator {V1_GENERATOR}" in cff["message"] and V1_BUILT in cff["message"]
    assert cff["title"] == TITLE
    assert cff["url"] == HUB_URL
    table = pyproject.split("\n[project.urls]\n", 1)[1].split("\n\n", 1)[0]
    urls = dict(re.findall(r'^(\w+) = "([^"]+)"$', table, re.M))
    assert cff["repository-code"] == urls["Repository"] != HUB_URL
    assert urls["Dataset"] == HUB_URL
    assert cff["authors"] == [{"name": "WarehouseSTL developers"}]
    assert set(cff["license"]) == {"CC-BY-4.0", "Apache-2.0"}


def test_the_url_is_where_downloads_come_from():
    assert DEFAULT_SOURCE.startswith("hf://datasets/")
    repo = DEFAULT_SOURCE.removeprefix("hf://datasets/")
    assert f"{HF_DEFAULT_ENDPOINT}/datasets/{repo}" == HUB_URL


@pytest.mark.parametrize("doc", ["README.md", "DATASET_CARD.md"])
def test_readme_and_card_hold_the_bibtex_entry(doc):
    text = (ROOT / doc).read_text(encoding="utf-8")
    entry = bibtex()
    assert entry in text
    assert f"version = {{{__version__}}}" in entry and HUB_URL in entry and RELEASE_STATUS in entry
    assert "released" not in entry.replace("not released", "")
