"""Training-loader throughput: the streaming ``WindowDataset`` vs naive per-example zarr reads, same run.

Run: ``python bench/loader.py [--store S.zarr] [--repeat 8] [--workers 2] [--batch 256] [--rollout 4] [--pairs 2]``.
Without ``--store`` it builds a store in a temp dir (``--keep DIR`` keeps it for reuse): the
demo corpus (``--n 24`` files, seed 0) ingested with mirrored copies, then ``windows`` (about
two minutes on 2 cores). The loader reads the store listed ``--repeat`` times (each listing is
its own store index, so an epoch holds ``repeat`` times the store's run-starts).

Prints examples/s ("windows/s": one example = K + 1 steps plus goal and scene volume) of
(a) the streaming loader, ``WindowLoader(dataset, num_workers=2)``, batch 256, K = 4, over a
whole epoch (workers' start included), in A/B pairs in one process (``--pairs``, alternating):
reused shared-memory blocks (the default) and the plain transport (``reuse_buffers=False``, a
fresh shared-memory buffer per batch), best of each; what it ran on (CPU model, cores, load
average at start, torch and numpy versions); and (b) a naive baseline in the same run: random
examples, each read straight from zarr by per-example slicing of every array, stacked into
batches; their ratio; and where the loader's time goes, measured in one process over one
epoch (shard index and reads, shuffle schedule, gather) plus the worker -> main transfer
(pickling to shared memory and back, measured on every batch).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from contextlib import contextmanager
from multiprocessing.reduction import ForkingPickler
from pathlib import Path

import numpy as np
import torch.multiprocessing  # registers the shared-memory tensor reductions
import zarr

from hoi_controller import data
from mob_builder.demo import write_demo_corpus
from mob_builder.store.window_reader import ShardReader
from mob_builder.store.windows import windows_group
from pipeline.ingest import ingest
from pipeline.windows import build_windows


def rates(runs: list[dict]) -> str:
    return ", ".join(f"{r['rate']:,.0f}" for r in runs)


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), or the platform's processor string."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown CPU"


def build_store(folder: Path, n: int, workers: int) -> Path:
    """Demo corpus -> store with mirrored copies and windows under ``folder``; returns the store path."""
    store = folder / "bench_loader.zarr"
    started = time.perf_counter()
    write_demo_corpus(folder / "amass", n=n, seed=0)
    ingest(folder / "amass", store, corpus="amass", workers=workers, mirror=True, progress=False)
    build_windows(str(store), workers=workers, progress=False)
    print(f"built {store} from the demo corpus (n={n}, mirrored) in {time.perf_counter() - started:.0f} s")
    return store


def dataset(stores: list[str], args) -> data.WindowDataset:
    return data.WindowDataset(stores, split="all", rollout=args.rollout, batch_size=args.batch,
                              buffer_size=args.buffer, seed=0)


def stream_rate(stores: list[str], args, reuse_buffers: bool = True) -> dict:
    """Examples/s of WindowLoader over whole epochs (the last of ``--epochs`` reported, warm cache)."""
    loader = data.WindowLoader(dataset(stores, args), num_workers=args.workers, reuse_buffers=reuse_buffers)
    for _ in range(args.epochs):
        cpu = os.times()
        started = time.perf_counter()
        first, examples, batches = None, 0, 0
        for batch in loader:
            first = first or time.perf_counter() - started
            examples += batch["window"].shape[0]
            batches += 1
        seconds = time.perf_counter() - started
        done = os.times()  # the epoch's workers have exited: their CPU time is in children_*
    steady = (examples - args.batch) / (seconds - first)  # after the first batch: workers up, buffers full
    workers = done.children_user + done.children_system - cpu.children_user - cpu.children_system
    main = done.user + done.system - cpu.user - cpu.system
    return {"examples": examples, "batches": batches, "seconds": seconds, "first": first, "rate": examples / seconds,
            "steady": steady, "ring": loader.ring_counts, "worker_ms": 1000 * workers / batches, "main_ms": 1000 * main / batches}


def naive_rate(store: str, args) -> dict:
    """Examples/s of per-example slicing straight from zarr (arrays opened once, not timed)."""
    root = zarr.open_group(store, mode="r")
    k = args.rollout
    shards, starts = [], []
    for entry in root.attrs["mob_index"]["shards"]:
        w = root[f"shards/{entry['name']}/{windows_group(entry)}"]
        s = root[f"shards/{entry['name']}/sequence"]
        arrays = {name: w[name] for name in ("x", "h", "y", "occupancy", "frame", "frame_index", "goal_world",
                                             "sequence", "mirrored")}
        arrays.update({name: s[name] for name in ("occ_offset", "occ_nbytes", "occ_shape", "occ_origin", "occ_unit")})
        arrays["bits"] = root[f"shards/{entry['name']}/occupancy/bits"]
        offset, length = w["run_offset"][...], w["run_length"][...]
        for o, n in zip(offset, length):
            starts += [(len(shards), int(o) + i, int(o + n - 1)) for i in range(max(0, int(n) - k))]
        shards.append(arrays)
    rng = np.random.default_rng(0)
    picks = rng.choice(len(starts), size=args.baseline_examples, replace=False)
    started = time.perf_counter()
    batch, stacked = [], 0
    for p in picks:
        shard, first, end = starts[p]
        a = shards[shard]
        last = first + k
        goal = min(end, last + int(rng.integers(1, 31))) if end > last else last
        row = int(a["sequence"][first])
        lo, nb = int(a["occ_offset"][row]), int(a["occ_nbytes"][row])
        batch.append({**{name: a[name][first:last + 1] for name in ("x", "h", "y", "occupancy", "frame", "frame_index")},
                      "goal_world": a["goal_world"][goal], "mirrored": a["mirrored"][first],
                      "bits": a["bits"][lo:lo + nb], "shape": a["occ_shape"][row], "origin": a["occ_origin"][row],
                      "unit": a["occ_unit"][row]})
        if len(batch) == args.batch:
            tensors = {name: torch.from_numpy(np.stack([e[name] for e in batch])) for name in ("x", "h", "y", "occupancy")}
            stacked += tensors["x"].shape[0]
            batch = []
    seconds = time.perf_counter() - started
    return {"examples": len(picks), "stacked": stacked, "seconds": seconds, "rate": len(picks) / seconds}


@contextmanager
def timed(owner, name: str, totals: dict, label: str):
    """Temporarily wrap ``owner.name`` to add its wall time to ``totals[label]``."""
    original = getattr(owner, name)

    def wrapper(*a, **kw):
        started = time.perf_counter()
        try:
            return original(*a, **kw)
        finally:
            totals[label] = totals.get(label, 0.0) + time.perf_counter() - started

    setattr(owner, name, wrapper)
    try:
        yield
    finally:
        setattr(owner, name, original)


def phases(stores: list[str], args) -> tuple[dict, float, int]:
    """Seconds per phase of one in-process epoch (the real code path, functions wrapped with timers),
    and the transfer a DataLoader worker adds, timed on every batch of that epoch."""
    totals: dict[str, float] = {"transfer": 0.0}
    ds = dataset(stores, args)
    batches = 0
    with timed(ShardReader, "index", totals, "index"), timed(ShardReader, "load", totals, "read"), \
            timed(data, "gather_examples", totals, "gather"):
        started = time.perf_counter()
        for batch in ds:
            sent = time.perf_counter()
            ForkingPickler.loads(ForkingPickler.dumps(batch))  # what a worker's result queue does
            totals["transfer"] += time.perf_counter() - sent
            batches += 1
        wall = time.perf_counter() - started - totals["transfer"]
    totals["schedule"] = wall - sum(totals[k] for k in ("index", "read", "gather"))
    return totals, wall, batches


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--store", help="store with windows (default: build one from the demo corpus)")
    parser.add_argument("--keep", help="build the store in this folder and keep it")
    parser.add_argument("--n", type=int, default=24, help="demo corpus files when building")
    parser.add_argument("--repeat", type=int, default=8, help="list the store this many times")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--rollout", type=int, default=4)
    parser.add_argument("--buffer", type=int, default=20_000)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--baseline-examples", type=int, default=512)
    parser.add_argument("--pairs", type=int, default=2, help="A/B pairs: plain transport, then reused blocks")
    args = parser.parse_args()
    temp = None
    if args.store:
        store = Path(args.store)
    else:
        folder = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_loader_"))
        temp = None if args.keep else folder
        store = folder / "bench_loader.zarr"
        if not (store / "stats").exists():
            store = build_store(folder, args.n, args.workers)
    load = os.getloadavg()
    print(f"ran on: {cpu_model()}, {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
          f"at start; torch {torch.__version__}, numpy {np.__version__}")
    try:
        stores = [str(store)] * args.repeat
        # A/B pairs in one process, alternating, so that load from elsewhere hits both alike
        runs = {True: [], False: []}
        for _ in range(args.pairs):
            for reuse in (False, True):
                runs[reuse].append(stream_rate(stores, args, reuse))
        stream = max(runs[True], key=lambda r: r["rate"])
        old = max(runs[False], key=lambda r: r["rate"])
        naive = naive_rate(str(store), args)
        times, wall, batches = phases(stores, args)
    finally:
        if temp:
            shutil.rmtree(temp, ignore_errors=True)
    print(f"\nstore {store} listed {args.repeat}x: {stream['examples']:,} examples per epoch, K={args.rollout}, "
          f"batch {args.batch}, buffer {args.buffer:,} per worker, {os.cpu_count()} cores, "
          f"load average {load[0]:.1f} before the run\n")
    print("| loader | examples/s | measured over |")
    print("|---|---:|---|")
    print(f"| streaming WindowDataset, WindowLoader {args.workers} workers, whole epoch | {stream['rate']:,.0f} | "
          f"epoch {args.epochs} of {args.epochs}: {stream['examples']:,} examples, {stream['batches']} batches in "
          f"{stream['seconds']:.2f} s, worker start and buffer fill included |")
    print(f"| same, plain transport (reuse_buffers=False: a fresh shared-memory buffer per batch) | "
          f"{old['rate']:,.0f} | same epoch; after the first batch {old['steady']:,.0f}; runs "
          f"{rates(runs[False])} (reused blocks: {rates(runs[True])}) |")
    print(f"| reused blocks, after the first batch | {stream['steady']:,.0f} | first batch after {stream['first']:.2f} s; "
          f"CPU per batch: workers {stream['worker_ms']:.1f} ms (all workers), main process "
          f"{stream['main_ms']:.1f} ms (plain: {old['worker_ms']:.1f}, {old['main_ms']:.1f}); batches by "
          f"block: {stream['ring']} |")
    print(f"| naive: per-example zarr slicing | {naive['rate']:,.0f} | {naive['examples']} random examples in "
          f"{naive['seconds']:.2f} s, {naive['stacked']} of them stacked into batches of {args.batch} |")
    print(f"| ratio | {stream['rate'] / naive['rate']:,.0f}x | |")
    print(f"\nwhere the time goes: one process, one epoch of {batches} batches in {wall:.2f} s "
          f"({stream['examples'] / wall:,.0f} examples/s on one core), plus the transfer a worker adds\n")
    print("| phase | s | ms/batch | share |")
    print("|---|---:|---:|---:|")
    labels = {"index": "shard index: metadata checks, run tables (zarr)",
              "read": "shard arrays: whole-array reads + zstd decompress (zarr)",
              "schedule": "shuffle buffer schedule + loop",
              "gather": "gather + collate: np.take of K+1 steps, goals, volumes into one buffer; tensor views",
              "transfer": "worker -> main, plain transport only: pickle to shared memory + rebuild (a worker "
                          "allocates its buffer in shared memory, so it skips this copy and pays the shared "
                          "pages in gather; reused blocks send a slot number instead)"}
    total = sum(times.values())
    for key, label in labels.items():
        print(f"| {label} | {times[key]:.3f} | {1000 * times[key] / batches:.2f} | {100 * times[key] / total:.0f} % |")


if __name__ == "__main__":
    main()
