"""``mob-builder build MANIFEST --data-root DIR``: every corpus of the build manifest, one store."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from mob_builder.errors import ManifestError, MobError, StoreBusyError, StoreWriteError
from mob_builder.manifest import corpus_manifests, load_build_manifest
from mob_builder.store.location import is_url, store_location
from mob_builder.store.lock import StoreLock
from mob_builder.store.reader import MobStore
from pipeline.cluster import check_workers_reach
from pipeline.ingest import IngestSummary, ingest
from pipeline.options import BuildOptions, resolve


@dataclass
class CorpusRow:
    corpus: str
    path: str
    status: str  # "built", "missing", "error"
    found: int = 0
    ingested: int = 0
    failed: int = 0
    skipped: int = 0
    sequences: int = 0
    mirrored: int = 0
    frames: int = 0
    hours: float = 0.0
    expected: int = 0
    message: str = ""


@dataclass
class BuildSummary:
    store: str
    rows: list[CorpusRow] = field(default_factory=list)

    @property
    def failed(self) -> int:
        return sum(r.failed for r in self.rows)


def build(manifest_path: str | Path, data_root: str | Path, out: str | Path | None = None,
          options: BuildOptions | None = None, *, only: list[str] | None = None,
          **changes: object) -> BuildSummary:
    """Ingest every corpus of the manifest found under ``data_root``; missing ones are reported.

    ``options`` and keyword ``changes``: as for :func:`pipeline.ingest.ingest`, except that the
    build manifest sets the voxel unit and padding, the test fraction and (unless
    ``body_model`` is given) the body model, and each corpus manifest sets mirroring.

    Holds the store's writer lock for the whole build (``lock_timeout``: see ``ingest``); a
    store that cannot be written stops the build (``StoreWriteError``) instead of failing
    each remaining corpus in turn.
    """
    options = resolve(options, changes)
    manifest_path = Path(manifest_path)
    manifest = load_build_manifest(manifest_path)
    corpora = corpus_manifests(manifest_path.parent / "corpora")
    data_root = Path(data_root).expanduser().resolve()
    if not data_root.is_dir():
        raise MobError(f"--data-root {data_root}: no such folder")
    out = store_location(out or manifest.store)
    check_workers_reach(out, options.workers, options.scheduler)
    so = options.storage_options
    selected = manifest.corpora
    if only:
        unknown = set(only) - {e.name for e in manifest.corpora}
        if unknown:
            raise MobError(f"--only names corpora not in {manifest_path}: {', '.join(sorted(unknown))}")
        selected = [e for e in manifest.corpora if e.name in only]
    try:
        options = options.replace(spec=dataclasses.replace(options.spec, unit=manifest.unit, padding=manifest.padding),
                                  body=options.body(manifest.body_model), test_fraction=manifest.test_fraction)
    except MobError as exc:
        raise ManifestError(f"{manifest_path}: {exc}") from None
    with StoreLock(out, f"mob-builder build {manifest_path}", options.lock_timeout, storage_options=so):
        summary = BuildSummary(store=out)
        for entry in selected:
            info = corpora[entry.name]
            row = CorpusRow(corpus=entry.name, path=entry.path, status="missing", expected=info.expected_sequences)
            folder = data_root / entry.path
            summary.rows.append(row)
            if not folder.is_dir():
                row.message = f"{folder} not found"
                continue
            try:
                result: IngestSummary = ingest(folder, out, info.adapter, options, mirror=info.mirror)
            except (StoreBusyError, StoreWriteError):
                raise  # the store, not this corpus, is at fault
            except MobError as exc:
                row.status, row.message = "error", str(exc)
                continue
            row.status = "built"
            row.found, row.ingested = result.files, result.ingested_files
            row.failed, row.skipped = len(result.failed), len(result.skipped)
        if is_url(out) or Path(out).exists():
            try:
                store = MobStore(out, so)
            except MobError:
                return summary
            table = store.table
            for row in summary.rows:
                mask = table["corpus"] == row.corpus
                row.sequences = int(mask.sum())
                row.mirrored = int((table["mirrored"][mask]).sum())
                row.frames = int(table["frame_count"][mask].sum())
                row.hours = float((table["frame_count"][mask] / table["fps"][mask]).sum() / 3600.0)
                stored_failures = [f for f in store.report.get("failed", []) if f["corpus"] == row.corpus]
                row.failed = max(row.failed, len(stored_failures))
    return summary


def format_build_table(summary: BuildSummary) -> str:
    head = (f"| {'corpus':<10} | {'status':<7} | {'found':>6} | {'ingested':>8} | {'failed':>6} | {'mirrored':>8} | "
            f"{'sequences':>9} | {'frames':>9} | {'hours':>7} | {'paper':>7} |")
    lines = [head, "|" + "|".join("-" * (len(c) + 0) for c in head.split("|")[1:-1]) + "|"]
    for r in summary.rows:
        lines.append(f"| {r.corpus:<10} | {r.status:<7} | {r.found:>6} | {r.ingested:>8} | {r.failed:>6} | "
                     f"{r.mirrored:>8} | {r.sequences:>9} | {r.frames:>9} | {r.hours:>7.2f} | {r.expected:>7} |")
    total = [sum(getattr(r, k) for r in summary.rows) for k in ("found", "ingested", "failed", "mirrored",
                                                                 "sequences", "frames", "hours", "expected")]
    lines.append(f"| {'total':<10} | {'':<7} | {total[0]:>6} | {total[1]:>8} | {total[2]:>6} | {total[3]:>8} | "
                 f"{total[4]:>9} | {total[5]:>9} | {total[6]:>7.2f} | {total[7]:>7} |")
    notes = [f"  {r.corpus}: {r.message}" for r in summary.rows if r.message]
    return "\n".join(lines + (["missing or failed corpora:"] + notes if notes else []))
