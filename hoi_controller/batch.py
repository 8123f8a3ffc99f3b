"""Batch assembly: what an example holds (:class:`ExampleSpec`, goals and masks) and the gather of
a batch's examples from in-memory shard arrays into one byte buffer (:func:`gather_examples`;
the keys, shapes and dtypes of a batch are the table in :mod:`hoi_controller.data`).

All tensors of a batch are views of one buffer, laid out by :func:`batch_layout`; the buffer
comes from an ``allocate(layout)`` callable, so that a DataLoader worker can fill a shared-memory
block it reuses (:mod:`hoi_controller.data`) instead of a fresh allocation per batch.
"""

from __future__ import annotations

import itertools
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import get_worker_info

from hoi_controller.config import TrainConfig
from mob_builder.canonical.features import GOAL_PARTS
from mob_builder.canonical.volumes import SceneVolumes
from mob_builder.store.window_reader import WINDOW_ARRAYS, ShardData, ShardIndex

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
    """What one example holds: ``rollout`` K (K + 1 steps), the goal horizon (steps) and masking.
    Defaults are the training config's (:class:`~hoi_controller.config.TrainConfig`), stated once there."""

    rollout: int = TrainConfig.rollout_steps
    goal_horizon: int = TrainConfig.goal_horizon
    goal_keep_prob: float = TrainConfig.goal_keep_prob
    goal_drop_all_prob: float = TrainConfig.goal_drop_all_prob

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


