"""Batch assembly: what an example holds (:class:`ExampleSpec`, goals and masks) and the gather of
a batch's examples from in-memory shard arrays into one byte buffer (:func:`gather_examples`;
the keys, shapes and dtypes of a batch are the table in :mod:`hoi_controller.data`).

All tensors of a batch are views of one buffer, laid out by :func:`batch_layout`; the buffer
comes from an ``allocate(layout)`` callable, so that a DataLoader worker can fill a shared-memory
block it reuses (:mod:`hoi_controller.data`) instead of a fresh allocation per batch.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import get_worker_info

from mob_builder.canonical.occupancy import PackedVolumes
from mob_builder.store.window_reader import GOAL_PARTS, WINDOW_ARRAYS, ShardData, ShardIndex

#: arrays gathered at every step of an example
STEP_ARRAYS = ("x", "h", "y", "occupancy", "frame", "frame_index")
TORCH_DTYPES = {np.dtype(n): t for n, t in ((np.float32, torch.float32), (np.float64, torch.float64),
                                             (np.uint8, torch.uint8), (np.int32, torch.int32),
                                             (np.int64, torch.int64), (bool, torch.bool))}
#: name -> (shape, dtype) of every array of a batch's buffer
Layout = dict[str, tuple[tuple[int, ...], np.dtype]]
Allocate = Callable[[Layout], tuple[dict[str, np.ndarray], dict[str, torch.Tensor]]]
ALIGN = 64  # bytes: each array of a buffer starts on a cache line


@dataclass(frozen=True)
class ExampleSpec:
    """What one example holds: ``rollout`` K (K + 1 steps), the goal horizon (steps) and masking."""

    rollout: int = 4
    goal_horizon: int = 30
    goal_keep_prob: float = 0.5
    goal_drop_all_prob: float = 0.2

    def __post_init__(self) -> None:
        if self.rollout < 0 or self.goal_horizon < 1:
            raise ValueError(f"need rollout >= 0 and goal_horizon >= 1, got {self.rollout}, {self.goal_horizon}")
        for p in (self.goal_keep_prob, self.goal_drop_all_prob):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"goal probabilities must be in [0, 1], got {p}")

    def goals(self, last: np.ndarray, run_end: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Goal offsets ``[B]`` (steps after window ``last``, at most ``run_end``) and masks ``[B, 5]``."""
        room = np.minimum(run_end - last, self.goal_horizon)
        offset = np.where(room > 0, 1 + np.floor(rng.random(last.size) * room).astype(np.int64), 0)
        mask = rng.random((last.size, GOAL_PARTS)) < self.goal_keep_prob
        mask[rng.random(last.size) < self.goal_drop_all_prob] = False
        return offset, mask


