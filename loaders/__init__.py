"""Torch datasets and data loaders over WarehouseSTL MCAP episodes.

``import loaders`` is light: the torch-based names below are imported on first use, so
``loaders.download`` works without torch installed.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "EpisodeDataset": "loaders.dataset",
    "EpisodeFile": "loaders.dataset",
    "CorpusError": "loaders.dataset",
    "make_loader": "loaders.dataset",
    "collate_episodes": "loaders.collate",
    "CollateError": "loaders.collate",
    "ImageCache": "loaders.image_cache",
    "CachedItems": "loaders.item_cache",
    "Normalization": "loaders.stats",
    "compute_normalization": "loaders.stats",
    "Compose": "loaders.transforms",
    "ImagesToFloat": "loaders.transforms",
    "NormalizePoses": "loaders.transforms",
    "CorruptEpisodeError": "schemas.episode",
    "download": "loaders.download",
    "ensure_corpus": "loaders.download",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'loaders' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
