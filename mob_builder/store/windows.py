"""Store I/O of training windows: write, commit, read names of and check the ``windows`` part of
each shard and the root statistics (the windows themselves are computed by
:func:`mob_builder.canonical.windows.sequence_windows`).

Arrays: the window, run and statistics columns of :mod:`mob_builder.store.schema`
(``mob-builder schema`` prints them as a table). Attributes ``mob_windows``:
feature_layout_version, contact rule, grid (cells, cell size), counts, ``complete: true``
(written last). The store root gets ``stats/`` (mean and std per feature over all train windows)
once every shard has windows.

Group names. A shard's index entry names its windows group (``windows.group``) and the root
attribute ``mob_window_stats`` names the statistics group (``group``); an absent name means
``windows`` / ``stats``, so stores written before names existed read unchanged. A first build
writes ``windows``; a rebuild writes ``windows.<6 hex>`` beside the committed group, so that
readers keep the committed windows until one atomic root write switches the index to the new
group, and only then is the old group deleted (the statistics likewise, then copied back to
``stats``). Every reader looks the names up with :func:`windows_group` and :func:`stats_group`;
groups of those names that nothing references are leftovers of an interrupted run, removed by
:func:`remove_leftover_groups` at the start of the next one.
"""

from __future__ import annotations

import hashlib
import json
import re
import secrets
from collections.abc import Mapping

import numpy as np
import zarr
from zarr.core.sync import sync

from mob_builder.canonical.features import FEATURE_LAYOUT_VERSION
from mob_builder.canonical.occupancy import CELL_SIZE, CELLS, PACKED_BYTES
from mob_builder.canonical.volumes import SceneVolumes
from mob_builder.canonical.windows import sequence_windows
from mob_builder.errors import StoreError
from mob_builder.store.reader import frame_rows, open_root, read_sequence_column, volume_bytes
from mob_builder.store.schema import (
    ATTR_INDEX,
    ATTR_WINDOWS,
    FEATURES,
    FRAME_GROUP,
    OCCUPANCY_BITS,
    OCCUPANCY_GROUP,
    ROOT_STATS_ATTR,
    RUN_COLUMNS,
    SEQUENCE_GROUP,
    SHARDS_GROUP,
    STATS_GROUP,
    WINDOW_CHUNK,
    WINDOWS_GROUP,
    Column,
    shard_version,
    stats_columns,
    window_columns,
)
from mob_builder.store.validate import check_frames
from mob_builder.store.writer import now, write_column

#: width of each feature vector (x, h, y), from the schema's window columns
FEATURE_WIDTHS = {c.name: c.tail[0] for c in window_columns() if c.name in FEATURES}
#: legal names of a shard's windows group and of the root statistics group: the default, or the
#: default plus a dot and 6 hex digits (a rebuild); anything else in the index is refused, so a
#: crafted name cannot point a reader outside its shard ("../other/windows")
_WINDOWS_NAME = re.compile(r"windows(\.[0-9a-f]{6})?")
_STATS_NAME = re.compile(r"stats(\.[0-9a-f]{6})?")


def windows_group(entry: Mapping) -> str:
    """Name of the windows group of the shard whose index entry is ``entry`` (``windows`` when the
    entry names none, as in stores written before group names). :class:`StoreError` for a name
    that is not ``windows`` or ``windows.<6 hex>``."""
    name = (entry.get("windows") or {}).get("group", WINDOWS_GROUP)
    if not isinstance(name, str) or not _WINDOWS_NAME.fullmatch(name):
        raise StoreError(f"shard {entry.get('name')!r}: index names windows group {name!r} "
                         "(expected 'windows' or 'windows.<6 hex digits>')")
    return name


def stats_group(attrs: Mapping) -> str:
    """Name of the root statistics group given the root attributes ``attrs`` (``stats`` when
    ``mob_window_stats`` names none). :class:`StoreError` for an illegal name."""
    name = (attrs.get(ROOT_STATS_ATTR) or {}).get("group", STATS_GROUP)
    if not isinstance(name, str) or not _STATS_NAME.fullmatch(name):
        raise StoreError(f"root attribute {ROOT_STATS_ATTR} names statistics group {name!r} "
                         "(expected 'stats' or 'stats.<6 hex digits>')")
    return name


