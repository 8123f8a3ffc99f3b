"""Streaming training batches over the windows of one or many MOB stores (:class:`WindowDataset`).

An **example** is ``K + 1`` consecutive controller steps (10 FPS) of one run (one sequence at
one phase offset, see :mod:`mob_builder.canonical.windows`), ``K = rollout`` (4: the paper's 4-step
scheduled-sampling rollouts), plus a **goal** taken from a later step of the same run. Every
``K + 1`` consecutive windows of a run start one example ("run-start"). The dataset yields whole
batches, dicts of tensors (``B`` examples; window arrays keep their stored dtypes):

====================  ==============  ====================================================================
key                   shape           meaning
====================  ==============  ====================================================================
``x``                 [B, K+1, 269]   pose state of each step (canonical frame of that step), float32
``h``                 [B, K+1, 37]    history of each step, float32
``y``                 [B, K+1, 284]   prediction target of each step, float32
``occupancy``         [B, K+1, 1954]  canonical occupancy of each step, 25^3 bits packed, uint8
``frame``             [B, K+1, 4]     canonical frame: origin x, y (m, world), heading (rad), root z (m)
``frame_index``       [B, K+1]        30 FPS frame of each step within its sequence, int32
``goal_world``        [B, 5, 3]       world positions (m, z up) of root, wrists, feet at the goal step
``goal_mask``         [B, 5]          True where that goal part is given, False where masked, bool
``goal_offset``       [B]             steps from the example's last step to the goal step, int64
``goal_frame_index``  [B]             30 FPS frame of the goal step, int32
``store``             [B]             index of the store in ``stores``, int64
``shard``             [B]             index of the shard in its store's ``mob_index``, int64
``sequence``          [B]             row of the sequence in its shard's ``sequence/*``, int64
``window``            [B]             row of the first step in its shard's ``windows/*``, int64
``mirrored``          [B]             mirrored copy, bool
``volumes``           PackedVolumes   scene volumes (store bits, packed) of the batch's sequences, each once
``volume_index``      [B]             which volume of ``volumes`` each example stands in, int64
``worker``            int             loader worker that made the batch (bookkeeping for resuming)
``batch_index``       int             number of the batch within that worker's epoch
``skipped_shards``    tuple[str]      ``"<store>/<shard>"`` of shards this worker skipped (unreadable, non-finite)
====================  ==============  ====================================================================

All tensors of a batch are views of one byte buffer, so a DataLoader worker sends a batch as
one shared-memory segment (keeping any one tensor keeps the whole batch's memory).

The goal step is drawn uniformly from those of the ``1 .. goal_horizon`` steps after the last
step (30 steps = 3 s) that the run has (the range is clipped to the run's last window, so no
probability piles up on it); an example ending on its run's last window takes that window
(offset 0). Goal targets of step ``i`` are ``mob_builder.canonical.features.goal_targets(goal_world,
frame[:, i])``. Goal masking follows the paper:
each part is kept with ``goal_keep_prob`` (0.5) and all parts are masked with
``goal_drop_all_prob`` (0.2).

Streaming. Shards are dealt to the ``world_size * num_workers`` loader workers without overlap
(a seeded permutation per epoch, each shard to the worker with the fewest windows so far). A
worker reads each of its shards' arrays whole, once, when the shard enters its shuffle buffer;
shards enter while the buffer holds fewer than ``buffer_size`` examples, and each batch draws
``batch_size`` examples uniformly from the buffer, so a batch mixes several shards. Gathers are
vectorised numpy over in-memory arrays; a shard's arrays are dropped once all its examples are
out. An epoch ends when every assigned run-start has been yielded once (the last batch of each
worker may be partial; ``drop_last`` drops it); ``set_epoch(e)`` reshuffles. The batch sequence is
a function of ``(seed, epoch)``, the stores, the parameters, ``world_size`` and the number of
loader workers, so runs repeat exactly.

Resuming. Iterate with :class:`WindowLoader` (a ``DataLoader(dataset, batch_size=None,
num_workers=N)`` that records what the training loop consumed) or over the dataset itself
(in-process); a plain DataLoader with workers streams the same batches but cannot record them. ``state_dict()`` is a small dict (epoch, seed, batches consumed per worker...);
after ``load_state_dict(state)`` the next iteration replays the shuffle schedule on indices only
(reading each shard's small run table, never its arrays) and continues with the next batch that
the interrupted run would have yielded, in the same order. Iterating again after a break also
continues where it stopped; a finished epoch moves on to the next. Each DDP rank keeps its own
state. ``persistent_workers`` is not supported (workers must see ``set_epoch`` and the state).
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zarr
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from mob_builder.canonical.occupancy import PACKED_BYTES, PackedVolumes
from mob_builder.conventions import GOAL_JOINTS
from mob_builder.errors import StoreError
from mob_builder.canonical.features import FEATURE_LAYOUT_VERSION
from mob_builder.store.reader import MobStore
from mob_builder.store.schema import (
    OCCUPANCY_BITS,
    OCCUPANCY_GROUP,
    SEQUENCE_GROUP,
    SHARDS_GROUP,
)
from mob_builder.store.windows import (
    ATTR_WINDOWS,
    FEATURE_WIDTHS,
    ROOT_STATS_ATTR,
    WINDOWS_GROUP,
    stats_group,
    windows_group,
)

log = logging.getLogger(__name__)

GOAL_PARTS = len(GOAL_JOINTS)  # root, left wrist, right wrist, left foot, right foot
SPLITS = {"train": 0, "test": 1}  # values of windows/split; "all" takes both
STATE_VERSION = 1

#: windows arrays the loader reads: name -> (trailing shape, dtype)
WINDOW_ARRAYS: dict[str, tuple[tuple[int, ...], np.dtype]] = {
    "x": ((FEATURE_WIDTHS["x"],), np.dtype(np.float32)),
    "h": ((FEATURE_WIDTHS["h"],), np.dtype(np.float32)),
    "y": ((FEATURE_WIDTHS["y"],), np.dtype(np.float32)),
    "occupancy": ((PACKED_BYTES,), np.dtype(np.uint8)),
    "frame": ((4,), np.dtype(np.float32)),
    "frame_index": ((), np.dtype(np.int32)),
    "goal_world": ((GOAL_PARTS, 3), np.dtype(np.float32)),
    "sequence": ((), np.dtype(np.int32)),
    "mirrored": ((), np.dtype(bool)),
    "split": ((), np.dtype(np.uint8)),
}
#: float arrays checked for NaN/inf as a shard is read (a non-finite input makes every loss of its batch NaN)
FINITE_ARRAYS = ("x", "h", "y", "frame", "goal_world")
#: arrays gathered at every step of an example
STEP_ARRAYS = ("x", "h", "y", "occupancy", "frame", "frame_index")
#: arrays read whole when a shard enters a buffer (split is only needed by the index)
DATA_ARRAYS = tuple(name for name in WINDOW_ARRAYS if name != "split")
RUN_ARRAYS = ("run_offset", "run_length")
VOLUME_COLUMNS = ("occ_offset", "occ_nbytes", "occ_shape", "occ_origin", "occ_unit")
TORCH_DTYPES = {np.dtype(n): t for n, t in ((np.float32, torch.float32), (np.float64, torch.float64),
                                             (np.uint8, torch.uint8), (np.int32, torch.int32),
                                             (np.int64, torch.int64), (bool, torch.bool))}


@dataclass(frozen=True)
class ShardRef:
    """A shard of one of the dataset's stores: store index, shard index in its ``mob_index``, name,
    and the name of its windows group as its index entry gives it."""

    store: int
    shard: int
    name: str
    group: str = WINDOWS_GROUP

    @property
    def label(self) -> str:
        return f"{self.store}/{self.name}"


@dataclass
class ShardIndex:
    """A shard's examples, index only: ``start [n]`` first window and ``run_end [n]`` last window
    of the example's run (rows of ``windows/*``, int64); ``arrays`` the opened zarr arrays."""

    ref: ShardRef
    start: np.ndarray
    run_end: np.ndarray
    arrays: dict[str, zarr.Array]

    @property
    def count(self) -> int:
        return int(self.start.size)


