"""Batching of :class:`loaders.dataset.EpisodeDataset` items into the models' input dict.

``collate_episodes`` is the ``collate_fn`` to give a ``torch.utils.data.DataLoader``. The
batch it returns is the input contract of :mod:`models`:

============================  =====================  ============================================
key                           type / shape           meaning
============================  =====================  ============================================
``images``                    uint8 ``[B,V,3,H,W]``  t = 0 camera views, RGB (channels-last in
                                                     memory unless the dataset says otherwise;
                                                     absent when it reads no views)
``K``                         float32 ``[B,V,3,3]``  intrinsics of the (resized) views
``world_from_camera``         float32 ``[B,V,4,4]``  camera poses in the world frame
``start_pose``                float32 ``[B,3]``      ``(x, y, yaw)`` at t = 0
``trajectory``                float32 ``[B,T,3]``    expert poses at t = 1..T
``arena``                     float32 ``[B,4]``      ``(x_min, y_min, x_max, y_max)``
``limits``                    float32 ``[B,3]``      ``(d_max, dpsi_max, robot_radius)``
``obstacles``                 float32 ``[B,O,P,2]``  footprint polygons, zero padded
``obstacle_mask``             bool ``[B,O]``         real obstacles
``vertex_mask``               bool ``[B,O,P]``       real vertices
``stl_ids``                   int64 ``[B,L]``        ``schemas.stl.TOKEN_VOCAB`` ids, 0 = padding
``stl_intervals``             float32 ``[B,L,2]``    ``(a, b) / horizon`` (0 for non-temporal)
``stl_depth``                 int64 ``[B,L]``        AST depth of each token
``stl_arity``                 int64 ``[B,L]``        children of each token
``stl_mask``                  bool ``[B,L]``         real tokens
``horizon``                   int                    T, equal for the whole batch
``stream_images``             uint8 ``[B,S,V,3,H,W]`` only with ``frames="stream"``
``stream_t``                  int64 ``[B,S]``        time step of each stream frame
============================  =====================  ============================================

Every other key becomes a list with one entry per item (``formula``, ``regions``,
``stl_tokens``, ``subset``, ``episode_id``, ``split``, ``layout_id``, ``template_id``,
``dt``, ...). ``TOKEN_VOCAB`` reserves id 0 for ``"<pad>"``, so token ids are used unshifted.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import get_worker_info

from schemas.errors import WarehouseSTLError
from schemas.stl import TOKEN_VOCAB, StlToken, token_id

#: Keys stacked into one tensor (every item must give the same shape).
STACKED_KEYS: tuple[str, ...] = (
    "images",
    "K",
    "world_from_camera",
    "start_pose",
    "trajectory",
    "arena",
    "limits",
    "stream_images",
    "stream_t",
)
#: Keys built here from the items' padded fields and tokens.
PADDED_KEYS: tuple[str, ...] = (
    "obstacles",
    "obstacle_mask",
    "vertex_mask",
    "stl_ids",
    "stl_intervals",
    "stl_depth",
    "stl_arity",
    "stl_mask",
)
PAD_ID = 0
#: Batches up to this size are stacked by ``torch.stack`` (its fixed cost is the lowest).
SMALL_STACK_BYTES = 64 * 1024
#: Contiguous tensors of a worker's batch up to this size reach the main process as bytes
#: inside the pickled batch; larger ones through torch's shared memory.
INLINE_MAX_BYTES = 64 * 1024
_INLINE_DTYPES = frozenset(
    {torch.bool, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64}
    | {torch.float16, torch.float32, torch.float64}
)

if TOKEN_VOCAB.get("<pad>") != PAD_ID or PAD_ID in [
    v for k, v in TOKEN_VOCAB.items() if k != "<pad>"
]:
    raise ImportError("schemas.stl.TOKEN_VOCAB must reserve id 0 for '<pad>' alone")


class CollateError(WarehouseSTLError, ValueError):
    """Items that cannot be batched together (different shapes, horizons or missing keys)."""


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


def _stack(key: str, values: Sequence[Any]) -> torch.Tensor:
    """``torch.stack`` that copies with numpy (far faster for large uint8 batches on CPU) and
    keeps the items' memory layout (channels-last images stay channels-last)."""
    tensors = [v if isinstance(v, torch.Tensor) else torch.as_tensor(v) for v in values]
    first = tensors[0]
    shapes = {tuple(t.shape) for t in tensors}
    dtypes = {t.dtype for t in tensors}
    if len(shapes) > 1 or len(dtypes) > 1:
        hint = " (give the dataset image_size and views)" if "images" in key else ""
        raise CollateError(f"cannot stack {key!r}: items have shapes {sorted(shapes)}{hint}")
    if first.device.type != "cpu" or any(t.requires_grad for t in tensors):
        return torch.stack(tensors)
    if first.is_contiguous() and first.nbytes * len(tensors) <= SMALL_STACK_BYTES:
        return torch.stack(tensors)
    order = memory_order(first) if len({t.stride() for t in tensors}) == 1 else None
    if order is None:
        order = list(range(first.ndim))
    physical = (len(tensors), *(first.shape[d] for d in order))
    storage = torch.empty(physical, dtype=first.dtype)
    # ``storage`` holds the items in their own memory order; ``out`` is the logical view.
    out = storage.permute(0, *(1 + order.index(d) for d in range(first.ndim)))
    if first.dtype is torch.bfloat16 or first.is_complex():
        for i, t in enumerate(tensors):
            out[i].copy_(t)
        return out
    dest = out.numpy()
    for i, t in enumerate(tensors):
        dest[i] = t.numpy()
    return out


