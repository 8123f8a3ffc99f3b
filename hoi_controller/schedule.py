"""The shuffle schedule of the loader's workers, on indices only: which shards each worker reads
(:func:`assign_shards`) and the order its examples leave its shuffle buffer (:class:`Schedule`).

Both are functions of their seeds and the shards' example counts, never of the arrays, so a
resumed loader replays them on the shards' run tables alone (see "Resuming" in
:mod:`hoi_controller.data`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np


def assign_shards(weights: Sequence[float], workers: int, seed: int, epoch: int) -> list[list[int]]:
    """Shards (indices into ``weights``) of each of ``workers`` global workers, in reading order.

    Shards go in a ``(seed, epoch)`` permutation, each to the worker with the least weight so
    far (ties: lowest worker): every shard exactly once, loads within one shard of each other.
    """
    order = np.random.default_rng([seed, epoch, 1]).permutation(len(weights))
    load = np.zeros(workers)
    out: list[list[int]] = [[] for _ in range(workers)]
    for shard in order:
        worker = int(np.argmin(load))
        out[worker].append(int(shard))
        load[worker] += weights[shard]
    return out


class Schedule:
    """One worker's shuffle-buffer schedule over its shards, on example ids only.

    Shard ``k`` enters when the buffer holds fewer than ``buffer_size`` examples: ``enter(k)``
    returns its example count ``n`` and its examples get ids ``base[k] .. base[k] + n - 1``.
    Each batch draws ``batch_size`` ids uniformly without replacement from the buffer. The
    schedule depends only on ``rng`` and the counts, so it can be replayed without reading arrays.
    """

    def __init__(self, num_shards: int, enter: Callable[[int], int], buffer_size: int, batch_size: int,
                 drop_last: bool, rng: np.random.Generator) -> None:
        self.enter, self.buffer_size, self.batch_size, self.drop_last, self.rng = (
            enter, buffer_size, batch_size, drop_last, rng)
        self.bases = np.zeros(num_shards, np.int64)
        self.left = np.zeros(num_shards, np.int64)  # examples of each shard not yet drawn
        self.entered = 0
        self.total = 0
        self.buffer = np.zeros(0, np.int64)

    def shard_of(self, ids: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.bases[:self.entered], ids, side="right") - 1

    def next(self) -> np.ndarray | None:
        """Sorted ids of the next batch, or None at the end of the epoch."""
        while self.buffer.size < self.buffer_size and self.entered < self.bases.size:
            count = self.enter(self.entered)
            self.bases[self.entered], self.left[self.entered] = self.total, count
            self.buffer = np.concatenate([self.buffer, np.arange(self.total, self.total + count)])
            self.total += count
            self.entered += 1
        size = min(self.batch_size, self.buffer.size)
        if size == 0 or (self.drop_last and size < self.batch_size):
            return None
        take = self.rng.choice(self.buffer.size, size=size, replace=False)
        ids = np.sort(self.buffer[take])
        self.buffer = np.delete(self.buffer, take)
        self.left -= np.bincount(self.shard_of(ids), minlength=self.left.size)
        return ids

    def live(self) -> np.ndarray:
        """Entered shards with examples still in the buffer."""
        return np.flatnonzero(self.left[:self.entered] > 0)

    def drop(self, k: int) -> None:
        """Remove shard ``k``'s examples from the buffer."""
        self.buffer = self.buffer[self.shard_of(self.buffer) != k]
        self.left[k] = 0
