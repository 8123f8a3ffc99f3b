"""``mob-builder windows STORE``: add the training-windows part to every shard (Dask, resumable)."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

from mob_builder.canonical.features import layout_version_problem
from mob_builder.errors import StoreError
from mob_builder.store.location import store_location
from mob_builder.store.lock import DEFAULT_LOCK_TIMEOUT, StoreLock
from mob_builder.store.reader import MobStore
from mob_builder.store.windows import (
    build_shard_windows,
    commit_windows,
    open_for_windows,
    remove_leftover_groups,
    stats_current,
    stats_group,
    windows_group,
)
from pipeline.cluster import check_workers_reach, executor


@dataclass(frozen=True)
class WindowTask:
    store: str
    shard: str
    soft_contacts: bool = False
    torch_threads: int | None = 1
    storage_options: dict | None = field(default=None, repr=False, hash=False)  # of a URL store; never shown


def run_window_task(task: WindowTask) -> dict:
    import torch

    if task.torch_threads:
        torch.set_num_threads(task.torch_threads)
    return build_shard_windows(task.store, task.shard, task.soft_contacts, task.storage_options)


@dataclass
class WindowsSummary:
    store: str
    shards: int = 0
    already: int = 0
    built: int = 0
    windows: int = 0
    failed: list[dict] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)  # leftover groups of interrupted runs, deleted
    seconds: float = 0.0


def build_windows(store: str, *, workers: int = 2, scheduler: str | None = None, soft_contacts: bool = False,
                  force: bool = False, progress: bool = True, lock_timeout: float = DEFAULT_LOCK_TIMEOUT,
                  storage_options: dict | None = None) -> WindowsSummary:
    """Windows for every committed shard that lacks them (or has another layout version); with
    ``force`` for every shard.

    Shards without usable windows are committed one by one as they finish (an interrupted run
    keeps them). Usable windows that ``force`` rebuilds are written beside the committed ones and
    switched to, together with the new statistics, in one atomic root write once every shard is
    done: a run interrupted before that leaves the previous windows and statistics in use, and
    if any shard fails none is switched. Each run first deletes the leftovers of interrupted ones,
    and rewrites the statistics whenever they were not computed from the windows now listed.
    Holds the store's writer lock for the whole run (``lock_timeout``: see ``ingest``).
    ``store``: a local path or fsspec URL (``storage_options`` for the latter).
    """
    started = time.time()
    store = store_location(store)
    check_workers_reach(store, workers, scheduler)
    with StoreLock(store, f"mob-builder windows {store}", lock_timeout, storage_options=storage_options) as lock:
        # without an exclusive lock another writer may own an uncommitted group: leave leftovers alone
        return _build_windows(store, workers, scheduler, soft_contacts, force, progress, started, lock.exclusive,
                              storage_options)


def _build_windows(store: str, workers: int, scheduler: str | None, soft_contacts: bool, force: bool,
                   progress: bool, started: float, exclusive: bool, storage_options: dict | None) -> WindowsSummary:
    from tqdm import tqdm

    reader = MobStore(store, storage_options)
    summary = WindowsSummary(store=store, shards=len(reader.index))
    try:  # a crafted or corrupt group name in the index: refuse before touching anything
        stats_group(reader.attrs)
        for entry in reader.index:
            windows_group(entry)
    except StoreError as exc:
        raise StoreError(f"{store}: {exc}") from None
    root = open_for_windows(store, storage_options)
    summary.removed = remove_leftover_groups(root) if exclusive else []
    todo, replacing = [], set()
    for entry in reader.index:
        done = layout_version_problem(entry.get("windows", {}).get("feature_layout_version"), "windows") is None
        if done and not force:
            summary.already += 1
        else:
            todo.append(WindowTask(store, entry["name"], soft_contacts, 1 if (workers or scheduler) else None,
                                   storage_options))
            if done:
                replacing.add(entry["name"])
    pending = []  # rebuilt windows of shards whose current ones stay in use until the final switch
    bar = tqdm(total=len(todo), desc="windows", unit="shard", disable=not (progress and todo), file=sys.stderr)
    with executor(workers if todo else 0, scheduler if todo else None) as run:
        for task, result in run(run_window_task, todo):
            if isinstance(result, BaseException):
                summary.failed.append({"shard": task.shard, "reason": f"{type(result).__name__}: {result}"})
            else:
                if task.shard in replacing:
                    pending.append(result)
                else:
                    commit_windows(root, [result])
                summary.built += 1
                summary.windows += result["windows"]
            bar.update(1)
    bar.close()
    if summary.failed:
        if exclusive:  # the rebuilt groups never switched to (else a later exclusive run removes them)
            summary.removed += remove_leftover_groups(root)
    elif summary.shards and (pending or summary.built or force or not stats_current(root)):
        commit_windows(root, pending, stats=True)
    summary.seconds = time.time() - started
    if summary.failed:
        names = ", ".join(f["shard"] for f in summary.failed)
        kept = f"; the {len(replacing)} shard(s) being rebuilt keep their previous windows" if replacing else ""
        raise StoreError(f"{store}: windows failed for shard(s) {names}: {summary.failed[0]['reason']}{kept}")
    return summary

