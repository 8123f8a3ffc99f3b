"""Where tasks run: a LocalCluster (default), an existing cluster by address, or in-process."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

from mob_builder.errors import MobError
from mob_builder.store.location import url_protocol

T = TypeVar("T")
R = TypeVar("R")


def check_workers_reach(location: str, workers: int, scheduler: str | None) -> None:
    """Refuse a ``memory://`` store with worker processes: each process has its own memory file
    system, so the workers' shards would never reach the driver's store."""
    if url_protocol(location) == "memory" and (workers or scheduler):
        raise MobError(f"{location}: a memory:// store lives in this process only; run with --workers 0 "
                       "(and no --scheduler)")


@contextlib.contextmanager
def executor(workers: int = 2, scheduler: str | None = None) -> Iterator[Callable[[Callable[[T], R], Iterable[T]], Iterator[tuple[T, R | BaseException]]]]:
    """Yield ``run(fn, items)``: an iterator of ``(item, result or exception)`` in completion order.

    ``scheduler``: address of a running ``dask.distributed`` scheduler (``tcp://host:8786``);
    its workers must see the same paths. ``workers``: size of a LocalCluster of one-thread
    worker processes; ``0`` runs everything in this process (debugging, small jobs).
    """
    if scheduler is None and workers == 0:
        def run_inline(fn, items):
            for item in items:
                try:
                    yield item, fn(item)
                except Exception as exc:  # noqa: BLE001 - reported per item, like a worker failure
                    yield item, exc
        yield run_inline
        return

    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
    else:
        client = Client(scheduler)

    def run_dask(fn, items):
        items = list(items)
        futures = {client.submit(fn, item, pure=False): item for item in items}
        for future in as_completed(futures):
            item = futures[future]
            try:
                yield item, future.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker, bugs: reported per item
                yield item, exc
            future.release()

    try:
        yield run_dask
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
