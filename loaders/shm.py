"""Shared-memory batch blocks that ``DataLoader`` workers reuse, and the batch pickling that
carries them to the main process.

A worker's batch reaches the main process through shared memory. Fresh shared memory costs
one page fault (and the kernel's zeroing) per 4 KiB page: for a 33 MB batch of full-size
views that was measured at 1.8 ms per sample, about half the work of decoding it. So each
worker keeps a few blocks and writes a batch into one the main process has released.

A block starts with a :data:`HEADER` of which byte 0 says who may write it: 0 the worker,
1 the main process still uses a batch in it. The worker sets 1 when it pickles a batch
that lives in the block; the main process rebuilds that batch's tensors over a numpy view
of the block, and a finalizer of that view sets 0 once no tensor of the batch (or a view
of one) is left. The worker also waits until none of its own tensors use the block. A
block whose batch never reaches the main process is simply not reused.
"""

from __future__ import annotations

import math
import os
import threading
import weakref
from typing import Any

import numpy as np
import torch

#: Bytes before a block's payload (byte 0: the main process holds a batch in it).
HEADER = 64
#: Blocks a worker keeps for reuse (a batch in flight per prefetch slot, one being filled,
#: one the main process holds).
POOL_SIZE = 5
#: Tensors of a worker's batch up to this size travel to the main process inside the pickled
#: batch; larger ones through shared memory. Each shared tensor costs a file descriptor sent
#: over a fresh socket connection, far more than a few KiB of bytes.
INLINE_MAX_BYTES = 256 * 1024

# madvise(2) advice that faults a whole range in with one call (Linux >= 5.14).
_MADV_POPULATE_WRITE = 23
_PAGE = 4096
_LOCAL = threading.local()
_NUMPY_DTYPES = frozenset(
    {torch.bool, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64}
    | {torch.float16, torch.float32, torch.float64}
)


def _madvise() -> Any:
    """libc's ``madvise`` (None where there is none); looked up once per thread."""
    fn = getattr(_LOCAL, "madvise", False)
    if fn is False:
        import ctypes

        try:
            fn = ctypes.CDLL(None, use_errno=True).madvise
            fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
            fn.restype = ctypes.c_int
        except (OSError, AttributeError):
            fn = None
        _LOCAL.madvise = fn
    return fn


def _use_count(storage: torch.UntypedStorage) -> int | None:
    count = getattr(torch._C, "_storage_Use_Count", None)
    return None if count is None else int(count(storage._cdata))


def new_shared_storage(nbytes: int) -> torch.UntypedStorage:
    """Uninitialised shared memory whose pages are faulted in with one ``MADV_POPULATE_WRITE``
    call (shared memory has no transparent huge pages; a no-op on kernels without it)."""
    storage = torch.UntypedStorage._new_shared(nbytes)
    madvise = _madvise()
    if madvise is not None and nbytes >= 16 * _PAGE:
        ptr = storage.data_ptr()
        start = ptr - ptr % _PAGE
        madvise(start, ptr + nbytes - start, _MADV_POPULATE_WRITE)  # failure only costs speed
    return storage


class _Block:
    __slots__ = ("storage", "state", "baseline")

    def __init__(self, nbytes: int) -> None:
        self.storage = new_shared_storage(HEADER + nbytes)
        self.state = torch.empty(0, dtype=torch.uint8).set_(self.storage, 0, (HEADER,)).numpy()
        self.state[0] = 0
        self.baseline = _use_count(self.storage)  # references of the pool itself

    @property
    def capacity(self) -> int:
        return self.storage.nbytes() - HEADER

    def free(self) -> bool:
        return self.baseline is not None and (
            self.state[0] == 0 and _use_count(self.storage) == self.baseline
        )


class SharedBlocks:
    """The blocks of one worker process (empty again after a fork)."""

    def __init__(self, size: int = POOL_SIZE) -> None:
        self.size = size
        self.blocks: list[_Block] = []
        self.by_ptr: dict[int, _Block] = {}
        self.lock = threading.Lock()

    def tensor(self, shape: tuple[int, ...], dtype: torch.dtype = torch.uint8) -> torch.Tensor:
        """An uninitialised tensor in a free block (a new one when none is free)."""
        itemsize = torch.empty(0, dtype=dtype).element_size()
        nbytes = math.prod(shape) * itemsize
        with self.lock:
            fits = [b for b in self.blocks if b.capacity >= nbytes and b.free()]
            if fits:
                block = min(fits, key=lambda b: b.capacity)
            else:
                block = _Block(nbytes)
                if len(self.blocks) >= self.size:
                    spare = [b for b in self.blocks if b.free()]
                    if spare:  # a free block too small for this batch makes room
                        self._drop(min(spare, key=lambda b: b.capacity))
                if len(self.blocks) < self.size:
                    self.blocks.append(block)
                    self.by_ptr[block.storage.data_ptr()] = block
        return torch.empty(0, dtype=dtype).set_(block.storage, HEADER // itemsize, shape)

    def _drop(self, block: _Block) -> None:
        self.blocks.remove(block)
        del self.by_ptr[block.storage.data_ptr()]

    def lend(self, tensor: torch.Tensor) -> bool:
        """Mark the block of ``tensor`` as held by the main process; False if it has none."""
        block = self.by_ptr.get(tensor.untyped_storage().data_ptr())
        if block is None:
            return False
        block.state[0] = 1
        return True

    def _after_fork(self) -> None:
        self.blocks, self.by_ptr, self.lock = [], {}, threading.Lock()


#: This process's blocks; a forked ``DataLoader`` worker starts with none.
WORKER_BLOCKS = SharedBlocks()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=WORKER_BLOCKS._after_fork)


