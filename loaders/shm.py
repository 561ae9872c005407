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

The first batch in a block carries its file descriptor: torch passes it over a new socket
connection to the worker, with an authentication handshake. The main process then keeps
the block mapped for as long as the worker lives, and says so in byte 1 of the header;
later batches in that block name it instead of passing it again, and the pages the main
process has touched stay mapped. Measured with 2 workers and batches of 8: about 1.4 ms of
CPU less per batch on the two sides, and, for a consumer that reads the pixels of 480x720
views, about 3.5 ms less of page faults per batch. A thread of the main process waits on a
pidfd per worker and unmaps a worker's blocks when it exits; a worker that drops a block
says so with its next batch. Where pidfds are missing the main process keeps no block, and
every batch passes its descriptor.
"""

from __future__ import annotations

import atexit
import contextlib
import itertools
import math
import os
import select
import threading
import time
import weakref
from typing import Any

import numpy as np
import torch

#: Bytes before a block's payload (byte 0: the main process holds a batch in it; byte 1: the
#: main process keeps the block mapped, so a batch names the block instead of passing it).
HEADER = 64
_HELD, _KEPT = 0, 1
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
    __slots__ = ("storage", "state", "baseline", "serial")

    def __init__(self, nbytes: int, serial: int) -> None:
        self.storage = new_shared_storage(HEADER + nbytes)
        self.state = torch.empty(0, dtype=torch.uint8).set_(self.storage, 0, (HEADER,)).numpy()
        self.state[:] = 0
        self.baseline = _use_count(self.storage)  # references of the pool itself
        self.serial = serial  # names the block to the main process

    @property
    def capacity(self) -> int:
        return self.storage.nbytes() - HEADER

    def free(self) -> bool:
        return self.baseline is not None and (
            self.state[_HELD] == 0 and _use_count(self.storage) == self.baseline
        )


_POOLS = itertools.count()
#: Names a worker's pool of blocks: (pid, creation time in ns, count in that process).
Token = tuple[int, int, int]
#: A block named by a batch: (serial, byte offset, shape, strides, dtype).
_Named = tuple[int, int, tuple[int, ...], tuple[int, ...], torch.dtype]


def _pool_token() -> Token:
    """Names a pool of blocks among all processes of a machine: pid, creation time, count."""
    return (os.getpid(), time.time_ns(), next(_POOLS))


class SharedBlocks:
    """The blocks of one worker process (empty again after a fork)."""

    def __init__(self, size: int = POOL_SIZE) -> None:
        self.size = size
        self.blocks: list[_Block] = []
        self.by_ptr: dict[int, _Block] = {}
        self.lock = threading.Lock()
        self.token = _pool_token()
        self.serials = itertools.count()
        self.dropped: list[int] = []  # serials of blocks dropped since the last batch sent

    def tensor(self, shape: tuple[int, ...], dtype: torch.dtype = torch.uint8) -> torch.Tensor:
        """An uninitialised tensor in a free block (a new one when none is free)."""
        itemsize = torch.empty(0, dtype=dtype).element_size()
        nbytes = math.prod(shape) * itemsize
        with self.lock:
            fits = [b for b in self.blocks if b.capacity >= nbytes and b.free()]
            if fits:
                block = min(fits, key=lambda b: b.capacity)
            else:
                block = _Block(nbytes, next(self.serials))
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
        if block.state[_KEPT]:
            self.dropped.append(block.serial)

    def lend(self, tensor: torch.Tensor) -> _Block | None:
        """Mark the block of ``tensor`` as held by the main process; None if it has none."""
        block = self.by_ptr.get(tensor.untyped_storage().data_ptr())
        if block is None:
            return None
        block.state[_HELD] = 1
        return block

    def take_dropped(self) -> list[int]:
        """Serials of kept blocks dropped since the last call (the main process unmaps them)."""
        with self.lock:
            dropped, self.dropped = self.dropped, []
        return dropped

    def _after_fork(self) -> None:
        self.blocks, self.by_ptr, self.lock = [], {}, threading.Lock()
        self.token, self.serials, self.dropped = _pool_token(), itertools.count(), []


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
    state[_HELD] = 0


class KeptBlocks:
    """Worker blocks this process keeps mapped, each until its worker exits (or drops it).

    A daemon thread waits on a pidfd per worker (``os.pidfd_open``) and forgets the blocks of
    a worker that has exited; tensors of its batches still in use keep their memory.
    """

    def __init__(self) -> None:
        self._reset()

    def _reset(self) -> None:
        self.lock = threading.Lock()
        self.blocks: dict[tuple[Token, int], tuple[np.ndarray, np.ndarray]] = {}
        self.pidfds: dict[Token, int] = {}
        self._wake: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False

    def keep(self, token: Token, serial: int, memory: np.ndarray, state: np.ndarray) -> bool:
        """Keep a block (its whole memory and header) while the worker of ``token`` lives;
        False if this process cannot watch that worker (no pidfds here)."""
        with self.lock:
            if token not in self.pidfds:
                pidfd_open = getattr(os, "pidfd_open", None)
                if pidfd_open is None:
                    return False
                try:
                    if self._wake is None:
                        self._wake = os.pipe()
                    self.pidfds[token] = pidfd_open(token[0])
                except OSError:
                    return False
                if self._thread is None:
                    self._thread = threading.Thread(
                        target=self._watch, name="loaders-kept-blocks", daemon=True
                    )
                    self._thread.start()
                    atexit.register(self._stop)
                else:
                    os.write(self._wake[1], b"w")
            self.blocks[token, serial] = (memory, state)
        return True

    def get(self, token: Token, serial: int) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            found = self.blocks.get((token, serial))
        if found is None:
            raise RuntimeError(
                f"a worker batch names shared block {serial} of worker {token[0]}, which this "
                "process does not keep (the batch reached another process than its first ones)"
            )
        return found

    def forget(self, token: Token, serials: list[int]) -> None:
        """Unmap blocks the worker of ``token`` has dropped."""
        with self.lock:
            for serial in serials:
                self.blocks.pop((token, serial), None)

    def _watch(self) -> None:
        assert self._wake is not None
        wake = self._wake[0]
        poller = select.poll()
        poller.register(wake, select.POLLIN)
        watched: dict[int, Token] = {}
        while True:
            with self.lock:
                for token, fd in self.pidfds.items():
                    if fd not in watched:
                        watched[fd] = token
                        poller.register(fd, select.POLLIN)
            for fd, _ in poller.poll():
                if self._stopping:
                    return
                if fd == wake:
                    os.read(wake, 4096)
                    continue
                token = watched.pop(fd)  # that worker has exited
                poller.unregister(fd)
                with self.lock:
                    del self.pidfds[token]
                    gone = [self.blocks.pop(k) for k in list(self.blocks) if k[0] == token]
                os.close(fd)
                del gone  # unmapped here, outside the lock

    def _stop(self) -> None:
        """Stop the watcher before the interpreter finalizes: a daemon thread that frees a
        tensor then (torch releases the GIL to do it) is ended from inside C++ code, which
        aborts the process."""
        thread, wake = self._thread, self._wake
        if thread is None or wake is None:
            return
        self._stopping = True
        with contextlib.suppress(OSError):
            os.write(wake[1], b"s")
        thread.join(timeout=5)

    def _after_fork(self) -> None:
        """A forked child keeps no blocks of its parent's workers and has no watcher."""
        for fd in [*self.pidfds.values(), *(self._wake or ())]:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._reset()