def _segments(keys: np.ndarray) -> list[tuple[int, int, int]]:
    """``(key, start, stop)`` of each run of equal values of a sorted ``keys`` array."""
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(keys)) + 1, [keys.size]])
    return [(int(keys[a]), int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def _allocate(layout: Mapping[str, tuple[tuple[int, ...], np.dtype]]) -> tuple[dict[str, np.ndarray],
                                                                               dict[str, torch.Tensor]]:
    """Every array of ``layout`` (name -> shape, dtype) in one 64-byte-aligned byte buffer: numpy views
    to fill and torch views of the buffer's single storage. A DataLoader worker then passes one
    file descriptor per batch instead of one per tensor (about ten times less transfer overhead);
    in a worker the buffer is allocated in shared memory, so sending it copies nothing."""
    sizes = {name: int(np.prod(shape)) * np.dtype(dtype).itemsize for name, (shape, dtype) in layout.items()}
    starts = np.cumsum([0] + [-(-n // 64) * 64 for n in sizes.values()])
    storage = torch.empty(int(starts[-1]), dtype=torch.uint8)
    if get_worker_info() is not None:
        storage.share_memory_()
    buffer = storage.numpy()
    arrays, tensors = {}, {}
    for (name, (shape, dtype)), lo in zip(layout.items(), starts):
        hi = int(lo) + sizes[name]
        arrays[name] = buffer[lo:hi].view(dtype).reshape(shape)
        tensors[name] = storage[lo:hi].view(TORCH_DTYPES[np.dtype(dtype)]).view(shape)
    return arrays, tensors


def gather_examples(shards: Mapping[int, tuple[ShardIndex, ShardData]], keys: np.ndarray, local: np.ndarray,
                    spec: ExampleSpec, rng: np.random.Generator) -> dict:
    """The batch (module table) of examples ``local[b]`` of shards ``keys[b]`` (``keys`` sorted):
    one vectorised ``np.take`` per array and shard into a single buffer; goals and masks from ``rng``."""
    size, steps = keys.size, spec.rollout + 1
    segments = _segments(keys)
    start, run_end, sequence = (np.empty(size, np.int64) for _ in range(3))
    for key, a, b in segments:
        start[a:b] = shards[key][0].start[local[a:b]]
        run_end[a:b] = shards[key][0].run_end[local[a:b]]
        sequence[a:b] = shards[key][1].windows["sequence"][start[a:b]]
    goal_offset, goal_mask = spec.goals(start + spec.rollout, run_end, rng)
    rows = start[:, None] + np.arange(steps)  # [B, K+1] windows of each example
    goal = start + spec.rollout + goal_offset  # [B] window of each goal
    volumes, volume_index = _batch_volumes(shards, keys, sequence)
    layout = {name: ((size, steps) + WINDOW_ARRAYS[name][0], WINDOW_ARRAYS[name][1]) for name in STEP_ARRAYS}
    layout.update(goal_world=((size, GOAL_PARTS, 3), np.float32), goal_mask=((size, GOAL_PARTS), bool),
                  goal_offset=((size,), np.int64), goal_frame_index=((size,), np.int32))
    layout.update({name: ((size,), np.int64) for name in ("store", "shard", "sequence", "window", "volume_index")})
    layout.update(mirrored=((size,), bool), volume_bits=((sum(v[1] for v in volumes),), np.uint8),
                  volume_offsets=((len(volumes),), np.int64), volume_shapes=((len(volumes), 3), np.int64),
                  volume_origins=((len(volumes), 3), np.float64), volume_units=((len(volumes),), np.float64))
    out, batch = _allocate(layout)
    for key, a, b in segments:
        index, data = shards[key]
        for name in STEP_ARRAYS:
            np.take(data.windows[name], rows[a:b], axis=0, out=out[name][a:b], mode="clip")
        np.take(data.windows["goal_world"], goal[a:b], axis=0, out=out["goal_world"][a:b], mode="clip")
        out["goal_frame_index"][a:b] = data.windows["frame_index"][goal[a:b]]
        out["mirrored"][a:b] = data.windows["mirrored"][start[a:b]]
        out["store"][a:b], out["shard"][a:b] = index.ref.store, index.ref.shard
    out["sequence"][:], out["window"][:], out["volume_index"][:] = sequence, start, volume_index
    out["goal_offset"][:], out["goal_mask"][:] = goal_offset, goal_mask
    offset = 0
    for v, (bits, count, shape, origin, unit) in enumerate(volumes):
        out["volume_bits"][offset:offset + count] = bits
        out["volume_offsets"][v], out["volume_shapes"][v], out["volume_origins"][v], out["volume_units"][v] = (
            offset, shape, origin, unit)
        offset += count
    fields = ("volume_bits", "volume_offsets", "volume_shapes", "volume_origins", "volume_units")
    batch["volumes"] = PackedVolumes(*(batch.pop(name) for name in fields))
    return batch


def _batch_volumes(shards: Mapping[int, tuple[ShardIndex, ShardData]], keys: np.ndarray,
                   sequence: np.ndarray) -> tuple[list[tuple], np.ndarray]:
    """The distinct scene volumes of a batch, each ``(bits, bytes, shape, origin, unit)`` (views of the
    shards' arrays), and ``volume_index [B]``: which of them each example stands in."""
    _, first, inverse = np.unique((keys.astype(np.int64) << 32) | sequence, return_index=True, return_inverse=True)
    volumes = []
    for b in first:
        data, row = shards[int(keys[b])][1], int(sequence[b])
        lo, count = int(data.volumes["occ_offset"][row]), int(data.volumes["occ_nbytes"][row])
        volumes.append((data.bits[lo:lo + count], count, data.volumes["occ_shape"][row],
                        data.volumes["occ_origin"][row], data.volumes["occ_unit"][row]))
    return volumes, inverse.reshape(-1)