class _WorkerBatch(dict):
    """A batch collated in a ``DataLoader`` worker, which the main process receives as a
    plain dict.

    torch sends each tensor of a worker's batch through shared memory of its own, whose file
    descriptor is passed over a new socket connection: for the dozen small tensors of a batch
    that costs far more than their bytes, so they travel inside the pickle instead. Measured
    with 2 workers, batches of 8 at 96x144 on 2 CPUs: 13 % more samples/s, 18 % less CPU.
    """

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        inline = {
            k: v.numpy()
            for k, v in self.items()
            if isinstance(v, torch.Tensor)
            and v.device.type == "cpu"
            and not v.requires_grad
            and v.dtype in _INLINE_DTYPES
            and v.is_contiguous()
            and v.nbytes <= INLINE_MAX_BYTES
        }
        rest = {k: v for k, v in self.items() if k not in inline}
        return (_rebuild_batch, (list(self), inline, rest))


def _rebuild_batch(
    keys: list[str], inline: dict[str, np.ndarray], rest: dict[str, Any]
) -> dict[str, Any]:
    return {k: torch.from_numpy(inline[k]) if k in inline else rest[k] for k in keys}


def _pad_obstacles(items: Sequence[Mapping[str, Any]]) -> dict[str, torch.Tensor]:
    batch = len(items)
    parts = [
        (
            np.asarray(it["obstacles"], dtype=np.float32),
            np.asarray(it["obstacle_mask"], dtype=bool),
            np.asarray(it["vertex_mask"], dtype=bool),
        )
        for it in items
    ]
    n_obs = max(o.shape[0] for o, _, _ in parts)
    n_vert = max(o.shape[1] for o, _, _ in parts)
    obstacles = np.zeros((batch, n_obs, n_vert, 2), dtype=np.float32)
    obstacle_mask = np.zeros((batch, n_obs), dtype=bool)
    vertex_mask = np.zeros((batch, n_obs, n_vert), dtype=bool)
    for i, (o, om, vm) in enumerate(parts):
        n, p = o.shape[:2]
        obstacles[i, :n, :p] = o
        obstacle_mask[i, :n] = om
        vertex_mask[i, :n, :p] = vm
    return {
        "obstacles": torch.from_numpy(obstacles),
        "obstacle_mask": torch.from_numpy(obstacle_mask),
        "vertex_mask": torch.from_numpy(vertex_mask),
    }


def _pad_tokens(token_lists: Sequence[Sequence[StlToken]], horizon: int) -> dict[str, torch.Tensor]:
    batch = len(token_lists)
    lengths = np.array([len(t) for t in token_lists], dtype=np.int64)
    length = int(lengths.max(initial=0))
    mask = np.arange(length) < lengths[:, None]
    scale = 1.0 / float(horizon) if horizon > 0 else 0.0
    # All tokens of the batch in one pass, scattered into the padded rows by ``mask``.
    flat = [t for tokens in token_lists for t in tokens]
    ids = np.full((batch, length), PAD_ID, dtype=np.int64)
    intervals = np.zeros((batch, length, 2), dtype=np.float32)
    depth = np.zeros((batch, length), dtype=np.int64)
    arity = np.zeros((batch, length), dtype=np.int64)
    if flat:
        ids[mask] = [token_id(t) for t in flat]
        intervals[mask] = np.array([(t.a, t.b) for t in flat], dtype=np.float64) * scale
        depth[mask] = [t.depth for t in flat]
        arity[mask] = [t.arity for t in flat]
    return {
        "stl_ids": torch.from_numpy(ids),
        "stl_intervals": torch.from_numpy(intervals),
        "stl_depth": torch.from_numpy(depth),
        "stl_arity": torch.from_numpy(arity),
        "stl_mask": torch.from_numpy(mask),
    }


def collate_episodes(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Batch dataset items: stack fixed-size tensors, pad obstacles and STL tokens.

    Raises :class:`CollateError` for an empty batch, items of different horizons or
    unstackable shapes (e.g. images of different sizes without ``image_size``).
    """
    if not items:
        raise CollateError("cannot collate an empty batch")
    keys = list(items[0].keys())
    for it in items[1:]:
        if set(it.keys()) != set(keys):
            raise CollateError(
                f"items have different keys: {sorted(set(keys) ^ set(it.keys()))} differ"
            )
    for needed in ("obstacles", "obstacle_mask", "vertex_mask", "stl_tokens", "horizon"):
        if needed not in items[0]:
            raise CollateError(f"items lack the key {needed!r}")
    horizons = {int(it["horizon"]) for it in items}
    if len(horizons) != 1:
        raise CollateError(f"items have different horizons {sorted(horizons)}")
    horizon = horizons.pop()

    batch: dict[str, Any] = {}
    for key in keys:
        if key in PADDED_KEYS or key == "horizon":
            continue
        values = [it[key] for it in items]
        if key in STACKED_KEYS or isinstance(values[0], torch.Tensor):
            batch[key] = _stack(key, values)
        else:
            batch[key] = values
    batch.update(_pad_obstacles(items))
    batch.update(_pad_tokens([it["stl_tokens"] for it in items], horizon))
    batch["horizon"] = horizon
    return _WorkerBatch(batch) if get_worker_info() is not None else batch