@dataclass
class ShardData:
    """A shard's arrays in memory: ``windows`` (:data:`DATA_ARRAYS`, ``[W, ...]``), the packed scene
    volumes ``bits [M]`` uint8 and the sequence columns locating each volume (:data:`VOLUME_COLUMNS`)."""

    windows: dict[str, np.ndarray]
    bits: np.ndarray
    volumes: dict[str, np.ndarray]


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


def _paths(stores) -> list[str]:
    return [str(s) for s in ([stores] if isinstance(stores, (str, Path)) else stores)]


_READERS: tuple[int, ThreadPoolExecutor] | None = None


def _reader_threads() -> ThreadPoolExecutor:
    """This process's reader threads (zarr's sync calls block; threads let one shard's reads overlap)."""
    global _READERS
    if _READERS is None or _READERS[0] != os.getpid():  # a forked DataLoader worker starts its own
        _READERS = (os.getpid(), ThreadPoolExecutor(max_workers=8, thread_name_prefix="mob-read"))
    return _READERS[1]


def _read(array: zarr.Array, where: str, name: str) -> np.ndarray:
    try:
        return np.asarray(array[...])
    except Exception as exc:  # any codec/IO failure of a stored array
        raise StoreError(f"{where}: cannot read {name} ({type(exc).__name__}: {exc})") from exc