#: The worker blocks this process keeps mapped.
KEPT_BLOCKS = KeptBlocks()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=KEPT_BLOCKS._after_fork)


def _batch_view(
    memory: np.ndarray,
    state: np.ndarray,
    start: int,
    shape: tuple[int, ...],
    stride: tuple[int, ...],
    dtype: torch.dtype,
) -> torch.Tensor:
    """A batch's tensor over its block's ``memory``, through a numpy view of its own whose
    finalizer releases the block to the worker once nothing uses the batch any more."""
    nbytes = math.prod(shape) * dtype.itemsize
    view = memory[start : start + nbytes]  # a new array object per batch
    weakref.finalize(view, _release, state)
    return torch.from_numpy(view).view(dtype).as_strided(shape, stride)


def _over_block(tensor: torch.Tensor, token: Token, serial: int) -> torch.Tensor:
    """``tensor``, received with its block's descriptor, rebuilt over the whole block; the
    block is kept mapped when this process can watch its worker (header byte 1 says so)."""
    storage = tensor.untyped_storage()
    whole = torch.empty(0, dtype=torch.uint8).set_(storage, 0, (storage.nbytes(),))
    memory = whole.numpy()
    state = whole[:HEADER].numpy()  # its own array: it keeps the block mapped, not ``memory``
    if KEPT_BLOCKS.keep(token, serial, memory, state):
        state[_KEPT] = 1
    start = tensor.storage_offset() * tensor.element_size()
    return _batch_view(
        memory, state, start, tuple(tensor.shape), tuple(tensor.stride()), tensor.dtype
    )


def _rebuild_batch(
    keys: list[str],
    tensors: dict[str, Any],
    arrays: dict[str, tuple[np.ndarray, list[int] | None]],
    lent: dict[str, int],
    named: dict[str, _Named],
    token: Token,
    dropped: list[int],
) -> dict[str, Any]:
    if dropped:
        KEPT_BLOCKS.forget(token, dropped)
    batch: dict[str, Any] = {}
    for key in keys:
        if key in arrays:
            arr, dims = arrays[key]
            t = torch.from_numpy(arr if arr.flags.writeable else arr.copy())
            batch[key] = t if dims is None else t.permute(*dims)
        elif key in named:
            serial, start, shape, stride, dtype = named[key]
            memory, state = KEPT_BLOCKS.get(token, serial)
            batch[key] = _batch_view(memory, state, start, shape, stride, dtype)
        elif key in lent:
            batch[key] = _over_block(tensors[key], token, lent[key])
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
        blocks = WORKER_BLOCKS
        arrays = {k: _in_memory_order(v) for k, v in self.items() if _inlined(v)}
        tensors = {k: v for k, v in self.items() if k not in arrays}
        lent: dict[str, int] = {}
        named: dict[str, _Named] = {}
        for k, v in tensors.items():
            if not (
                isinstance(v, torch.Tensor)
                and memory_order(v) is not None
                and v.dtype in _NUMPY_DTYPES
            ):
                continue
            block = blocks.lend(v)
            if block is None:
                continue
            if block.state[_KEPT]:  # the main process has it mapped: name it
                start = v.storage_offset() * v.element_size()
                named[k] = (block.serial, start, tuple(v.shape), tuple(v.stride()), v.dtype)
            else:
                lent[k] = block.serial
        tensors = {k: v for k, v in tensors.items() if k not in named}
        dropped = blocks.take_dropped()
        return (
            _rebuild_batch,
            (list(self.keys()), tensors, arrays, lent, named, blocks.token, dropped),
        )
