"""JSON read with a bound on its nesting, checked before the parser recurses.

``json.loads`` recurses once per nested array or object: a few hundred kilobytes of ``[``
reach Python's recursion limit (a ``RecursionError`` from deep inside the parser, or worse in
a thread with a small stack). :func:`loads_bounded` first measures the nesting of the text,
brackets outside strings only, without recursion, and refuses a text nested deeper than
``max_depth`` with a :class:`JsonDepthError`; every JSON file the project reads (manifest,
``croissant.json``, a shard's metadata record, ``results.json``) nests a handful of levels.
"""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np

from schemas.errors import WarehouseSTLError

__all__ = ["MAX_JSON_DEPTH", "JsonDepthError", "json_depth", "loads_bounded"]

#: Deepest nesting of arrays and objects a reader accepts (the project's files nest < 10).
MAX_JSON_DEPTH = 64

# A JSON string once its escaped backslashes and quotes are gone and only quotes and brackets
# are left of it.
_STRING = re.compile(rb'"[^"]*"')
# Every byte but quotes and brackets.
_OTHER_BYTES = bytes(set(range(256)) - set(b'"[]{}'))


class JsonDepthError(WarehouseSTLError, ValueError):
    """A JSON text nests arrays and objects deeper than a reader accepts."""


def json_depth(text: str | bytes | bytearray) -> int:
    """The deepest nesting of arrays and objects in ``text``, counting brackets outside
    strings (no recursion; linear in the length of the text). For a text that is not JSON
    the count is of its brackets up to where it stops being JSON, which is all the parser
    would see before it fails."""
    data = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else bytes(text)
    # Escaped backslashes pair up from the left, then no escaped quote ends a string.
    data = data.replace(b"\\\\", b"").replace(b'\\"', b"")
    brackets = _STRING.sub(b"", data.translate(None, _OTHER_BYTES)).translate(None, b'"')
    if not brackets:
        return 0
    codes = np.frombuffer(brackets, dtype=np.uint8)
    steps = np.where((codes == ord("[")) | (codes == ord("{")), 1, -1).astype(np.int64)
    return int(max(0, np.cumsum(steps).max()))


def loads_bounded(text: str | bytes | bytearray, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """``json.loads(text)`` for a text nested at most ``max_depth`` deep.

    Raises:
        JsonDepthError: The text nests deeper (found before the parser runs).
        json.JSONDecodeError, UnicodeDecodeError: As ``json.loads`` for a text that is not
            JSON.
    """
    depth = json_depth(text)
    if depth > max_depth:
        raise JsonDepthError(f"JSON nested {depth} deep (at most {max_depth})")
    return json.loads(text)
