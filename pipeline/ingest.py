"""``mob-builder ingest``: one corpus folder -> committed shards of a MOB store."""

from __future__ import annotations

import functools
import hashlib
import math
import os
import sys
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from mob_builder.corpora import SourceRef, get_corpus, list_corpora
from mob_builder.errors import MobError, StoreWriteError
from mob_builder.splits import held_out_fraction
from mob_builder.store.location import store_location
from mob_builder.store.lock import StoreLock
from mob_builder.store.reader import MobStore
from mob_builder.store.writer import (
    commit_shards,
    create_or_open_store,
    forget_failures,
    now,
    record_run,
    remove_orphans,
)
from pipeline.cluster import check_workers_reach, executor
from pipeline.options import BuildOptions, resolve
from pipeline.tasks import ShardResult, ShardTask, build_shard

#: Folder names that differ from registry names.
CORPUS_ALIASES = {"aist++": "aistpp", "aist": "aistpp", "gta-human": "gta_human", "gtahuman": "gta_human",
                  "prox": "proxd", "prox-d": "proxd", "fit3d": "fit3d", "chi3d": "chi3d"}


def corpus_from_folder(folder: Path) -> str:
    """Registry name of a corpus folder (``amass/`` -> ``amass``), or a clear error."""
    name = folder.resolve().name.lower()
    name = CORPUS_ALIASES.get(name, name)
    known = list_corpora()
    if name not in known:
        raise MobError(f"cannot tell the corpus from folder name {folder.name!r}; pass --corpus "
                       f"(one of {', '.join(known)})")
    return name


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="file", disable=not enabled, file=sys.stderr, dynamic_ncols=True)


class _FrameBar:
    """A bar of the frames posed within the current sequence, for in-process runs (``workers=0``):
    a long file would otherwise show 0 of 1 files for minutes."""

    def __init__(self) -> None:
        self.bar, self.stage = None, None

    def __call__(self, stage: str, done: int, total: int) -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(total=total, unit="frame", leave=False, file=sys.stderr, dynamic_ncols=True)
        if stage != self.stage or total != self.bar.total or done < self.bar.n:
            self.bar.reset(total=total)
            self.bar.set_description(f"  {stage}", refresh=False)
            self.stage = stage
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def hash_sources(adapter, paths: list[Path], progress: bool) -> list[tuple[Path, str, int]]:
    """(path, sha256, size) of every source, hashed on a thread pool (hashlib releases the GIL)."""
    bar = _progress(len(paths), "hashing", progress)
    out = []

    def one(path: Path) -> tuple[Path, str, int]:
        size = sum(p.stat().st_size for p in adapter.source_files(path))
        return path, adapter.source_sha256(path), size

    with ThreadPoolExecutor(max_workers=min(8, (os.cpu_count() or 2) * 2)) as pool:
        for item in pool.map(one, paths):
            out.append(item)
            bar.update(1)
    bar.close()
    return out


def committed_sources(store: MobStore) -> set[tuple[str, str]]:
    """(corpus, sha256) of every source already in committed shards."""
    done = set()
    for name in store.shard_names:
        table = store.sequence_table(name, ("corpus", "source_sha256"))
        done.update(zip(map(str, table["corpus"]), map(str, table["source_sha256"])))
    return done


@dataclass
class IngestSummary:
    store: str
    corpus: str
    files: int = 0
    already: int = 0
    ingested_files: int = 0
    sequences: int = 0
    frames: int = 0
    failed: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)
    orphans_removed: int = 0
    seconds: float = 0.0

    @property
    def new_work(self) -> bool:
        return bool(self.ingested_files or self.failed or self.skipped)


def plan_batches(refs: list[SourceRef], shard_size: int, workers: int) -> list[list[SourceRef]]:
    """Split sources into shard batches: at most ``shard_size`` files, and at least about four
    batches per worker so that a small corpus still uses every worker."""
    if not refs:
        return []
    per = max(1, min(shard_size, math.ceil(len(refs) / max(1, 4 * max(workers, 1)))))
    return [refs[i:i + per] for i in range(0, len(refs), per)]


def shard_name(batch: list[SourceRef], run_id: str) -> str:
    digest = hashlib.sha256("".join(sorted(r.sha256 for r in batch)).encode()).hexdigest()[:12]
    return f"s-{digest}-{run_id}"