def _offsets(layout: Layout) -> list[tuple[str, tuple[int, ...], np.dtype, int, int]]:
    """``(name, shape, dtype, lo, hi)`` of every array of ``layout`` in one buffer, each starting on
    an :data:`ALIGN`-byte boundary; the last ``hi`` rounded up is the buffer's size."""
    out, lo = [], 0
    for name, (shape, dtype) in layout.items():
        hi = lo + int(np.prod(shape)) * np.dtype(dtype).itemsize
        out.append((name, tuple(shape), np.dtype(dtype), lo, hi))
        lo = -(-hi // ALIGN) * ALIGN
    return out


def layout_bytes(layout: Layout) -> int:
    """Bytes of the buffer that holds every array of ``layout``."""
    spans = _offsets(layout)
    return -(-spans[-1][4] // ALIGN) * ALIGN if spans else 0


def buffer_views(storage: torch.Tensor, layout: Layout) -> tuple[dict[str, np.ndarray], dict[str, torch.Tensor]]:
    """numpy views (to fill) and torch views of every array of ``layout`` in the uint8 tensor
    ``storage`` (at least :func:`layout_bytes` long)."""
    buffer = storage.numpy()
    arrays, tensors = {}, {}
    for name, shape, dtype, lo, hi in _offsets(layout):
        arrays[name] = buffer[lo:hi].view(dtype).reshape(shape)
        tensors[name] = storage[lo:hi].view(TORCH_DTYPES[dtype]).view(shape)
    return arrays, tensors


def allocate_buffer(layout: Layout) -> tuple[dict[str, np.ndarray], dict[str, torch.Tensor]]:
    """Every array of ``layout`` in one fresh byte buffer (:func:`buffer_views`). A DataLoader worker
    then passes one file descriptor per batch instead of one per tensor (about ten times less
    transfer overhead); in a worker the buffer is allocated in shared memory, so sending it
    copies nothing (but each batch maps a new segment in both processes)."""
    storage = torch.empty(layout_bytes(layout), dtype=torch.uint8)
    if get_worker_info() is not None:
        storage.share_memory_()
    return buffer_views(storage, layout)


def as_batch(tensors: dict[str, torch.Tensor]) -> dict:
    """The batch (module table of :mod:`hoi_controller.data`) from a buffer's tensors: the volume
    arrays become one :class:`~mob_builder.canonical.volumes.SceneVolumes`."""
    batch = dict(tensors)
    batch["volumes"] = SceneVolumes(*(batch.pop(name) for name in VOLUME_FIELDS))
    return batch


VOLUME_FIELDS = ("volume_bits", "volume_offsets", "volume_shapes", "volume_origins", "volume_units")


def gather_examples(shards: Mapping[int, tuple[ShardIndex, ShardData]], keys: np.ndarray, local: np.ndarray,
                    spec: ExampleSpec, rng: np.random.Generator, allocate: Allocate = allocate_buffer) -> dict:
    """The batch (module table) of examples ``local[b]`` of shards ``keys[b]`` (``keys`` sorted):
    one vectorised ``np.take`` per array and shard into a single buffer from ``allocate(layout)``;
    goals and masks from ``rng``."""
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
                  goal_offset=((size,), np.int64), goal_frame_index=((size,), np.int32),
                  foot_rest=((size, 4), np.float32), soft_contacts=((size,), bool))
    layout.update({name: ((size,), np.int64) for name in ("store", "shard", "sequence", "window", "volume_index")})
    layout.update(mirrored=((size,), bool), volume_bits=((sum(v[1] for v in volumes),), np.uint8),
                  volume_offsets=((len(volumes),), np.int64), volume_shapes=((len(volumes), 3), np.int64),
                  volume_origins=((len(volumes), 3), np.float64), volume_units=((len(volumes),), np.float64))
    out, tensors = allocate(layout)
    for key, a, b in segments:
        index, data = shards[key]
        for name in STEP_ARRAYS:
            np.take(data.windows[name], rows[a:b], axis=0, out=out[name][a:b], mode="clip")
        np.take(data.windows["goal_world"], goal[a:b], axis=0, out=out["goal_world"][a:b], mode="clip")
        out["goal_frame_index"][a:b] = data.windows["frame_index"][goal[a:b]]
        out["mirrored"][a:b] = data.windows["mirrored"][start[a:b]]
        out["store"][a:b], out["shard"][a:b] = index.ref.store, index.ref.shard
        out["foot_rest"][a:b] = data.volumes["foot_rest_height"][sequence[a:b]]
        out["soft_contacts"][a:b] = index.soft_contacts
    out["sequence"][:], out["window"][:], out["volume_index"][:] = sequence, start, volume_index
    out["goal_offset"][:], out["goal_mask"][:] = goal_offset, goal_mask
    offset = 0
    for v, (bits, count, shape, origin, unit) in enumerate(volumes):
        out["volume_bits"][offset:offset + count] = bits
        out["volume_offsets"][v], out["volume_shapes"][v], out["volume_origins"][v], out["volume_units"][v] = (
            offset, shape, origin, unit)
        offset += count
    return as_batch(tensors)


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


# -- reused shared-memory blocks (DataLoader workers -> main process) ------------------------------

#: blocks per worker: the batches a worker may have queued (DataLoader prefetch_factor, 2), the one
#: the training step holds, and one spare
RING_SLOTS = 4


class RingWriter:
    """A DataLoader worker's ring of reusable shared-memory batch blocks (:meth:`allocate` for
    :func:`gather_examples`, then :meth:`pack` for what crosses to the main process).

    ``busy [slots]`` int32 in shared memory, made by the main process: 1 while the main process
    may still read a block (set here before filling it), 0 once every tensor of the batch it
    holds is gone (:class:`RingReader`). A block is filled only while its flag is 0, so a tensor
    the training loop keeps is never overwritten. When every block is busy (the loop keeps
    batches) the batch gets a fresh buffer, as :func:`allocate_buffer` does. A block is made on
    first use, large enough for that batch plus a quarter (a later, larger batch makes it anew),
    and sent to the main process once; later batches in it send only ``(slot, layout)``.
    """

    def __init__(self, busy: torch.Tensor) -> None:
        self.busy = busy
        self.blocks: list[torch.Tensor | None] = [None] * busy.numel()
        self.sent = [False] * busy.numel()
        self.next = 0
        self.last: tuple[int, Layout] | None = None

    def allocate(self, layout: Layout) -> tuple[dict[str, np.ndarray], dict[str, torch.Tensor]]:
        slots = len(self.blocks)
        free = [s % slots for s in range(self.next, self.next + slots) if int(self.busy[s % slots]) == 0]
        if not free:
            self.last = None
            return allocate_buffer(layout)
        slot, need = free[0], layout_bytes(layout)
        if self.blocks[slot] is None or self.blocks[slot].numel() < need:
            self.blocks[slot] = torch.empty(need + need // 4, dtype=torch.uint8).share_memory_()
            self.sent[slot] = False
        self.busy[slot] = 1
        self.next, self.last = slot + 1, (slot, layout)
        return buffer_views(self.blocks[slot], layout)

    def pack(self, batch: dict) -> dict:
        """What to send for ``batch``, the last one :meth:`allocate` laid out: its non-tensor items and
        ``ring_block = (slot, layout, block or None)``; a batch in a fresh buffer goes as it is."""
        if self.last is None:
            return batch
        (slot, layout), self.last = self.last, None
        message = {k: v for k, v in batch.items() if not isinstance(v, (torch.Tensor, SceneVolumes))}
        message["ring_block"] = (slot, layout, None if self.sent[slot] else self.blocks[slot])
        self.sent[slot] = True
        return message


def _release(busy: torch.Tensor, worker: int, slot: int) -> None:
    busy[worker, slot] = 0


class RingReader:
    """The main process's side of the workers' :class:`RingWriter` rings: ``busy [workers, slots]``
    (shared memory, handed to the workers before they start) and the blocks received so far.

    :meth:`unpack` turns a worker's message back into the batch, its tensors views of the
    worker's block (no copy). The block is handed back (its flag cleared) when the last tensor
    of that batch is garbage-collected: keeping any one tensor keeps its block, as keeping a
    tensor of a freshly allocated batch keeps that batch's memory. ``counts``: batches that came
    in a reused block, in a new block, or in a fresh buffer (the ring was full).
    """

    def __init__(self, workers: int, slots: int = RING_SLOTS) -> None:
        self.busy = torch.zeros((workers, slots), dtype=torch.int32).share_memory_()
        self.blocks: dict[tuple[int, int], np.ndarray] = {}
        self.counts = {"reused": 0, "new": 0, "fresh": 0}

    def unpack(self, message: dict) -> dict:
        if "ring_block" not in message:
            self.counts["fresh"] += 1
            return message
        batch = dict(message)
        slot, layout, block = batch.pop("ring_block")
        worker = int(batch["worker"])
        if block is not None:
            self.blocks[worker, slot] = block.numpy()
        self.counts["new" if block is not None else "reused"] += 1
        # a per-batch owner of the block's memory: every view below refers to it (numpy stops
        # collapsing a view's base at an array over a foreign buffer), so it dies with the batch
        owner = np.frombuffer(memoryview(self.blocks[worker, slot]), np.uint8)
        weakref.finalize(owner, _release, self.busy, worker, slot)
        tensors = {name: torch.from_numpy(owner[lo:hi].view(dtype).reshape(shape))
                   for name, shape, dtype, lo, hi in _offsets(layout)}
        batch.update(as_batch(tensors))
        return batch
