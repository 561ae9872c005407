"""``CITATION.cff`` and the BibTeX entries of the README and the card say the same thing as
the code: version, release date, URL."""

from __future__ import annotations

import datetime
import re
from pathlib import Path

import pytest

from datagen.croissant import DATE_RELEASED, HUB_URL, TITLE, bibtex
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
    assert cff["date-released"] == datetime.date.fromisoformat(DATE_RELEASED)
    assert cff["title"] == TITLE
    assert cff["url"] == HUB_URL == cff["repository"]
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
    assert f"version = {{{__version__}}}" in entry and HUB_URL in entry and DATE_RELEASED in entry