def windows_digest(entries: list[Mapping]) -> str:
    """Fingerprint of the windows the index lists (each shard's name and windows summary, which
    holds its group name and build time); the statistics record the one they were computed from,
    so a run that committed windows but died before the statistics is detected and finished."""
    built = sorted((e["name"], e["windows"]) for e in entries if e.get("windows"))
    return hashlib.sha256(json.dumps(built, sort_keys=True, default=str).encode()).hexdigest()[:16]


def open_for_windows(store_path: str, storage_options: dict | None = None) -> zarr.Group:
    """The root group of the store at ``store_path`` (a local path or fsspec URL), opened for a
    windows run (read-write)."""
    return open_root(store_path, "r+", storage_options)


def _fresh_name(default: str, taken: set[str]) -> str:
    """A ``<default>.<6 hex>`` name not in ``taken``."""
    while True:
        name = f"{default}.{secrets.token_hex(3)}"
        if name not in taken:
            return name


def _reopen(root: zarr.Group) -> zarr.Group:
    """``root`` opened again: zarr caches a group's attributes when it is opened, and the index
    must be merged into what is on disk now, not into what it was when the run began."""
    return zarr.open_group(store=root.store, path=root.path, mode="r+", zarr_format=3)


def _children(group: zarr.Group) -> list[str]:
    """Names under ``group`` as stored (also a half-deleted child whose zarr.json is gone, which
    zarr's own listing no longer reports)."""
    async def collect():
        return [key async for key in group.store.list_dir(group.path)]
    return sync(collect())


def _delete(group: zarr.Group, name: str) -> None:
    del group[name]  # removes whatever is stored under the name; nothing there is no error


def _array(group: zarr.Group, column: Column, values: np.ndarray) -> None:
    """Write ``values`` as schema ``column`` of a windows or statistics group (no attributes: the
    windows arrays have never carried them)."""
    write_column(group, column, np.asarray(values, dtype=column.dtype), WINDOW_CHUNK, attrs=False)