def _check_finite(where: str, name: str, values: np.ndarray) -> None:
    """StoreError naming ``name`` (and how many of its rows, the first of them) unless every value is finite.

    min and max propagate NaN and expose +-inf, so the common (finite) case costs two reductions
    and no temporary array; the rows are located only for the message.
    """
    if values.size == 0 or (np.isfinite(values.min()) and np.isfinite(values.max())):
        return
    bad = ~np.isfinite(values.reshape(values.shape[0], -1)).all(axis=1)
    rows = np.flatnonzero(bad)
    raise StoreError(f"{where}: {name} holds non-finite values (NaN or inf) in {rows.size} of its "
                     f"{values.shape[0]} rows, first row {int(rows[0])}")


def _read_all(arrays: Mapping[str, zarr.Array], where: str, prefix: str) -> dict[str, np.ndarray]:
    """Whole-array reads of ``arrays``, concurrently; :class:`StoreError` naming the first that fails."""
    names = list(arrays)
    values = _reader_threads().map(lambda name: _read(arrays[name], where, prefix + name), names)
    return dict(zip(names, values))


class ShardReader:
    """Reads shards of ``stores`` in one process; opens each store once, on first use."""

    def __init__(self, stores: Sequence[str], storage_options: dict | None = None) -> None:
        self.stores = list(stores)
        self.storage_options = storage_options
        self._roots: dict[int, zarr.Group] = {}

    def where(self, ref: ShardRef) -> str:
        return f"{self.stores[ref.store]}: shard {ref.name!r}"

    def _root(self, store: int) -> zarr.Group:
        if store not in self._roots:
            kwargs = {"storage_options": self.storage_options} if self.storage_options else {}
            self._roots[store] = zarr.open_group(self.stores[store], mode="r", zarr_format=3, **kwargs)
        return self._roots[store]

    def _node(self, ref: ShardRef, container, key: str, shown: str, missing: str | None = None):
        """``container[key]``, with a StoreError naming the shard and ``shown`` when it is unreadable,
        or ``missing`` (default: "``shown`` missing") when it is absent."""
        try:
            return container[key]
        except KeyError:
            if not self._on_disk(ref):
                missing = ("listed in the store index but missing on disk: the store is damaged; "
                           "`mob-builder repair` drops such entries")
            raise StoreError(f"{self.where(ref)}: {missing or shown + ' missing'}") from None
        except Exception as exc:
            raise StoreError(f"{self.where(ref)}: {shown} unreadable ({type(exc).__name__}: {exc})") from exc

    def _on_disk(self, ref: ShardRef) -> bool:
        """Whether the shard's own group exists (asked only once something inside it is missing, to tell
        a damaged store, whose index lists a deleted shard, from a shard that lacks one part)."""
        try:
            self._root(ref.store)[f"{SHARDS_GROUP}/{ref.name}"]
        except KeyError:
            return False
        except Exception:  # present but unreadable: the caller's own message says what is missing
            return True
        return True

    def _group(self, ref: ShardRef, path: str) -> zarr.Group:
        hint = " (run mob-builder windows)" if path == ref.group else ""
        group = self._node(ref, self._root(ref.store), f"{SHARDS_GROUP}/{ref.name}/{path}", path,
                           missing=f"{path} group missing{hint}")
        if not isinstance(group, zarr.Group):
            raise StoreError(f"{self.where(ref)}: {path} is not a group")
        return group

    def _array(self, group: zarr.Group, ref: ShardRef, name: str, shape: tuple, dtype) -> zarr.Array:
        array = self._node(ref, group, name, f"{ref.group}/{name}")
        if not isinstance(array, zarr.Array) or array.shape != shape or np.dtype(array.dtype) != np.dtype(dtype):
            found = (array.shape, array.dtype) if isinstance(array, zarr.Array) else "a group"
            raise StoreError(f"{self.where(ref)}: {ref.group}/{name} is {found}, expected {shape} {np.dtype(dtype)}")
        return array

    def _stored(self, ref: ShardRef, name: str) -> zarr.Array:
        """Array ``name`` of the shard (outside ``windows/``): sequence columns, occupancy bits."""
        array = self._node(ref, self._root(ref.store), f"{SHARDS_GROUP}/{ref.name}/{name}", name)
        if not isinstance(array, zarr.Array):
            raise StoreError(f"{self.where(ref)}: {name} is not an array")
        return array

    def index(self, ref: ShardRef, rollout: int, split: str) -> ShardIndex:
        """Check the shard's windows (attributes, every array's shape and dtype: metadata only), read
        its run table and split column, and list the examples of ``split`` ('train', 'test', 'all')."""
        group = self._group(ref, ref.group)
        attrs = group.attrs.get(ATTR_WINDOWS) or {}
        if not attrs.get("complete"):
            raise StoreError(f"{self.where(ref)}: windows group incomplete (rerun mob-builder windows)")
        if attrs.get("feature_layout_version") != FEATURE_LAYOUT_VERSION:
            raise StoreError(f"{self.where(ref)}: windows have feature layout version "
                             f"{attrs.get('feature_layout_version')}, this loader reads {FEATURE_LAYOUT_VERSION}")
        count = int(attrs.get("windows", -1))
        runs = int(attrs.get("runs", -1))
        expected = {name: ((count,) + tail, dtype) for name, (tail, dtype) in WINDOW_ARRAYS.items()}
        expected.update({name: ((runs,), np.dtype(np.int64)) for name in RUN_ARRAYS})
        opened = _reader_threads().map(lambda name: self._array(group, ref, name, *expected[name]), expected)
        arrays = dict(zip(expected, opened))
        table = _read_all({n: arrays[n] for n in RUN_ARRAYS + ("split",)}, self.where(ref), f"{ref.group}/")
        offset, length = table["run_offset"], table["run_length"]
        if runs and (offset.min() < 0 or length.min() < 1 or (offset + length).max() > count):
            raise StoreError(f"{self.where(ref)}: run table points outside its {count} windows")
        keep = length > rollout
        if split != "all":
            keep &= table["split"][offset] == SPLITS[split]
        per_run = length[keep] - rollout  # run-starts of each kept run
        first = np.repeat(offset[keep], per_run)
        within = np.arange(per_run.sum()) - np.repeat(np.cumsum(per_run) - per_run, per_run)
        return ShardIndex(ref, first + within, np.repeat(offset[keep] + length[keep] - 1, per_run), arrays)

    def load(self, index: ShardIndex) -> ShardData:
        """Read the shard's window arrays, volume columns and occupancy bits, each with one whole-array read.

        Every float input (:data:`FINITE_ARRAYS`, the volumes' origins and units) must be finite: a
        :class:`StoreError` names the shard and the array otherwise, so ``skip_bad_shards`` skips it
        like an unreadable shard instead of the batch's loss turning NaN."""
        ref, where = index.ref, self.where(index.ref)
        bits_name = f"{OCCUPANCY_GROUP}/{OCCUPANCY_BITS}"
        names = [f"{SEQUENCE_GROUP}/{c}" for c in VOLUME_COLUMNS] + [bits_name]
        columns = dict(zip(names, _reader_threads().map(lambda name: self._stored(ref, name), names)))
        values = _read_all({f"{ref.group}/{n}": index.arrays[n] for n in DATA_ARRAYS} | columns, where, "")
        windows = {n: values[f"{ref.group}/{n}"] for n in DATA_ARRAYS}
        volumes = {c: values[f"{SEQUENCE_GROUP}/{c}"] for c in VOLUME_COLUMNS}
        bits = values[bits_name]
        for name in FINITE_ARRAYS:
            _check_finite(where, f"{ref.group}/{name}", windows[name])
        for name in ("occ_origin", "occ_unit"):
            _check_finite(where, f"{SEQUENCE_GROUP}/{name}", volumes[name])
        rows = volumes["occ_offset"].shape[0]
        seq = windows["sequence"]
        if seq.size and (seq.min() < 0 or seq.max() >= rows):
            raise StoreError(f"{where}: windows/sequence points outside its {rows} sequences")
        if rows and (volumes["occ_offset"] + volumes["occ_nbytes"]).max() > bits.size:
            raise StoreError(f"{where}: sequence volumes point outside occupancy/bits ({bits.size} bytes)")
        return ShardData(windows, bits, volumes)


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


