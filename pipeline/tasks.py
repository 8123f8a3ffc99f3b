"""The unit of parallel work: one batch of source files -> one shard. Plain Python, no Dask.

Runs in a worker process. Every source is processed independently: a source that fails is
recorded with its reason and the batch goes on. The shard is written under a fresh name
and is only part of the store once the driver commits it.
"""

from __future__ import annotations

import traceback
from dataclasses import dataclass, field
from pathlib import Path

import torch

from mob_builder.body import BodyModel, load_body_model
from mob_builder.conventions import MAX_SEQUENCE_SECONDS
from mob_builder.corpora import SourceRef, get_corpus
from mob_builder.errors import MobError, SkippedSource
from mob_builder.process import Progress, process_sequence
from mob_builder.record import SequenceRecord, VoxelSpec
from mob_builder.splits import DEFAULT_TEST_FRACTION, sequence_id, split_of
from mob_builder.store.writer import write_shard


@dataclass(frozen=True)
class BodySpec:
    name: str = "mannequin"
    model_dir: str | None = None


@dataclass(frozen=True)
class ShardTask:
    """Everything a worker needs; paths must be visible to the worker (shared file system)."""

    store: str
    shard: str
    corpus: str
    corpus_root: str
    sources: tuple[SourceRef, ...]
    corpus_options: tuple[tuple[str, object], ...] = ()
    spec: VoxelSpec = VoxelSpec()
    body: BodySpec = BodySpec()
    test_fraction: float = DEFAULT_TEST_FRACTION
    mirror: bool = False
    torch_threads: int | None = 1
    max_seconds: float | None = MAX_SEQUENCE_SECONDS  # longer sequences fail before posing (None: no limit)
    storage_options: dict | None = field(default=None, repr=False, hash=False)  # of a URL store; never shown


@dataclass
class ShardResult:
    shard: str
    entry: dict | None = None  # index entry if a shard was written
    done: list[dict] = field(default_factory=list)  # {corpus, sha256, source_id, sequences}
    failed: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)
    frames: int = 0


_BODY_CACHE: dict[BodySpec, BodyModel] = {}


def body_for(spec: BodySpec) -> BodyModel:
    """One body model per worker process (loading the mannequin costs about a second)."""
    if spec not in _BODY_CACHE:
        _BODY_CACHE[spec] = load_body_model(spec.name, spec.model_dir)
    return _BODY_CACHE[spec]


def _report(ref: SourceRef, reason: str) -> dict:
    return {"corpus": ref.corpus, "source_id": ref.source_id, "path": ref.path, "sha256": ref.sha256, "reason": reason}


def source_records(ref: SourceRef, corpus_root: Path, task: ShardTask,
                   progress: Progress | None = None) -> list[SequenceRecord]:
    """All records (and mirrored copies when ``task.mirror``) of one source file."""
    body = body_for(task.body)
    adapter = get_corpus(task.corpus, dict(task.corpus_options)).use_body(body)  # frame changes pivot on its J0
    records = []
    for seq in adapter.read(Path(ref.path), corpus_root):
        record = process_sequence(seq, body, task.spec, max_seconds=task.max_seconds, progress=progress)
        capture = str(seq.meta.get("capture", seq.source))
        record.info.update(
            sequence_id=sequence_id(seq.corpus, seq.source, seq.person, run=seq.meta.get("run")),
            source_sha256=ref.sha256,
            capture=capture,
            split=split_of(seq.corpus, capture, task.test_fraction),
        )
        records.append(record)
        if task.mirror:
            from mob_builder.mirror import mirror_record

            records.append(mirror_record(record, body.rest_pelvis(seq)))
    return records


def build_shard(task: ShardTask, progress: Progress | None = None) -> ShardResult:
    """Process every source of ``task`` and write the shard; never raises for a bad source.

    ``progress``: frames posed within each sequence (in-process runs only: it is not sent to workers).
    """
    if task.torch_threads:
        torch.set_num_threads(task.torch_threads)
    result = ShardResult(shard=task.shard)
    records: list[SequenceRecord] = []
    root = Path(task.corpus_root)
    for ref in task.sources:
        try:
            produced = source_records(ref, root, task, progress)
        except SkippedSource as exc:
            result.skipped.append(_report(ref, exc.reason))
            continue
        except MobError as exc:
            result.failed.append(_report(ref, str(exc)))
            continue
        except Exception as exc:  # a bug or an unforeseen input: record it, keep building
            where = traceback.extract_tb(exc.__traceback__)[-1]
            result.failed.append(_report(ref, f"{type(exc).__name__}: {exc} (at {Path(where.filename).name}:{where.lineno})"))
            continue
        if not produced:
            result.skipped.append(_report(ref, "no sequences in file"))
            continue
        records.extend(produced)
        result.done.append({"corpus": ref.corpus, "sha256": ref.sha256, "source_id": ref.source_id,
                            "sequences": len(produced)})
        result.frames += sum(r.motion.num_frames for r in produced)
    if records:
        result.entry = write_shard(task.store, task.shard, records, task.storage_options)
    return result