def build_shard_windows(store_path: str, shard: str, soft_contacts: bool = False,
                        storage_options: dict | None = None) -> dict:
    """Compute and write the windows group of ``shards/<shard>`` from the shard's stored sequences;
    return its summary (the index entry's ``windows``, plus ``shard``).

    The group is ``windows`` when the index lists no windows for the shard, else a new
    ``windows.<6 hex>`` beside the committed one, which stays untouched (readers keep using it
    until :func:`commit_windows` switches the index). A leftover of the chosen name is replaced.
    """
    root = open_for_windows(store_path, storage_options)
    group = root[f"{SHARDS_GROUP}/{shard}"]
    entry = next((e for e in root.attrs.asdict()[ATTR_INDEX]["shards"] if e["name"] == shard), {"name": shard})
    if entry.get("windows"):
        target = _fresh_name(WINDOWS_GROUP, set(_children(group)))
    else:
        target = WINDOWS_GROUP
    seq = group[SEQUENCE_GROUP]
    version = shard_version(group.attrs.asdict())
    table = {k: read_sequence_column(seq, k, version, f"{store_path}: {SHARDS_GROUP}/{shard}/{SEQUENCE_GROUP}/{k}")
             for k in ("frame_offset", "frame_count", "occ_offset", "occ_nbytes", "occ_shape", "occ_origin",
                       "occ_unit", "foot_rest_height", "mirrored", "split")}
    frames = {k: np.asarray(group[FRAME_GROUP][k][...]) for k in ("poses", "trans", "joints")}
    # corrupt or implausible motion must not become windows and statistics that then pass
    check_frames(frames, f"{store_path}: {SHARDS_GROUP}/{shard}", table["frame_offset"])
    joints_all, poses_all = frames["joints"], frames["poses"]
    bits = np.asarray(group[f"{OCCUPANCY_GROUP}/{OCCUPANCY_BITS}"][...])
    merged: dict[str, list] = {}
    runs = []
    offset = 0
    for row in range(len(table["frame_offset"])):
        rows = frame_rows(table, row)
        volume = SceneVolumes.from_numpy(bits[volume_bytes(table, row)], [0], [table["occ_shape"][row]],
                                         [table["occ_origin"][row]], [table["occ_unit"][row]])
        w = sequence_windows(joints_all[rows], poses_all[rows], table["foot_rest_height"][row], volume, soft_contacts)
        if not w["runs"]:
            continue
        count = w["x"].shape[0]
        for key, value in w.items():
            if key != "runs":
                merged.setdefault(key, []).append(value)
        merged.setdefault("sequence", []).append(np.full(count, row, np.int32))
        merged.setdefault("mirrored", []).append(np.full(count, bool(table["mirrored"][row])))
        merged.setdefault("split", []).append(np.full(count, 1 if str(table["split"][row]) == "test" else 0, np.uint8))
        runs += [(row, phase, offset + start, length) for phase, start, length in w["runs"]]
        offset += count
    arrays = {k: np.concatenate(v) for k, v in merged.items()} if merged else {}
    _delete(group, target)
    wg = group.create_group(target)
    for column in window_columns():
        _array(wg, column, arrays.get(column.name, np.zeros((0,) + column.tail)))
    run_table = np.array(runs, dtype=np.int64).reshape(-1, len(RUN_COLUMNS))
    for i, column in enumerate(RUN_COLUMNS):
        _array(wg, column, run_table[:, i])
    stats = wg.create_group(STATS_GROUP)
    train = arrays.get("split", np.zeros(0, np.uint8)) == 0
    sums = {}
    for key, width in FEATURE_WIDTHS.items():
        values = arrays[key][train].astype(np.float64) if key in arrays else np.zeros((0, width))
        sums[f"{key}_sum"], sums[f"{key}_sumsq"] = values.sum(axis=0), (values**2).sum(axis=0)
    for column in stats_columns():
        _array(stats, column, sums[column.name])
    summary = {"windows": int(offset), "runs": len(runs), "train_windows": int(train.sum()),
               "feature_layout_version": FEATURE_LAYOUT_VERSION}
    created = now()
    wg.attrs.update({ATTR_WINDOWS: dict(summary, contact_rule="soft" if soft_contacts else "hard", cells=CELLS,
                                        cell_size=CELL_SIZE, occupancy_bytes=PACKED_BYTES, created=created,
                                        all_chunks_stored=True, complete=True)})
    return {"shard": shard, **summary, "group": target, "created": created}


def commit_windows(root: zarr.Group, results: list[dict], stats: bool = False) -> dict | None:
    """Driver only: list finished windows groups (``results`` of :func:`build_shard_windows`) in the
    index and, with ``stats``, the store statistics over every listed shard, in ONE atomic write
    of the root attributes; then delete the groups that write made unreferenced.

    The index is re-read just before the write, so entries another writer committed meanwhile
    are kept (without a writer lock, one committed between that read and the write is lost).
    Killed before the write, the store still lists the previous groups (the new ones are
    leftovers); killed after it, the new ones (the old ones are leftovers). Returns the
    statistics summary (``None`` without ``stats``).
    """
    root = _reopen(root)
    attrs = root.attrs.asdict()
    index = dict(attrs[ATTR_INDEX])
    by_name = {r["shard"]: r for r in results}
    replaced = []
    shards = []
    for entry in index["shards"]:
        result = by_name.get(entry["name"])
        if result is None:
            shards.append(entry)
            continue
        if entry.get("windows") and windows_group(entry) != result["group"]:
            replaced.append((entry["name"], windows_group(entry)))
        shards.append(dict(entry, windows={k: v for k, v in result.items() if k != "shard"}))
    index["shards"] = shards
    update: dict = {ATTR_INDEX: index}
    summary = None
    if stats:
        values, count = _pooled_sums(root, shards)
        old = stats_group(attrs) if ROOT_STATS_ATTR in attrs else None
        target = STATS_GROUP if old != STATS_GROUP else _fresh_name(STATS_GROUP, set(_children(root)))
        _write_stats_group(root, target, values)
        summary = {"train_windows": int(count), "feature_layout_version": FEATURE_LAYOUT_VERSION, "created": now(),
                   "windows_digest": windows_digest(shards), "group": target}
        update[ROOT_STATS_ATTR] = summary
    root.attrs.update(update)  # the switch
    shard_groups = root[SHARDS_GROUP]
    for name, group in replaced:
        _delete(shard_groups[name], group)
    if stats:
        if old is not None and old != target:
            _delete(root, old)
        if target != STATS_GROUP:
            # back to the documented name, the same way: write beside, switch, delete
            _write_stats_group(root, STATS_GROUP, values)
            summary = dict(summary, group=STATS_GROUP)
            root = _reopen(root)
            root.attrs.update({ROOT_STATS_ATTR: summary})
            _delete(root, target)
    return summary