class _Schedule:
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


class _WorkerEpoch:
    """One loader worker's epoch: its shards, schedule and in-memory arrays, from batch ``skip`` on."""

    def __init__(self, dataset: WindowDataset, refs: list[ShardRef], worker: int, global_worker: int,
                 skip: int) -> None:
        self.ds, self.refs, self.worker, self.global_worker, self.skip = dataset, refs, worker, global_worker, skip
        self.reader = ShardReader(dataset.stores, dataset.storage_options)
        self.index: dict[int, ShardIndex] = {}
        self.data: dict[int, ShardData] = {}
        self.skipped = set(dataset._skipped)
        self.replaying = skip > 0
        rng = np.random.default_rng([dataset.seed, dataset.epoch, global_worker])
        self.schedule = _Schedule(len(refs), self._enter, dataset.buffer_size, dataset.batch_size,
                                  dataset.drop_last, rng)

    def _skip(self, ref: ShardRef, error: StoreError) -> None:
        if not self.ds.skip_bad_shards:
            raise error
        log.warning("%s; skipping this shard (skip_bad_shards=True)", error)
        self.skipped.add(ref.label)

    def _enter(self, k: int) -> int:
        ref = self.refs[k]
        if ref.label in self.skipped:
            log.warning("%s: skipping this shard (unreadable earlier this epoch)", self.reader.where(ref))
            return 0
        try:
            self.index[k] = self.reader.index(ref, self.ds.spec.rollout, self.ds.split)
            if not self.replaying:
                self.data[k] = self.reader.load(self.index[k])
        except StoreError as error:
            self.index.pop(k, None)
            self._skip(ref, error)
            return 0
        return self.index[k].count

    def _release(self) -> None:
        for k in [k for k in self.index if self.schedule.left[k] == 0]:
            del self.index[k]
            self.data.pop(k, None)

    def _load_live(self) -> None:
        """After a replay: read the arrays of the shards still in the buffer."""
        for k in self.schedule.live():
            try:
                self.data[int(k)] = self.reader.load(self.index[int(k)])
            except StoreError as error:
                self._skip(self.refs[int(k)], error)
                self.schedule.drop(int(k))
                del self.index[int(k)]

    def batches(self) -> Iterator[dict]:
        for _ in range(self.skip):
            if self.schedule.next() is None:
                return
            self._release()
        self.replaying = False
        self._load_live()
        batch_index = self.skip
        while (ids := self.schedule.next()) is not None:
            keys = self.schedule.shard_of(ids)
            rng = np.random.default_rng([self.ds.seed, self.ds.epoch, self.global_worker, batch_index, 1])
            parts = {int(k): (self.index[int(k)], self.data[int(k)]) for k in np.unique(keys)}
            batch = gather_examples(parts, keys, ids - self.schedule.bases[keys], self.ds.spec, rng)
            batch.update(worker=self.worker, batch_index=batch_index, skipped_shards=tuple(sorted(self.skipped)))
            yield batch
            self._release()
            batch_index += 1


