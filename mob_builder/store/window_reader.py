"""Reading a shard's training windows for the loader (:class:`ShardReader`): the only place the
controller's data path opens zarr.

A :class:`ShardReader` checks a shard's windows group (attributes, every array's shape and dtype:
metadata only), reads its run table into a :class:`ShardIndex` (the shard's examples, index only),
and reads the arrays a batch gathers from into a :class:`ShardData` (whole-array reads, checked
for non-finite values and out-of-range pointers). Every failure is a :class:`StoreError` naming
the store, the shard and the array.

Threads. zarr's synchronous calls block on I/O and decompression; the reader overlaps one
shard's array reads on a :class:`ReaderThreads` pool. The pool belongs to whoever reads: a
:class:`ShardReader` creates its own on first use (in the process that reads, so a DataLoader
worker gets its own) and :meth:`ShardReader.close` (or ``with ShardReader(...)``) ends it; pass
``threads=`` to share one pool between readers.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import zarr

from mob_builder.canonical.features import check_layout_version
from mob_builder.errors import StoreError
from mob_builder.store.reader import MobStore
from mob_builder.store.schema import OCCUPANCY_BITS, OCCUPANCY_GROUP, SEQUENCE_GROUP, SHARDS_GROUP, window_columns
from mob_builder.store.windows import ATTR_WINDOWS, FEATURE_WIDTHS, ROOT_STATS_ATTR, WINDOWS_GROUP, stats_group

SPLITS = {"train": 0, "test": 1}  # values of windows/split; "all" takes both
#: the windows arrays the loader reads (the schema's :func:`window_columns` but ``phase`` and
#: ``step``): name -> (trailing shape, dtype)
WINDOW_ARRAYS: dict[str, tuple[tuple[int, ...], np.dtype]] = {
    c.name: (c.tail, np.dtype(c.dtype)) for c in window_columns() if c.name not in ("phase", "step")}
#: float arrays checked for NaN/inf as a shard is read (a non-finite input makes every loss of its batch NaN)
FINITE_ARRAYS = ("x", "h", "y", "frame", "goal_world")
#: arrays read whole when a shard enters a buffer (split is only needed by the index)
DATA_ARRAYS = tuple(name for name in WINDOW_ARRAYS if name != "split")
RUN_ARRAYS = ("run_offset", "run_length")
VOLUME_COLUMNS = ("occ_offset", "occ_nbytes", "occ_shape", "occ_origin", "occ_unit")
#: sequence columns read with a shard: its volumes' and the foot-joint rest heights (the zero of
#: foot contacts, which training rollouts recompute from predicted heights)
SEQUENCE_COLUMNS = VOLUME_COLUMNS + ("foot_rest_height",)


class ReaderThreads:
    """A pool of reader threads with an explicit lifetime: created lazily by the first :meth:`map`
    in the process that calls it, ended by :meth:`close` (a later :meth:`map` starts a new pool).

    Not shared across processes: a forked DataLoader worker that inherits an open pool from its
    parent starts its own (the parent's threads do not exist in the child).
    """

    def __init__(self, max_workers: int = 8) -> None:
        self.max_workers = max_workers
        self._pool: ThreadPoolExecutor | None = None
        self._pid: int | None = None

    def map(self, fn, items: Iterable) -> list:
        if self._pool is None or self._pid != os.getpid():
            self._pool = ThreadPoolExecutor(max_workers=self.max_workers, thread_name_prefix="mob-read")
            self._pid = os.getpid()
        return list(self._pool.map(fn, items))

    def close(self) -> None:
        if self._pool is not None and self._pid == os.getpid():
            self._pool.shutdown(wait=True)
        self._pool = self._pid = None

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
    of the example's run (rows of ``windows/*``, int64); ``arrays`` the opened zarr arrays;
    ``soft_contacts``: the windows' foot contacts follow the soft rule (``contact_rule``)."""

    ref: ShardRef
    start: np.ndarray
    run_end: np.ndarray
    arrays: dict[str, zarr.Array]
    soft_contacts: bool = False

    @property
    def count(self) -> int:
        return int(self.start.size)


@dataclass
class ShardData:
    """A shard's arrays in memory: ``windows`` (:data:`DATA_ARRAYS`, ``[W, ...]``), the packed scene
    volumes ``bits [M]`` uint8 and the sequence columns (:data:`SEQUENCE_COLUMNS`: those locating
    each volume, and the foot rest heights) in ``volumes``."""

    windows: dict[str, np.ndarray]
    bits: np.ndarray
    volumes: dict[str, np.ndarray]


def _read(array: zarr.Array, where: str, name: str) -> np.ndarray:
    try:
        return np.asarray(array[...])
    except Exception as exc:  # any codec/IO failure of a stored array
        raise StoreError(f"{where}: cannot read {name} ({type(exc).__name__}: {exc})") from exc


def check_finite(where: str, name: str, values: np.ndarray) -> None:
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


def _read_all(threads: ReaderThreads, arrays: Mapping[str, zarr.Array], where: str,
              prefix: str) -> dict[str, np.ndarray]:
    """Whole-array reads of ``arrays``, concurrently; :class:`StoreError` naming the first that fails."""
    names = list(arrays)
    values = threads.map(lambda name: _read(arrays[name], where, prefix + name), names)
    return dict(zip(names, values))


class ShardReader:
    """Reads shards of ``stores`` in one process; opens each store once, on first use.

    ``threads``: the pool to read on (default: the reader's own, started on first use and ended
    by :meth:`close`; a pool passed in is left to its owner).
    """

    def __init__(self, stores: Sequence[str], storage_options: dict | None = None,
                 threads: ReaderThreads | None = None) -> None:
        self.stores = list(stores)
        self.storage_options = storage_options
        self._roots: dict[int, zarr.Group] = {}
        self._own_threads = threads is None
        self.threads = threads or ReaderThreads()

    def close(self) -> None:
        """End the reader's own threads and forget the opened stores."""
        if self._own_threads:
            self.threads.close()
        self._roots.clear()

    def __enter__(self) -> ShardReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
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
        check_layout_version(attrs.get("feature_layout_version"), f"{self.where(ref)}: windows", StoreError)
        count = int(attrs.get("windows", -1))
        runs = int(attrs.get("runs", -1))
        expected = {name: ((count,) + tail, dtype) for name, (tail, dtype) in WINDOW_ARRAYS.items()}
        expected.update({name: ((runs,), np.dtype(np.int64)) for name in RUN_ARRAYS})
        opened = self.threads.map(lambda name: self._array(group, ref, name, *expected[name]), expected)
        arrays = dict(zip(expected, opened))
        table = _read_all(self.threads, {n: arrays[n] for n in RUN_ARRAYS + ("split",)}, self.where(ref), f"{ref.group}/")
        offset, length = table["run_offset"], table["run_length"]
        if runs and (offset.min() < 0 or length.min() < 1 or (offset + length).max() > count):
            raise StoreError(f"{self.where(ref)}: run table points outside its {count} windows")
        keep = length > rollout
        if split != "all":
            keep &= table["split"][offset] == SPLITS[split]
        per_run = length[keep] - rollout  # run-starts of each kept run
        first = np.repeat(offset[keep], per_run)
        within = np.arange(per_run.sum()) - np.repeat(np.cumsum(per_run) - per_run, per_run)
        return ShardIndex(ref, first + within, np.repeat(offset[keep] + length[keep] - 1, per_run), arrays,
                          attrs.get("contact_rule") == "soft")

    def load(self, index: ShardIndex) -> ShardData:
        """Read the shard's window arrays, volume columns and occupancy bits, each with one whole-array read.

        Every float input (:data:`FINITE_ARRAYS`, the volumes' origins and units) must be finite: a
        :class:`StoreError` names the shard and the array otherwise, so ``skip_bad_shards`` skips it
        like an unreadable shard instead of the batch's loss turning NaN."""
        ref, where = index.ref, self.where(index.ref)
        bits_name = f"{OCCUPANCY_GROUP}/{OCCUPANCY_BITS}"
        names = [f"{SEQUENCE_GROUP}/{c}" for c in SEQUENCE_COLUMNS] + [bits_name]
        columns = dict(zip(names, self.threads.map(lambda name: self._stored(ref, name), names)))
        values = _read_all(self.threads, {f"{ref.group}/{n}": index.arrays[n] for n in DATA_ARRAYS} | columns, where, "")
        windows = {n: values[f"{ref.group}/{n}"] for n in DATA_ARRAYS}
        volumes = {c: values[f"{SEQUENCE_GROUP}/{c}"] for c in SEQUENCE_COLUMNS}
        bits = values[bits_name]
        for name in FINITE_ARRAYS:
            check_finite(where, f"{ref.group}/{name}", windows[name])
        for name in ("occ_origin", "occ_unit", "foot_rest_height"):
            check_finite(where, f"{SEQUENCE_GROUP}/{name}", volumes[name])
        rows = volumes["occ_offset"].shape[0]
        seq = windows["sequence"]
        if seq.size and (seq.min() < 0 or seq.max() >= rows):
            raise StoreError(f"{where}: windows/sequence points outside its {rows} sequences")
        if rows and (volumes["occ_offset"] + volumes["occ_nbytes"]).max() > bits.size:
            raise StoreError(f"{where}: sequence volumes point outside occupancy/bits ({bits.size} bytes)")
        return ShardData(windows, bits, volumes)


def read_window_stats(path: str, storage_options: dict | None = None) -> tuple[int, dict[str, np.ndarray]]:
    """A store's normalisation statistics as ``mob-builder windows`` wrote them: its number of train
    windows and ``{x,h,y}_{mean,std}`` (float64, ``[269]``, ``[37]``, ``[284]``), each checked finite.

    :class:`StoreError` naming the store when the statistics are missing, of another feature
    layout version, or hold NaN/inf (a NaN statistic would make every normalised input NaN).
    """
    store = MobStore(path, storage_options)
    summary = store.attrs.get(ROOT_STATS_ATTR)
    try:
        group_name = stats_group(store.attrs)
    except StoreError as exc:
        raise StoreError(f"{path}: {exc}") from None
    if summary is None or group_name not in store.root:
        raise StoreError(f"{path}: no normalisation statistics ({group_name}/ group); run mob-builder windows "
                         f"{path}")
    check_layout_version(summary.get("feature_layout_version"), f"{path}: statistics", StoreError,
                         f" (run mob-builder windows --force {path})")
    group = store.root[group_name]
    values = {f"{k}_{s}": np.asarray(group[f"{k}_{s}"][...], np.float64) for k in FEATURE_WIDTHS for s in ("mean", "std")}
    for name, value in values.items():
        check_finite(path, f"{group_name}/{name}", value)
    return int(summary["train_windows"]), values