def _inlined(value: Any) -> bool:
    return (
        isinstance(value, torch.Tensor)
        and value.device.type == "cpu"
        and not value.requires_grad
        and value.dtype in _NUMPY_DTYPES
        and value.nbytes <= INLINE_MAX_BYTES
    )


def memory_order(t: torch.Tensor) -> list[int] | None:
    """The dimensions of a dense, non-overlapping ``t`` from outermost to innermost in
    memory (``[0, 2, 3, 1]`` for a channels-last ``[V, 3, H, W]``), None if it is not dense."""
    if t.numel() == 0:
        return None
    order = sorted(range(t.ndim), key=lambda d: (-t.stride(d), -t.shape[d]))
    expected = 1
    for d in reversed(order):
        if t.shape[d] != 1 and t.stride(d) != expected:
            return None
        expected *= t.shape[d]
    return order


def _in_memory_order(t: torch.Tensor) -> tuple[np.ndarray, list[int] | None]:
    """``t`` as an array in its memory order (pickling keeps it dense, without a transposing
    copy) and the permutation back to ``t``'s dimensions (None: none needed)."""
    order = memory_order(t)
    if order is None or order == sorted(order):
        return t.numpy(), None
    return t.permute(*order).numpy(), [order.index(d) for d in range(t.ndim)]


def _release(state: np.ndarray) -> None:
    state[0] = 0


def _over_block(tensor: torch.Tensor) -> torch.Tensor:
    """``tensor`` rebuilt over a numpy view of its block, whose finalizer releases the block
    to the worker once nothing uses the batch any more."""
    storage = tensor.untyped_storage()
    whole = torch.empty(0, dtype=torch.uint8).set_(storage, 0, (storage.nbytes(),))
    memory = whole.numpy()
    state = whole[:HEADER].numpy()  # its own array: it keeps the block mapped, not ``memory``
    weakref.finalize(memory, _release, state)
    start = tensor.storage_offset() * tensor.element_size()
    payload = torch.from_numpy(memory[start : start + tensor.nbytes]).view(tensor.dtype)
    return payload.as_strided(tensor.shape, tensor.stride())


def _rebuild_batch(
    keys: list[str],
    tensors: dict[str, Any],
    arrays: dict[str, tuple[np.ndarray, list[int] | None]],
    lent: list[str],
) -> dict[str, Any]:
    batch: dict[str, Any] = {}
    for key in keys:
        if key in arrays:
            arr, dims = arrays[key]
            t = torch.from_numpy(arr if arr.flags.writeable else arr.copy())
            batch[key] = t if dims is None else t.permute(*dims)
        elif key in lent:
            batch[key] = _over_block(tensors[key])
        else:
            batch[key] = tensors[key]
    return batch


class WorkerBatch(dict):
    """A batch collated in a ``DataLoader`` worker; it arrives in the main process as a
    plain dict.

    torch moves every tensor a worker sends into shared memory of its own, one file descriptor
    per tensor passed over a new socket connection: for the dozen small tensors of a batch
    that costs more than collating it. Here tensors up to :data:`INLINE_MAX_BYTES` travel as
    bytes inside the pickled batch, and only the large ones (the images) through shared
    memory, in the reusable block ``EpisodeDataset`` decoded them into.
    """

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        arrays = {k: _in_memory_order(v) for k, v in self.items() if _inlined(v)}
        tensors = {k: v for k, v in self.items() if k not in arrays}
        lent = [
            k
            for k, v in tensors.items()
            if isinstance(v, torch.Tensor)
            and memory_order(v) is not None
            and v.dtype in _NUMPY_DTYPES
            and WORKER_BLOCKS.lend(v)
        ]
        return (_rebuild_batch, (list(self.keys()), tensors, arrays, lent))