class WindowDataset(IterableDataset):
    """Batches of K+1-step training examples streamed from the windows of ``stores`` (see module doc).

    stores: one path or fsspec URL, or a list of them (``storage_options`` apply to all);
    split: 'train', 'test' or 'all' (windows' split column); rollout: K; batch_size: examples
    per batch; buffer_size: examples a worker's shuffle buffer holds before drawing (>= batch);
    goal_horizon: steps (0.1 s); rank/world_size: DDP position (default: torch.distributed if
    initialised, else 0/1); skip_bad_shards: log a warning and skip a shard whose windows are
    missing, unreadable or hold non-finite values instead of raising :class:`StoreError`.
    """

    def __init__(self, stores, *, split: str = "train", rollout: int = 4, batch_size: int = 256,
                 buffer_size: int = 20_000, goal_horizon: int = 30, goal_keep_prob: float = 0.5,
                 goal_drop_all_prob: float = 0.2, seed: int = 0, drop_last: bool = False, rank: int | None = None,
                 world_size: int | None = None, skip_bad_shards: bool = False,
                 storage_options: dict | None = None) -> None:
        super().__init__()
        if split not in ("train", "test", "all"):
            raise ValueError(f"split must be 'train', 'test' or 'all', got {split!r}")
        if not 1 <= batch_size <= buffer_size:
            raise ValueError(f"need 1 <= batch_size <= buffer_size, got {batch_size}, {buffer_size}")
        self.stores = _paths(stores)
        if not self.stores:
            raise ValueError("WindowDataset needs at least one store")
        self.spec = ExampleSpec(rollout, goal_horizon, goal_keep_prob, goal_drop_all_prob)
        self.split, self.batch_size, self.buffer_size, self.drop_last = split, batch_size, buffer_size, drop_last
        self.seed, self.skip_bad_shards, self.storage_options = int(seed), skip_bad_shards, storage_options
        self.rank, self.world_size = _distributed(rank, world_size)
        self.shard_names: list[list[str]] = []
        self.shards: list[ShardRef] = []
        self.weights: list[int] = []
        for store, path in enumerate(self.stores):
            self._add_store(store, path)
        self.set_epoch(0)

    def _add_store(self, store: int, path: str) -> None:
        """List the store's shards that have windows (checks the index only)."""
        index = MobStore(path, self.storage_options).index
        self.shard_names.append([entry["name"] for entry in index])
        built = [entry for entry in index if entry.get("windows")]
        if not built:
            raise StoreError(f"{path}: no training windows (run mob-builder windows {path})")
        for number, entry in enumerate(index):
            summary = entry.get("windows")
            if not summary:
                error = StoreError(f"{path}: shard {entry['name']!r} has no windows (run mob-builder windows {path})")
                if not self.skip_bad_shards:
                    raise error
                log.warning("%s; skipping this shard (skip_bad_shards=True)", error)
                continue
            if summary.get("feature_layout_version") != FEATURE_LAYOUT_VERSION:
                raise StoreError(f"{path}: shard {entry['name']!r} has windows of feature layout version "
                                 f"{summary.get('feature_layout_version')}; this loader reads version "
                                 f"{FEATURE_LAYOUT_VERSION} (run mob-builder windows --force {path})")
            try:
                group = windows_group(entry)
            except StoreError as exc:
                if not self.skip_bad_shards:
                    raise StoreError(f"{path}: {exc}") from None
                log.warning("%s: %s; skipping this shard (skip_bad_shards=True)", path, exc)
                continue
            train = int(summary["train_windows"])
            weight = {"train": train, "test": int(summary["windows"]) - train, "all": int(summary["windows"])}[self.split]
            if weight:
                self.shards.append(ShardRef(store, number, entry["name"], group))
                self.weights.append(weight)

    # -- epochs and resuming (main process) ------------------------------------------------------

    def set_epoch(self, epoch: int) -> None:
        """Start epoch ``epoch`` from its first batch (reshuffles shards and examples)."""
        self.epoch = int(epoch)
        self._consumed: list[int] = []
        self._next_worker = 0
        self._skipped: set[str] = set()

    def _config(self) -> dict:
        names = "\n".join(f"{r.store}/{r.name}" for r in self.shards).encode()
        return {"split": self.split, "rollout": self.spec.rollout, "batch_size": self.batch_size,
                "buffer_size": self.buffer_size, "goal_horizon": self.spec.goal_horizon,
                "goal_keep_prob": self.spec.goal_keep_prob, "goal_drop_all_prob": self.spec.goal_drop_all_prob,
                "drop_last": self.drop_last, "shards": hashlib.sha256(names).hexdigest()[:16]}

    def state_dict(self) -> dict:
        """Where the next iteration starts: epoch, seed, batches consumed per loader worker, ..."""
        return {"version": STATE_VERSION, "epoch": self.epoch, "seed": self.seed, "world_size": self.world_size,
                "consumed": list(self._consumed), "next_worker": self._next_worker,
                "skipped_shards": sorted(self._skipped), "config": self._config()}

    def load_state_dict(self, state: dict) -> None:
        """Continue from ``state`` (of a dataset over the same shards with the same parameters)."""
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"loader state version {state.get('version')}; this loader reads {STATE_VERSION}")
        differ = sorted(k for k, v in self._config().items() if state["config"].get(k) != v)
        if differ or state["world_size"] != self.world_size:
            raise ValueError(f"loader state does not match this dataset: {differ or ['world_size']} differ")
        self.set_epoch(state["epoch"])
        self.seed = int(state["seed"])
        self._consumed = [int(c) for c in state["consumed"]]
        self._next_worker = int(state["next_worker"])
        self._skipped = set(state["skipped_shards"])

    def _begin(self, num_workers: int) -> None:
        if not self._consumed:
            self._consumed, self._next_worker = [0] * num_workers, 0
        elif len(self._consumed) != num_workers:
            raise ValueError(f"loader state was saved with {len(self._consumed)} loader worker(s); "
                             f"this loader has {num_workers} (use the same num_workers to resume)")

    def _consume(self, batch: dict) -> None:
        worker = batch["worker"]
        if batch["batch_index"] != self._consumed[worker]:
            raise RuntimeError(f"worker {worker} sent batch {batch['batch_index']}, expected "
                               f"{self._consumed[worker]}: batches must be consumed in order, once")
        self._consumed[worker] += 1
        self._next_worker = (worker + 1) % len(self._consumed)
        self._skipped.update(batch["skipped_shards"])

    # -- iteration ------------------------------------------------------------------------------

    def _stream(self, loader_worker: int, num_workers: int) -> Iterator[dict]:
        """Batches of DataLoader worker ``loader_worker``. It plays logical worker ``w`` =
        ``(next_worker + loader_worker) % num_workers``, so that a resumed DataLoader, which
        always asks its worker 0 first, continues the interrupted round-robin order."""
        consumed = self._consumed or [0] * num_workers
        if len(consumed) != num_workers:
            raise ValueError(f"loader state was saved with {len(consumed)} loader worker(s); this loader has "
                             f"{num_workers}")
        worker = (self._next_worker + loader_worker) % num_workers
        global_worker = self.rank * num_workers + worker
        assigned = assign_shards(self.weights, self.world_size * num_workers, self.seed, self.epoch)[global_worker]
        refs = [self.shards[i] for i in assigned]
        yield from _WorkerEpoch(self, refs, worker, global_worker, consumed[worker]).batches()

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        if info is not None:
            yield from self._stream(info.id, info.num_workers)
            return
        self._begin(1)
        for batch in self._stream(0, 1):
            self._consume(batch)
            yield batch
        self.set_epoch(self.epoch + 1)


