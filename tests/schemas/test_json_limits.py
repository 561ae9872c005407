"""JSON nesting bounded before the parser recurses (schemas.json_limits)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from schemas.json_limits import MAX_JSON_DEPTH, JsonDepthError, json_depth, loads_bounded

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    ("text", "depth"),
    [
        ("1", 0),
        ("[]", 1),
        ('{"k": {"k": {"k": []}}}', 4),
        ('"[[[{"', 0),  # brackets in a string
        (r'[["[[[\"["], {"a": [1]}]', 3),  # an escaped quote does not end the string
        (r'{"a\\": ["\\"]}', 2),  # an escaped backslash does not escape the quote
        (r'["\u005b", ["\\\"["]]', 2),
        ('[1, [2, [3]], "\u00e9]"]', 3),
    ],
)
def test_depth_counts_brackets_outside_strings(text: str, depth: int) -> None:
    assert json_depth(text) == depth
    assert json_depth(text.encode()) == depth


@pytest.mark.parametrize("open_close", [("[", "]"), ('{"a":', "}")])
def test_200000_deep_json_is_refused_before_the_parser_recurses(open_close) -> None:
    o, c = open_close
    text = o * 200_000 + "1" + c * 200_000
    for given in (text, text.encode()):
        with pytest.raises(JsonDepthError, match="nested 200000 deep"):
            loads_bounded(given)
    with pytest.raises(JsonDepthError):
        loads_bounded("[" * (MAX_JSON_DEPTH + 1) + "]" * (MAX_JSON_DEPTH + 1))
    assert loads_bounded("[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH) is not None


def test_honest_json_reads_as_json_loads_reads_it() -> None:
    data = {"files": [{"path": f"train/train_{i:06d}.mcap", "s": 'a"]\\'} for i in range(50)]}
    text = json.dumps(data)
    assert loads_bounded(text) == data == loads_bounded(text.encode())
    with pytest.raises(json.JSONDecodeError):
        loads_bounded('{"unterminated": "[[[')


def test_every_json_reader_of_the_project_is_bounded() -> None:
    """The manifest, croissant.json, shard metadata and results.json readers once caught a
    RecursionError from json.loads (or did not)."""
    found = []
    for package in ("schemas", "datagen", "loaders", "models"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path.name == "json_limits.py":
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if re.search(r"\bjson\.loads?\(|RecursionError", line):
                    found.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not found, found
