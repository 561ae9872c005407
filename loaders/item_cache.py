"""``CachedItems``: a dataset's items kept in memory after their first read.

Training visits every episode once per epoch; from the second epoch on, a cached item costs a
copy of its tensors instead of reading, checking and decoding its file. The cache lives in
the process that reads (a dict of items by index), holds at most ``max_bytes`` of tensor and
array data (the first items read are kept, as :data:`loaders.dataset.HEAD_CACHE_FILES` explains
for file heads: epochs visit the items in a new order each time, so evicting the least recently
used would leave almost nothing to hit), and gives out copies, so nothing a caller does to an
item reaches the cache.

With ``DataLoader`` workers: a worker gets the wrapper as it is when the worker starts. Under
the ``fork`` start method (Linux's default) that includes every item already cached, shared
copy-on-write with the main process, so :meth:`CachedItems.fill` in the main process before
the loaders start gives every worker the whole cache; under ``spawn`` (or when pickled) a
worker starts empty and keeps what it reads while it lives (``persistent_workers=True``
keeps it across epochs).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

Item = dict[str, Any]

#: Default bound of one cache (per process): about 12,000 items of 4 views at 96x144.
DEFAULT_MAX_BYTES = 2 << 30
#: Bytes counted for an item's dict, strings and small objects besides its arrays.
ITEM_OVERHEAD_BYTES = 4096
#: Items read per call of the wrapped dataset's ``__getitems__`` by :meth:`CachedItems.fill`.
FILL_BATCH = 16


def item_nbytes(item: Item) -> int:
    """Bytes an item holds in tensors and numpy arrays, plus :data:`ITEM_OVERHEAD_BYTES`."""
    total = ITEM_OVERHEAD_BYTES
    for value in item.values():
        if isinstance(value, (torch.Tensor, np.ndarray)):
            total += value.nbytes
    return total


def copy_item(item: Item) -> Item:
    """A copy of ``item`` that shares nothing mutable with it: tensors and arrays are cloned
    (keeping their strides, so channels-last images stay channels-last), lists, dicts and sets
    copied; other values (numbers, strings, frozen objects) are shared."""
    out: Item = {}
    for key, value in item.items():
        if isinstance(value, torch.Tensor):
            out[key] = value.clone()
        elif isinstance(value, np.ndarray):
            out[key] = value.copy(order="K")
        elif isinstance(value, (list, dict, set)):
            out[key] = type(value)(value)
        else:
            out[key] = value
    return out


class CachedItems(Dataset):
    """``dataset``'s items, each read once per process and then served from memory.

    Args:
        dataset: a map-style dataset whose items are dicts (an
            :class:`loaders.dataset.EpisodeDataset`); its ``__getitems__``, when it has one,
            reads the misses of a batch together.
        max_bytes: most bytes of item data this process keeps (see :func:`item_nbytes`);
            items read once the cache is full are served but not kept.
        transform: applied to each item as it leaves the cache (a random augmentation
            belongs here, not in ``dataset``, whose output is what is cached).

    Items are equal to ``dataset``'s, value for value and stride for stride; indices follow
    ``dataset``'s (negative ones count from the end).
    """

    def __init__(
        self,
        dataset: Dataset,
        max_bytes: int = DEFAULT_MAX_BYTES,
        transform: Callable[[Item], Item] | None = None,
    ) -> None:
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, (int, np.integer)):
            raise ValueError(f"max_bytes must be an int >= 0, got {max_bytes!r}")
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
        if transform is not None and not callable(transform):
            raise ValueError("transform must be callable")
        self.dataset = dataset
        self.max_bytes = int(max_bytes)
        self.transform = transform
        self._store: dict[int, Item] = {}
        self.nbytes = 0  # item data held (in this process)
        self.hits = 0  # items served from the cache (in this process)
        self.misses = 0  # items read from ``dataset`` (in this process)
        self._full = False
        self._lock = threading.Lock()

    def __getstate__(self) -> dict[str, Any]:
        # A pickled copy (a spawned worker) starts empty: items would travel one by one.
        state = self.__dict__.copy()
        state["_store"] = {}
        state["nbytes"] = state["hits"] = state["misses"] = 0
        state["_full"] = False
        del state["_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __repr__(self) -> str:
        return (
            f"CachedItems({self.dataset!r}, items={len(self._store)}, "
            f"nbytes={self.nbytes}, max_bytes={self.max_bytes})"
        )

    @property
    def cached(self) -> int:
        """Items held in this process."""
        return len(self._store)

    def _key(self, index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"dataset index must be an int, got {type(index).__name__}")
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for {n} items")
        return int(index) % n

    def _keep(self, key: int, item: Item) -> None:
        size = item_nbytes(item)
        with self._lock:
            if key in self._store:
                return
            if self.nbytes + size > self.max_bytes:
                self._full = True
                return
            self._store[key] = item
            self.nbytes += size

    def _out(self, item: Item) -> Item:
        item = copy_item(item)
        return self.transform(item) if self.transform is not None else item

    def __getitem__(self, index: int) -> Item:
        key = self._key(index)
        item = self._store.get(key)
        if item is not None:
            self.hits += 1
            return self._out(item)
        self.misses += 1
        item = self.dataset[key]
        self._keep(key, item)
        return self._out(item)

    def __getitems__(self, indices: Sequence[int]) -> list[Item]:
        """The items of a batch, in order; the misses are read with one call of
        ``dataset.__getitems__`` when it has one (an ``EpisodeDataset`` decodes them side
        by side)."""
        keys = [self._key(i) for i in indices]
        found = {k: self._store[k] for k in keys if k in self._store}
        missing = list(dict.fromkeys(k for k in keys if k not in found))
        self.hits += sum(1 for k in keys if k in found)
        if missing:
            self.misses += len(missing)
            for k, item in zip(missing, self._read(missing), strict=True):
                self._keep(k, item)
                found[k] = item
        return [self._out(found[k]) for k in keys]

    def _read(self, keys: list[int]) -> list[Item]:
        getitems = getattr(self.dataset, "__getitems__", None)
        if getitems is not None and len(keys) > 1:
            return list(getitems(keys))
        return [self.dataset[k] for k in keys]

    def fill(self) -> int:
        """Read every item not yet cached, in index order, until the bound is reached
        (items that do not fit are read and dropped); the number of items cached."""
        pending = [k for k in range(len(self)) if k not in self._store]
        for at in range(0, len(pending), FILL_BATCH):
            if self._full:
                break
            chunk = pending[at : at + FILL_BATCH]
            self.misses += len(chunk)
            for k, item in zip(chunk, self._read(chunk), strict=True):
                self._keep(k, item)
        return len(self._store)


__all__ = ["DEFAULT_MAX_BYTES", "CachedItems", "copy_item", "item_nbytes"]