class WindowLoader(DataLoader):
    """``DataLoader(dataset, batch_size=None, num_workers=N, **kwargs)`` that records which batches the
    loop consumed, so that ``state_dict()`` / ``load_state_dict()`` resume exactly with N workers."""

    def __init__(self, dataset: WindowDataset, num_workers: int = 0, **kwargs) -> None:
        if kwargs.get("persistent_workers") or kwargs.get("in_order") is False:
            raise ValueError("WindowLoader needs persistent_workers=False and in_order=True")
        super().__init__(dataset, batch_size=None, num_workers=num_workers, **kwargs)

    def __iter__(self) -> Iterator[dict]:
        if self.num_workers == 0:  # the dataset iterates in this process and keeps its own count
            yield from super().__iter__()
            return
        self.dataset._begin(self.num_workers)
        try:
            for batch in super().__iter__():
                self.dataset._consume(batch)
                yield batch
        except StoreError as exc:
            raise StoreError(_worker_message(exc)) from exc
        self.dataset.set_epoch(self.dataset.epoch + 1)

    def state_dict(self) -> dict:
        return self.dataset.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.dataset.load_state_dict(state)


def _worker_message(exc: Exception) -> str:
    """The message a DataLoader worker raised: the main process re-raises it as "Caught StoreError in
    DataLoader worker ..." followed by the worker's whole traceback, whose last line holds it."""
    text = str(exc)
    marker = f"\n{type(exc).__module__}.{type(exc).__qualname__}: "
    at = text.rfind(marker)
    return text[at + len(marker):].strip() if text.startswith("Caught ") and at >= 0 else text


