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
``foot_rest``         [B, 4]          rest heights (m) of the foot joints (the zero of foot contacts), float32
``soft_contacts``     [B]             the store's windows use the soft contact rule, bool
``store``             [B]             index of the store in ``stores``, int64
``shard``             [B]             index of the shard in its store's ``mob_index``, int64
``sequence``          [B]             row of the sequence in its shard's ``sequence/*``, int64
``window``            [B]             row of the first step in its shard's ``windows/*``, int64
``mirrored``          [B]             mirrored copy, bool
``volumes``           SceneVolumes    scene volumes (store bits, packed) of the batch's sequences, each once
``volume_index``      [B]             which volume of ``volumes`` each example stands in, int64
``worker``            int             loader worker that made the batch (bookkeeping for resuming)
``batch_index``       int             number of the batch within that worker's epoch
``skipped_shards``    tuple[str]      ``"<store>/<shard>"`` of shards this worker skipped (unreadable, non-finite)
====================  ==============  ====================================================================

All tensors of a batch are views of one byte buffer (:mod:`hoi_controller.batch`). Under a
:class:`WindowLoader` each worker fills one of a few shared-memory blocks it reuses and only the
block's slot crosses to the main process; keeping any one tensor keeps that whole block (the
worker never writes into a block while a tensor of it is alive, and takes a fresh buffer when
all its blocks are held). A plain DataLoader gets a fresh shared-memory buffer per batch.

Where the rooms are: :mod:`mob_builder.store.window_reader` opens and checks the shards (the only
zarr access), :mod:`hoi_controller.batch` assembles batches, :mod:`hoi_controller.schedule` deals
shards and orders the shuffle buffer; this module streams, counts and resumes.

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
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from hoi_controller.batch import ExampleSpec, RingReader, RingWriter, allocate_buffer, gather_examples
from hoi_controller.schedule import Schedule, assign_shards
from mob_builder.canonical.features import check_layout_version
from mob_builder.errors import StoreError
from mob_builder.store.reader import MobStore
from mob_builder.store.window_reader import ShardData, ShardIndex, ShardReader, ShardRef, read_window_stats
from mob_builder.store.windows import FEATURE_WIDTHS, windows_group

log = logging.getLogger(__name__)

STATE_VERSION = 1


def _paths(stores) -> list[str]:
    return [str(s) for s in ([stores] if isinstance(stores, (str, Path)) else stores)]



class _WorkerEpoch:
    """One loader worker's epoch: its shards, schedule and in-memory arrays, from batch ``skip`` on."""

    def __init__(self, dataset: WindowDataset, refs: list[ShardRef], worker: int, global_worker: int,
                 skip: int, ring: RingWriter | None = None) -> None:
        self.ds, self.refs, self.worker, self.global_worker, self.skip = dataset, refs, worker, global_worker, skip
        self.ring = ring
        self.reader = ShardReader(dataset.stores, dataset.storage_options)
        self.index: dict[int, ShardIndex] = {}
        self.data: dict[int, ShardData] = {}
        self.skipped = set(dataset._skipped)
        self.replaying = skip > 0
        rng = np.random.default_rng([dataset.seed, dataset.epoch, global_worker])
        self.schedule = Schedule(len(refs), self._enter, dataset.buffer_size, dataset.batch_size,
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
        """The worker's batches from batch ``skip`` on; the reader (and its threads) end with them."""
        try:
            yield from self._batches()
        finally:
            self.reader.close()

    def _batches(self) -> Iterator[dict]:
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
            batch = gather_examples(parts, keys, ids - self.schedule.bases[keys], self.ds.spec, rng,
                                    allocate=self.ring.allocate if self.ring else allocate_buffer)
            batch.update(worker=self.worker, batch_index=batch_index, skipped_shards=tuple(sorted(self.skipped)))
            yield self.ring.pack(batch) if self.ring else batch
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

    def __init__(self, stores, *, split: str = "train", rollout: int = ExampleSpec.rollout, batch_size: int = 256,
                 buffer_size: int = 20_000, goal_horizon: int = ExampleSpec.goal_horizon,
                 goal_keep_prob: float = ExampleSpec.goal_keep_prob,
                 goal_drop_all_prob: float = ExampleSpec.goal_drop_all_prob, seed: int = 0, drop_last: bool = False, rank: int | None = None,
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
            check_layout_version(summary.get("feature_layout_version"), f"{path}: shard {entry['name']!r} has windows",
                                 StoreError, f" (run mob-builder windows --force {path})")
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
        busy = getattr(self, "_ring_busy", None)  # set by a WindowLoader for the workers it starts
        ring = RingWriter(busy[worker]) if busy is not None and get_worker_info() is not None else None
        yield from _WorkerEpoch(self, refs, worker, global_worker, consumed[worker], ring).batches()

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
    loop consumed, so that ``state_dict()`` / ``load_state_dict()`` resume exactly with N workers.

    ``reuse_buffers`` (default True; off with ``pin_memory``, whose thread would copy the blocks):
    each worker fills a small ring of shared-memory blocks (:class:`hoi_controller.batch.RingWriter`)
    that it allocates once per epoch and reuses, and only ``(slot, layout)`` crosses to this
    process, which maps the block once and hands it back when the last tensor of the batch is
    garbage-collected. Rule: a batch's tensors stay valid as long as any of them is referenced
    (keeping one keeps its whole block out of the ring; when a worker finds every block held, it
    allocates a fresh buffer, so kept batches cost memory, never correctness); in-place writes to
    a batch are seen by no one else. ``ring_counts``: batches of the last epoch by transport.
    """

    def __init__(self, dataset: WindowDataset, num_workers: int = 0, reuse_buffers: bool = True, **kwargs) -> None:
        if kwargs.get("persistent_workers") or kwargs.get("in_order") is False:
            raise ValueError("WindowLoader needs persistent_workers=False and in_order=True")
        super().__init__(dataset, batch_size=None, num_workers=num_workers, **kwargs)
        self.reuse_buffers = reuse_buffers and not self.pin_memory
        self.ring_counts: dict[str, int] = {}

    def __iter__(self) -> Iterator[dict]:
        if self.num_workers == 0:  # the dataset iterates in this process and keeps its own count
            yield from super().__iter__()
            return
        self.dataset._begin(self.num_workers)
        ring = RingReader(self.num_workers) if self.reuse_buffers else None
        self.dataset._ring_busy = ring.busy if ring else None  # the workers started below inherit it
        try:
            for message in super().__iter__():
                batch = ring.unpack(message) if ring else message
                self.dataset._consume(batch)
                yield batch
        except StoreError as exc:
            raise StoreError(_worker_message(exc)) from exc
        finally:
            self.dataset._ring_busy = None
            self.ring_counts = dict(ring.counts) if ring else {}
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
    parts = [read_window_stats(path, storage_options) for path in _paths(stores)]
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