def ingest(source_dir: str | Path, out: str | Path = "mob.zarr", corpus: str | None = None,
           options: BuildOptions | None = None, *, limit: int | None = None,
           corpus_options: dict | None = None, **changes: object) -> IngestSummary:
    """Ingest every source file of one corpus folder into the store ``out``; resumable.

    ``options``: how to build (:class:`~pipeline.options.BuildOptions`); keyword ``changes``
    name its fields and replace them (``workers=0, progress=False``; ``body=BodySpec(...)`` sets
    ``body_model`` and ``model_dir``). ``mirror=None`` takes the corpus's paper setting.

    Sources already committed (same corpus and content hash) are skipped, as are sources
    that failed before (unless ``retry_failed``). ``corpus_options`` go to the adapter (only
    generic adapters take any, e.g. ``smplx_dict``'s up axis). ``limit``: only the first N
    source files. A sequence longer than ``max_seconds`` at its source rate fails before it is
    posed (None: no limit). The held-out fraction is ``test_fraction`` raised, on a small
    folder, to keep a few test captures (:func:`~mob_builder.splits.held_out_fraction` over the
    discovered source ids). Returns what this run did.

    The run holds the store's writer lock (waiting up to ``lock_timeout`` seconds for another
    writer, else :class:`~mob_builder.errors.StoreBusyError`). A store that cannot be written
    (full disk, read-only...) stops the run with :class:`~mob_builder.errors.StoreWriteError`;
    what was committed before stays, and no source is recorded as failed for it.
    """
    options = resolve(options, changes)
    workers, scheduler, progress = options.workers, options.scheduler, options.progress
    started = time.time()
    source_dir = Path(source_dir).expanduser().resolve()
    if not source_dir.is_dir():
        raise MobError(f"{source_dir}: no such folder")
    corpus = corpus or corpus_from_folder(source_dir)
    adapter = get_corpus(corpus, corpus_options)
    mirror = adapter.mirror if options.mirror is None else options.mirror
    paths = adapter.discover(source_dir)
    if limit is not None:
        paths = paths[:limit]
    if not paths:
        raise MobError(f"{source_dir}: no {corpus} source files (looked for {', '.join(adapter.patterns)})")
    out = store_location(out)
    check_workers_reach(out, workers, scheduler)
    so = options.storage_options
    with StoreLock(out, f"mob-builder ingest {source_dir}", options.lock_timeout, storage_options=so) as lock:
        root = create_or_open_store(out, options.spec, so)
        summary = IngestSummary(store=out, corpus=corpus, files=len(paths))
        summary.orphans_removed = len(remove_orphans(root, lock))

        store = MobStore(out, so)
        done = committed_sources(store)
        failed_before = {(f["corpus"], f["sha256"]) for f in store.report.get("failed", [])}
        skipped_before = {(s["corpus"], s["sha256"]) for s in store.report.get("skipped", [])}
        refs, seen = [], set()
        for path, sha, size in hash_sources(adapter, paths, progress):
            key = (corpus, sha)
            retry = key in failed_before and options.retry_failed
            if key in done or key in skipped_before or (key in failed_before and not retry) or key in seen:
                summary.already += 1
                continue
            seen.add(key)
            refs.append(SourceRef(corpus=corpus, path=str(path), source_id=adapter.relative(path, source_dir),
                                  sha256=sha, size=size))

        # captures are not known before the files are read: the discovered sources stand in for them
        held_out = held_out_fraction(corpus, (adapter.relative(p, source_dir) for p in paths), options.test_fraction)
        run_id = uuid.uuid4().hex[:6]
        batches = plan_batches(refs, options.shard_size, workers)
        tasks = [ShardTask(store=out, shard=shard_name(b, run_id), corpus=corpus, corpus_root=str(source_dir),
                           sources=tuple(b), corpus_options=tuple(sorted(adapter.options().items())),
                           spec=options.spec, body=options.body(), test_fraction=held_out,
                           mirror=mirror, torch_threads=1 if (workers or scheduler) else None,
                           max_seconds=options.max_seconds, storage_options=so)
                 for b in batches]
        bar = _progress(len(refs), f"ingest {corpus}", progress and bool(tasks))
        frames = _FrameBar() if progress and tasks and not workers and scheduler is None else None
        try:
            with executor(workers if tasks else 0, scheduler if tasks else None) as run:
                for task, result in run(functools.partial(build_shard, progress=frames), tasks):
                    if isinstance(result, StoreWriteError):  # the store, not the batch, failed: stop the run
                        raise result
                    if isinstance(result, BaseException):  # the worker died (memory?) or a bug escaped
                        result = ShardResult(shard=task.shard, failed=[
                            {"corpus": r.corpus, "source_id": r.source_id, "path": r.path, "sha256": r.sha256,
                             "reason": f"worker failed on this batch: {type(result).__name__}: {result}"}
                            for r in task.sources])
                    commit_shards(root, [result.entry] if result.entry else [], result.failed, result.skipped)
                    if result.done and options.retry_failed:
                        forget_failures(root, {(d["corpus"], d["sha256"]) for d in result.done})
                    summary.ingested_files += len(result.done)
                    summary.sequences += sum(d["sequences"] for d in result.done)
                    summary.frames += result.frames
                    summary.failed += result.failed
                    summary.skipped += result.skipped
                    bar.update(len(task.sources))
                    if result.failed:
                        bar.set_postfix(failed=len(summary.failed))
        finally:
            bar.close()
            if frames is not None:
                frames.close()
        summary.seconds = time.time() - started
        if summary.new_work:
            record_run(root, {"finished": now(), "corpus": corpus, "source_dir": str(source_dir),
                              "files": summary.files, "ingested_files": summary.ingested_files,
                              "sequences": summary.sequences, "frames": summary.frames,
                              "failed": len(summary.failed), "skipped": len(summary.skipped),
                              "workers": workers if scheduler is None else scheduler,
                              "seconds": round(summary.seconds, 2)})
    return summary
