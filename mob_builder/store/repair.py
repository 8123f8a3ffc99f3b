"""``mob-builder repair``: make a damaged store consistent again by dropping what cannot be read.

A committed shard is *lost* when its group is missing or does not open, was never marked
complete, or any array of its motion part (``sequence/``, ``frame/``, ``occupancy/``) is
missing or cannot be read (a chunk that fails its checksum or does not decode, a truncated,
empty or missing chunk file): its index entry is dropped, its files deleted, and build-report
entries of its sources removed. Its sources are then no longer "already in store", so a
rerun of ``mob-builder ingest`` over the same corpus folder re-ingests exactly those files.
A shard whose motion reads but whose ``windows`` part does not keeps its motion and loses
only its windows (``mob-builder windows`` rebuilds them). The store's normalisation
statistics are recomputed from the remaining shards (or removed, for ``windows`` to rebuild,
when some shards now lack windows).

Values that read but are implausible (``validate``'s range checks) are not repaired: they
come from a source or a writer, not from damaged files, and need a person's look.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from mob_builder.store.lock import DEFAULT_LOCK_TIMEOUT, StoreLock
from mob_builder.store.reader import MobStore, open_root
from mob_builder.store.schema import ATTR_INDEX, ATTR_REPORT, SEQUENCE_GROUP, SHARDS_GROUP, shard_version, stored_name
from mob_builder.store.validate import decode_text_columns, describe_error, read_arrays, read_shard, read_windows


@dataclass
class LostShard:
    """A shard repair drops: why, and what it held."""

    name: str
    reason: str  # the first problem found, "<array path>: <reason>"
    sequences: int  # as the index lists it
    sequence_ids: list[str] | None  # None: the shard's sequence ids cannot be read
    sources: set[tuple[str, str]] = field(default_factory=set)  # (corpus, sha256) that could be read


@dataclass
class RepairResult:
    store: str
    dry_run: bool
    lost: list[LostShard] = field(default_factory=list)
    windows_dropped: list[tuple[str, str]] = field(default_factory=list)  # (shard, reason)
    report_entries_removed: int = 0
    stats: str = ""  # what happened to the store's normalisation statistics
    notes: list[str] = field(default_factory=list)  # clean-up steps that failed (harmless leftovers)

    @property
    def changed(self) -> bool:
        return bool(self.lost or self.windows_dropped)


def _first_problem(problems, shard: str) -> str:
    """``<array>: <reason>`` of the first problem, the array relative to ``shards/<shard>``."""
    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
    where = problems[0].where.removeprefix(f"{SHARDS_GROUP}/{shard}").lstrip("/")
    return f"{where + ': ' if where else ''}{problems[0].message}{more}"


def _lost_shard(root, entry: dict, problems) -> LostShard:
    """What a lost shard held, as far as its sequence columns can still be read."""
    name = entry["name"]
    ids, sources = None, set()
    try:
        group = root[f"{SHARDS_GROUP}/{name}/{SEQUENCE_GROUP}"]
    except Exception:
        group = None
    if group is not None:
        try:
            version = shard_version(root[f"{SHARDS_GROUP}/{name}"].attrs.asdict())
        except Exception:
            version = 1
        read = read_arrays(group, [stored_name(c, version) for c in ("sequence_id", "corpus", "source_sha256")],
                           f"{SHARDS_GROUP}/{name}")
        read.values = {f"{SEQUENCE_GROUP}/{k}": v for k, v in read.values.items()}
        read.arrays = {f"{SEQUENCE_GROUP}/{k}": v for k, v in read.arrays.items()}
        decode_text_columns(read, version, f"{SHARDS_GROUP}/{name}")
        read.values = {k.split("/", 1)[1]: v for k, v in read.values.items()}
        if "sequence_id" in read.values:
            ids = [str(v) for v in read.values["sequence_id"]]
        if "corpus" in read.values and "source_sha256" in read.values:
            sources = set(zip(map(str, read.values["corpus"]), map(str, read.values["source_sha256"])))
    return LostShard(name, _first_problem(problems, name), int(entry.get("sequences", 0)), ids, sources)


def scan_store(store: MobStore) -> RepairResult:
    """Find the lost shards and the unreadable windows parts of ``store`` (reads every array)."""
    result = RepairResult(store=store.path, dry_run=True)
    for entry in store.index:
        _, read = read_shard(store.root, entry["name"])
        if read.problems:
            result.lost.append(_lost_shard(store.root, entry, read.problems))
        elif "windows" in entry:
            _, windows = read_windows(store.root, entry)
            if windows.problems:
                result.windows_dropped.append((entry["name"], _first_problem(windows.problems, entry["name"])))
    return result


def repair_store(path: str, dry_run: bool = False, lock_timeout: float = DEFAULT_LOCK_TIMEOUT,
                 storage_options: dict | None = None) -> RepairResult:
    """Drop the lost shards and unreadable windows of the store at ``path`` (see the module).

    ``dry_run`` only reports. Raises :class:`~mob_builder.errors.StoreError` when ``path`` is
    not a readable MOB store. The index and build report are rewritten in one write, before
    anything is deleted: an interruption leaves at worst unlisted shard folders, which the
    next ingest removes.
    """
    if dry_run:
        return scan_store(MobStore(path, storage_options))
    # scanning, the index rewrite and every delete run under the writer lock: no ingest or
    # windows build commits while repair works
    with StoreLock(path, f"mob-builder repair {path}", lock_timeout, storage_options=storage_options):
        store = MobStore(path, storage_options)
        result = scan_store(store)
        result.dry_run = False
        if result.changed:
            _apply(store.location, result, storage_options)
    return result


def _apply(path: str, result: RepairResult, storage_options: dict | None = None) -> None:
    from mob_builder.store.windows import ROOT_STATS_ATTR, stats_group, windows_group, write_store_stats

    root = open_root(path, "r+", storage_options)
    attrs = root.attrs.asdict()  # read again: what is committed now is what we rewrite
    lost = {s.name for s in result.lost}
    no_windows = {name for name, _ in result.windows_dropped}
    index = dict(attrs.get(ATTR_INDEX, {"shards": []}))
    window_groups = {e["name"]: windows_group(e) for e in index["shards"] if "windows" in e}
    had_windows = any("windows" in e for e in index["shards"] if e["name"] in lost | no_windows)
    index["shards"] = [{k: v for k, v in e.items() if not (k == "windows" and e["name"] in no_windows)}
                       for e in index["shards"] if e["name"] not in lost]
    index["sequences"] = int(sum(e["sequences"] for e in index["shards"]))
    index["frames"] = int(sum(e["frames"] for e in index["shards"]))
    report = dict(attrs.get(ATTR_REPORT, {"failed": [], "skipped": [], "runs": []}))
    sources = set().union(*(s.sources for s in result.lost))
    for key in ("failed", "skipped"):
        kept = [f for f in report.get(key, []) if (f.get("corpus"), f.get("sha256")) not in sources]
        result.report_entries_removed += len(report.get(key, [])) - len(kept)
        report[key] = kept
    root.attrs.update({ATTR_INDEX: index, ATTR_REPORT: report})

    shards = root[SHARDS_GROUP]
    for name in sorted(lost):
        try:
            if name in shards:
                del shards[name]
        except Exception as exc:
            result.notes.append(f"could not delete shards/{name} ({describe_error(exc)}); the next ingest removes it")
    for name in sorted(no_windows):
        try:
            group, group_name = shards[name], window_groups.get(name, "windows")
            if group_name in group:
                del group[group_name]
        except Exception as exc:
            result.notes.append(f"could not delete shards/{name}/{window_groups.get(name, 'windows')} "
                                f"({describe_error(exc)})")

    if not had_windows:
        result.stats = "unchanged"
    elif index["shards"] and all("windows" in e for e in index["shards"]):
        summary = write_store_stats(root)
        result.stats = f"recomputed over the {len(index['shards'])} remaining shards ({summary['train_windows']} train windows)"
    else:
        stats = stats_group(attrs)
        if stats in root:
            del root[stats]
        if ROOT_STATS_ATTR in root.attrs:
            del root.attrs[ROOT_STATS_ATTR]
        result.stats = "removed (`mob-builder windows` rebuilds them once every shard has windows)"


def format_repair(result: RepairResult) -> str:
    """What repair did (or, with ``dry_run``, would do), one line per shard and lost sequence."""
    verb = "would drop" if result.dry_run else "dropped"
    if not result.changed:
        return f"{result.store}: every committed shard reads; nothing to repair"
    lost_sequences = sum(s.sequences for s in result.lost)
    parts = [f"{verb} {len(result.lost)} unreadable shards ({lost_sequences} sequences lost)"] if result.lost else []
    if result.windows_dropped:
        parts.append(f"{verb} the unreadable windows of {len(result.windows_dropped)} shards")
    lines = [f"{result.store}: " + "; ".join(parts)]
    for shard in result.lost:
        lines.append(f"  {verb} shards/{shard.name}: {shard.reason}")
        if shard.sequence_ids is None:
            lines.append(f"    lost {shard.sequences} sequences (their ids cannot be read; count from the index)")
        for sid in shard.sequence_ids or []:
            lines.append(f"    lost {sid}")
    for name, reason in result.windows_dropped:
        lines.append(f"  {verb} the windows of shards/{name}: {reason}")
    if result.dry_run:
        lines.append("nothing changed (--dry-run)")
        return "\n".join(lines)
    lines.append(f"  removed {result.report_entries_removed} build-report entries of lost sources; "
                 f"statistics {result.stats}")
    lines += [f"  note: {note}" for note in result.notes]
    if result.lost:
        lines.append("Rerun `mob-builder ingest` over the same corpus folders to re-ingest the lost sources.")
    if result.windows_dropped:
        lines.append("Run `mob-builder windows` to rebuild the dropped windows.")
    return "\n".join(lines)


__all__ = ["LostShard", "RepairResult", "format_repair", "repair_store", "scan_store"]
