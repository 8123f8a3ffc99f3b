"""``mob-builder validate``: check every invariant of the schema on a store."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from mob_builder.conventions import TARGET_FPS
from mob_builder.errors import StoreError
from mob_builder.store.reader import MobStore, unpack_volume
from mob_builder.store.schema import (
    ATTR_SHARD,
    FRAME_COLUMNS,
    FRAME_GROUP,
    OCCUPANCY_BITS,
    OCCUPANCY_GROUP,
    SEQUENCE_COLUMNS,
    SEQUENCE_GROUP,
    SHARDS_GROUP,
)

_SHA = re.compile(r"^[0-9a-f]{64}$")
#: Fraction of stored joint positions that must fall in free (human) voxels of their own
#: volume. The body's joints lie inside the body, so a misaligned or flipped volume fails.
MIN_JOINTS_IN_FREE_SPACE = 0.95


@dataclass
class Problem:
    level: str  # "error" or "warning"
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.level}: {self.where}: {self.message}"


def _dtype_ok(array, column) -> bool:
    if column.dtype == "str":
        return array.dtype.kind in ("U", "O", "T") or str(array.dtype).startswith("<U") or "str" in str(array.dtype).lower()
    return np.dtype(array.dtype) == np.dtype(column.dtype)


def validate_store(path: str, deep: bool = True) -> list[Problem]:
    """All problems found in the store at ``path`` (empty list: valid).

    ``deep`` also unpacks every volume and checks that the stored joints lie in free space.
    """
    problems: list[Problem] = []

    def error(where: str, message: str) -> None:
        problems.append(Problem("error", where, message))

    try:
        store = MobStore(path)
    except StoreError as exc:
        return [Problem("error", path, str(exc))]
    root = store.root
    meta = store.meta
    if "conventions" not in meta or "voxel_spec" not in meta:
        error(path, "root attribute 'mob' lacks conventions or voxel_spec")
    names = store.shard_names
    if len(set(names)) != len(names):
        error(path, "index lists a shard twice")
    present = set(root[SHARDS_GROUP].group_keys()) if SHARDS_GROUP in root else set()
    for orphan in sorted(present - set(names)):
        problems.append(Problem("warning", f"shards/{orphan}", "not in the index (left by an interrupted build; "
                                "ignored by readers, removed by the next build)"))
    seen_ids: dict[str, str] = {}
    seen_sources: dict[tuple, str] = {}
    mirror_links: list[tuple[str, str]] = []
    for entry in store.index:
        name = entry["name"]
        where = f"shards/{name}"
        if name not in present:
            error(where, "listed in the index but missing")
            continue
        group = root[f"{SHARDS_GROUP}/{name}"]
        if not group.attrs.asdict().get(ATTR_SHARD, {}).get("complete"):
            error(where, "shard was never marked complete")
        try:
            seq_group = group[SEQUENCE_GROUP]
            frame_group = group[FRAME_GROUP]
            bits_array = group[f"{OCCUPANCY_GROUP}/{OCCUPANCY_BITS}"]
        except KeyError as exc:
            error(where, f"missing part {exc}")
            continue
        table = {}
        for column in SEQUENCE_COLUMNS:
            if column.name not in seq_group:
                error(where, f"missing sequence column {column.name!r}")
                continue
            array = seq_group[column.name]
            if not _dtype_ok(array, column):
                error(f"{where}/sequence/{column.name}", f"dtype {array.dtype}, expected {column.dtype}")
            table[column.name] = np.asarray(array[...])
        if len(table) != len(SEQUENCE_COLUMNS):
            continue
        count = entry["sequences"]
        for key, values in table.items():
            if values.shape[0] != count:
                error(f"{where}/sequence/{key}", f"{values.shape[0]} rows, index says {count} sequences")
        if any(v.shape[0] != count for v in table.values()):
            continue
        frame_count = table["frame_count"].astype(np.int64)
        if (frame_count < 2).any():
            error(where, "a sequence has fewer than 2 frames")
        expected_offsets = np.concatenate([[0], np.cumsum(frame_count)[:-1]])
        if not np.array_equal(table["frame_offset"], expected_offsets):
            error(where, "frame_offset is not the running sum of frame_count (overlap or gap)")
        total_frames = int(frame_count.sum())
        if total_frames != entry["frames"]:
            error(where, f"sequences hold {total_frames} frames, index says {entry['frames']}")
        frames = {}
        for column in FRAME_COLUMNS:
            if column.name not in frame_group:
                error(where, f"missing frame column {column.name!r}")
                continue
            array = frame_group[column.name]
            if array.shape != (total_frames,) + column.tail:
                error(f"{where}/frame/{column.name}", f"shape {array.shape}, expected {(total_frames,) + column.tail}")
                continue
            values = np.asarray(array[...])
            if not np.isfinite(values).all():
                error(f"{where}/frame/{column.name}", "holds non-finite values")
            frames[column.name] = values
        shapes = table["occ_shape"].astype(np.int64)
        if (shapes < 1).any():
            error(where, "a volume has a non-positive shape")
        needed = (np.prod(shapes, axis=1) + 7) // 8
        if not np.array_equal(table["occ_nbytes"], needed):
            error(where, "occ_nbytes does not match ceil(X*Y*Z/8) of occ_shape")
        expected_occ = np.concatenate([[0], np.cumsum(table["occ_nbytes"])[:-1]])
        if not np.array_equal(table["occ_offset"], expected_occ):
            error(where, "occ_offset is not the running sum of occ_nbytes (overlap or gap)")
        if int(table["occ_nbytes"].sum()) != bits_array.shape[0]:
            error(where, f"occupancy/bits has {bits_array.shape[0]} bytes, volumes need {int(table['occ_nbytes'].sum())}")
        if not (table["occ_unit"] > 0).all() or not np.isfinite(table["occ_origin"]).all():
            error(where, "a volume has a non-positive unit or non-finite origin")
        if not np.allclose(table["fps"], TARGET_FPS):
            error(where, f"stored frame rate is not {TARGET_FPS}")
        for i in range(count):
            sid = str(table["sequence_id"][i])
            at = f"{where} row {i} ({sid})"
            if sid in seen_ids:
                error(at, f"sequence id also in {seen_ids[sid]}")
            seen_ids[sid] = where
            if not _SHA.match(str(table["source_sha256"][i])):
                error(at, "source_sha256 is not 64 hex digits")
            key = (str(table["corpus"][i]), str(table["source_sha256"][i]), int(table["person"][i]),
                   bool(table["mirrored"][i]))
            if key in seen_sources:
                error(at, f"same source, person and mirror flag already stored in {seen_sources[key]} (duplicate)")
            seen_sources[key] = where
            if str(table["split"][i]) not in ("train", "test"):
                error(at, f"split {table['split'][i]!r} is not train or test")
            if bool(table["mirrored"][i]) != bool(str(table["mirror_of"][i])):
                error(at, "mirrored and mirror_of disagree")
            if bool(table["mirrored"][i]):
                mirror_links.append((sid, str(table["mirror_of"][i])))
        if deep and "joints" in frames and not any(p.level == "error" and p.where.startswith(where) for p in problems):
            bits = np.asarray(bits_array[...])
            for i in range(count):
                shape = tuple(int(v) for v in shapes[i])
                off = int(table["occ_offset"][i])
                scene = unpack_volume(bits[off:off + int(table["occ_nbytes"][i])], shape)
                lo = int(table["frame_offset"][i])
                joints = frames["joints"][lo:lo + int(frame_count[i])].reshape(-1, 3)
                index = np.floor((joints - table["occ_origin"][i]) / table["occ_unit"][i]).astype(np.int64)
                inside = ((index >= 0) & (index < np.array(shape))).all(axis=1)
                free = np.zeros(len(index), dtype=bool)
                free[inside] = ~scene[tuple(index[inside].T)]
                if free.mean() < MIN_JOINTS_IN_FREE_SPACE:
                    error(f"{where} row {i} ({table['sequence_id'][i]})",
                          f"only {free.mean():.1%} of joint positions lie in free space: volume and motion disagree")
                if scene.all():
                    error(f"{where} row {i}", "volume is solid everywhere")
    for sid, original in mirror_links:
        if original not in seen_ids:
            error(sid, f"mirror_of {original!r} is not in the store")
    problems += validate_windows(store, deep=deep)
    return problems


def validate_windows(store: MobStore, deep: bool = True) -> list[Problem]:
    """Invariants of the windows group of every shard that the index says has one (the group its
    entry names), of the root statistics, and leftovers of interrupted windows runs (warnings)."""
    from mob_builder.canonical_occupancy import PACKED_BYTES, PackedVolumes
    from mob_builder.features import FEATURE_LAYOUT_VERSION
    from mob_builder.windows import (
        ATTR_WINDOWS,
        FEATURE_WIDTHS,
        ROOT_STATS_ATTR,
        leftover_groups,
        sequence_windows,
        stats_group,
        windows_digest,
        windows_group,
    )

    problems: list[Problem] = []
    with_windows = [e for e in store.index if "windows" in e]
    for entry in with_windows:
        try:
            group_name = windows_group(entry)
        except StoreError as exc:
            problems.append(Problem("error", f"shards/{entry['name']}", str(exc)))
            continue
        where = f"shards/{entry['name']}/{group_name}"
        group = store.root[f"{SHARDS_GROUP}/{entry['name']}"]
        if group_name not in group:
            problems.append(Problem("error", where, "index lists windows but the group is missing"))
            continue
        wg = group[group_name]
        meta = wg.attrs.asdict().get(ATTR_WINDOWS, {})
        if not meta.get("complete"):
            problems.append(Problem("error", where, "windows were never marked complete"))
        if meta.get("feature_layout_version") != FEATURE_LAYOUT_VERSION:
            problems.append(Problem("warning", where, f"feature layout v{meta.get('feature_layout_version')}, this "
                                    f"builder writes v{FEATURE_LAYOUT_VERSION} (run mob-builder windows --force)"))
            continue
        count = int(meta.get("windows", -1))
        widths = dict(FEATURE_WIDTHS, goal_world=None, frame=None, occupancy=PACKED_BYTES)
        for key in ("x", "h", "y", "goal_world", "frame", "occupancy", "sequence", "frame_index", "phase", "step",
                    "mirrored", "split"):
            if key not in wg or wg[key].shape[0] != count:
                problems.append(Problem("error", f"{where}/{key}", f"missing or not {count} rows"))
        if any(p.level == "error" and p.where.startswith(where) for p in problems):
            continue
        for key, width in widths.items():
            if width is not None and wg[key].shape[1] != width:
                problems.append(Problem("error", f"{where}/{key}", f"width {wg[key].shape[1]}, expected {width}"))
        for key in FEATURE_WIDTHS:
            if not np.isfinite(np.asarray(wg[key][...])).all():
                problems.append(Problem("error", f"{where}/{key}", "holds non-finite values"))
        offsets, lengths = np.asarray(wg["run_offset"][...]), np.asarray(wg["run_length"][...])
        if not np.array_equal(offsets, np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(offsets.dtype)) or \
                int(lengths.sum()) != count:
            problems.append(Problem("error", where, "run_offset/run_length do not tile the windows"))
        rows = np.asarray(wg["sequence"][...])
        table = store.sequence_table(entry["name"])
        if rows.size and (rows.max() >= len(table["sequence_id"]) or rows.min() < 0):
            problems.append(Problem("error", where, "a window names a sequence row outside the shard"))
            continue
        frames = np.asarray(wg["frame_index"][...])
        if rows.size and (frames >= table["frame_count"][rows]).any():
            problems.append(Problem("error", where, "a window's frame_index is past its sequence's end"))
        if deep and rows.size:
            # recompute the windows of the shard's first sequence and compare with what is stored
            row = int(rows[0])
            seq = store.read(entry["name"], row)
            volume = PackedVolumes.from_dense([seq.scene], [seq.grid.origin], [seq.grid.unit])
            fresh = sequence_windows(seq.joints, seq.poses, table["foot_rest_height"][row], volume,
                                     meta.get("contact_rule") == "soft")
            mine = rows == row
            for key in ("x", "h", "y"):
                stored = np.asarray(wg[key][...])[mine]
                if stored.shape != fresh[key].shape or not np.allclose(stored, fresh[key], atol=1e-4):
                    problems.append(Problem("error", f"{where}/{key}", f"stored windows of row {row} differ from "
                                            "features recomputed from the stored motion"))
            if not np.array_equal(np.asarray(wg["occupancy"][...])[mine], fresh["occupancy"]):
                problems.append(Problem("error", f"{where}/occupancy", f"stored occupancy of row {row} differs from "
                                        "the canonical occupancy of the stored volume"))
    try:
        stats = stats_group(store.attrs)
    except StoreError as exc:
        return problems + [Problem("error", store.path, str(exc))]
    summary = store.attrs.get(ROOT_STATS_ATTR)
    if with_windows and len(with_windows) == len(store.index):
        if stats not in store.root or summary is None:
            problems.append(Problem("error", stats, "every shard has windows but the store has no statistics"))
        elif summary.get("windows_digest") not in (None, windows_digest(store.index)):
            problems.append(Problem("warning", stats, "statistics were computed from other windows than the index "
                                    "lists (a windows run was interrupted; run mob-builder windows)"))
    elif with_windows:
        problems.append(Problem("warning", stats, f"{len(store.index) - len(with_windows)} shards lack windows "
                                "(run mob-builder windows)"))
    for leftover in leftover_groups(store.root):
        problems.append(Problem("warning", leftover, "windows or statistics group that nothing references (left by "
                                "an interrupted windows run; ignored by readers, removed by the next one)"))
    return problems