def write_store_stats(root: zarr.Group) -> dict:
    """Driver only: mean and std of x, h, y over every train window, from the shards' sums, written
    beside the previous statistics and switched to atomically (see :func:`commit_windows`)."""
    return commit_windows(root, [], stats=True)


def stats_current(root: zarr.Group) -> bool:
    """Whether the root statistics exist under their documented name and were computed from the
    windows the index lists now (False for stores written before statistics recorded that)."""
    attrs = _reopen(root).attrs.asdict()
    summary = attrs.get(ROOT_STATS_ATTR)
    return (summary is not None and stats_group(attrs) == STATS_GROUP and STATS_GROUP in _children(root)
            and summary.get("windows_digest") == windows_digest(attrs[ATTR_INDEX]["shards"]))


def leftover_groups(root: zarr.Group) -> list[str]:
    """Paths of the windows and statistics groups that the index and root attributes do not name
    (left by an interrupted build or rebuild). Only names a windows build writes (``windows``,
    ``windows.<hex>``, ``stats``, ``stats.<hex>``) are considered; a shard whose entry names an
    illegal group is left alone. Judged by the attributes ``root`` was opened with."""
    attrs = root.attrs.asdict()
    found = []
    shards = set(_children(root[SHARDS_GROUP])) if SHARDS_GROUP in _children(root) else set()
    for entry in attrs.get(ATTR_INDEX, {}).get("shards", []):
        if entry["name"] not in shards:
            continue
        try:
            keep = windows_group(entry) if entry.get("windows") else None
        except StoreError:
            continue
        group = root[f"{SHARDS_GROUP}/{entry['name']}"]
        found += [f"{SHARDS_GROUP}/{entry['name']}/{name}" for name in _children(group)
                  if name != keep and _WINDOWS_NAME.fullmatch(name)]
    try:
        keep = stats_group(attrs) if ROOT_STATS_ATTR in attrs else None
    except StoreError:
        return found
    return found + [name for name in _children(root) if name != keep and _STATS_NAME.fullmatch(name)]


def remove_leftover_groups(root: zarr.Group) -> list[str]:
    """Driver only: delete the groups :func:`leftover_groups` lists; return their paths."""
    root = _reopen(root)
    removed = leftover_groups(root)
    for path in removed:
        parent, _, name = path.rpartition("/")
        _delete(root[parent] if parent else root, name)
    return removed


def _pooled_sums(root: zarr.Group, shards: list[dict]) -> tuple[dict[str, np.ndarray], int]:
    """Mean and std per feature over the train windows of the listed shards that have windows, from
    each shard's sums; and the number of those windows."""
    totals = {k: [np.zeros(w), np.zeros(w)] for k, w in FEATURE_WIDTHS.items()}
    count = 0
    for entry in shards:
        if not entry.get("windows"):
            continue
        stats = root[f"{SHARDS_GROUP}/{entry['name']}/{windows_group(entry)}/{STATS_GROUP}"]
        count += entry["windows"]["train_windows"]
        for key in FEATURE_WIDTHS:
            totals[key][0] += np.asarray(stats[f"{key}_sum"][...])
            totals[key][1] += np.asarray(stats[f"{key}_sumsq"][...])
    values = {}
    for key, (total, total_sq) in totals.items():
        mean = total / max(count, 1)
        values[f"{key}_mean"] = mean.astype(np.float32)
        values[f"{key}_std"] = np.sqrt(np.maximum(total_sq / max(count, 1) - mean**2, 0.0)).astype(np.float32)
    return values, count


def _write_stats_group(root: zarr.Group, name: str, values: dict[str, np.ndarray]) -> None:
    _delete(root, name)  # a leftover of an interrupted run; never the group the root names
    group = root.create_group(name)
    for column in stats_columns(root=True):
        _array(group, column, values[column.name])