def _distributed(rank: int | None, world_size: int | None) -> tuple[int, int]:
    """(rank, world size): explicit values, else torch.distributed's if initialised, else (0, 1)."""
    initialised = torch.distributed.is_available() and torch.distributed.is_initialized()
    if rank is None:
        rank = torch.distributed.get_rank() if initialised else 0
    if world_size is None:
        world_size = torch.distributed.get_world_size() if initialised else 1
    if not 0 <= rank < world_size:
        raise ValueError(f"need 0 <= rank < world_size, got rank {rank}, world size {world_size}")
    return int(rank), int(world_size)


def load_stats(stores, storage_options: dict | None = None) -> dict[str, torch.Tensor]:
    """Normalisation statistics ``x_mean, x_std [269], h_mean, h_std [37], y_mean, y_std [284]`` (float32)
    over the train windows of one store, or pooled over several (weighted by their train windows).

    Read from the root statistics group that ``mob-builder windows`` writes (``stats/``, or the
    name the root attribute gives, see :func:`mob_builder.store.windows.stats_group`), as stored (constant
    features have std 0; :class:`hoi_controller.model.Normalizer` leaves those unscaled).
    """
    parts = []
    for path in _paths(stores):
        store = MobStore(path, storage_options)
        summary = store.attrs.get(ROOT_STATS_ATTR)
        try:
            group_name = stats_group(store.attrs)
        except StoreError as exc:
            raise StoreError(f"{path}: {exc}") from None
        if summary is None or group_name not in store.root:
            raise StoreError(f"{path}: no normalisation statistics ({group_name}/ group); run mob-builder windows "
                             f"{path}")
        if summary.get("feature_layout_version") != FEATURE_LAYOUT_VERSION:
            raise StoreError(f"{path}: statistics of feature layout version {summary.get('feature_layout_version')}; "
                             f"this loader reads {FEATURE_LAYOUT_VERSION} (run mob-builder windows --force {path})")
        group = store.root[group_name]
        values = {f"{k}_{s}": np.asarray(group[f"{k}_{s}"][...], np.float64) for k in FEATURE_WIDTHS for s in ("mean", "std")}
        for name, value in values.items():  # NaN statistics would make every normalised input NaN
            _check_finite(path, f"{group_name}/{name}", value)
        parts.append((int(summary["train_windows"]), values))
    out = parts[0][1] if len(parts) == 1 else _pooled_stats(parts)
    return {k: torch.as_tensor(v, dtype=torch.float32) for k, v in out.items()}


def _pooled_stats(parts: list[tuple[int, dict[str, np.ndarray]]]) -> dict[str, np.ndarray]:
    """Mean and std over the union of several stores' train windows from each store's (count, mean, std)."""
    total = max(sum(n for n, _ in parts), 1)
    out = {}
    for key in FEATURE_WIDTHS:
        mean = sum(n * v[f"{key}_mean"] for n, v in parts) / total
        square = sum(n * (v[f"{key}_std"] ** 2 + v[f"{key}_mean"] ** 2) for n, v in parts) / total
        out[f"{key}_mean"], out[f"{key}_std"] = mean, np.sqrt(np.maximum(square - mean**2, 0.0))
    return out
