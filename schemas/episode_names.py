"""The one parser of episode file names: ``<split>/<split>_<index>.mcap``.

An index is written with at least six digits (``train_000042.mcap``) and at most
:data:`INDEX_DIGITS`; any other spelling (a copy's ``train_000000 (copy).mcap``, ``foo.mcap``,
a name with leading zeros beyond six digits, a split that is not one of
:data:`schemas.splits.SPLIT_NAMES` or differs from its folder's) is no episode name. Every
reader of names (build, verify, export, evaluation) goes through :func:`parse_episode_path`,
so that a bad name is one problem line, never a crash or an allocation sized by the name.
"""

from __future__ import annotations

import re

from schemas.errors import WarehouseSTLError
from schemas.splits import SPLIT_NAMES

__all__ = [
    "INDEX_DIGITS",
    "EpisodeNameError",
    "episode_name",
    "is_episode_path",
    "parse_episode_name",
    "parse_episode_path",
]

#: Most digits of an episode index (a billion episodes per split).
INDEX_DIGITS = 9
_NAME = re.compile(rf"^(?P<split>[a-z0-9]+)_(?P<index>[0-9]{{6,{INDEX_DIGITS}}})\.mcap$")


class EpisodeNameError(WarehouseSTLError, ValueError):
    """A file name or manifest path that is not an episode's."""


def episode_name(split: str, index: int) -> str:
    """``<split>_<index:06d>.mcap``, the file name of episode ``index`` of ``split``."""
    return f"{split}_{index:06d}.mcap"


def parse_episode_name(name: str, split: str | None = None) -> tuple[str, int]:
    """``(split, index)`` of an episode file name; ``split``, when given, must be its split.

    Raises:
        EpisodeNameError: ``name`` is not an episode file name (of ``split``).
    """
    match = _NAME.match(name) if isinstance(name, str) else None
    if match is None or match["split"] not in SPLIT_NAMES:
        raise EpisodeNameError(
            f"{name!r} is not an episode file name (<split>_<index>.mcap, e.g. train_000000.mcap)"
        )
    found, index = match["split"], int(match["index"])
    if episode_name(found, index) != name:
        raise EpisodeNameError(
            f"{name!r}: the index is not written as {episode_name(found, index)}"
        )
    if split is not None and found != split:
        raise EpisodeNameError(f"{name!r} is not an episode of split {split!r}")
    return found, index


def parse_episode_path(path: str) -> tuple[str, int]:
    """``(split, index)`` of a corpus-relative POSIX path ``<split>/<split>_<index>.mcap``.

    Raises:
        EpisodeNameError: ``path`` is not an episode's path (with the split's folder).
    """
    folder, slash, name = path.partition("/") if isinstance(path, str) else ("", "", "")
    if not slash or "/" in name:
        raise EpisodeNameError(f"{path!r} is not an episode path (<split>/<split>_<index>.mcap)")
    if folder not in SPLIT_NAMES:
        raise EpisodeNameError(f"{path!r}: {folder!r} is not a split folder")
    return parse_episode_name(name, folder)


def is_episode_path(path: str) -> bool:
    """Whether ``path`` parses with :func:`parse_episode_path`."""
    try:
        parse_episode_path(path)
    except EpisodeNameError:
        return False
    return True
