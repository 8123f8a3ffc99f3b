"""``mob-builder validate``: check every invariant of the schema on a store.

Every check runs per shard and per array. An array that cannot be read (a chunk that fails
its checksum or does not decode, a truncated, empty or missing chunk file, a deleted shard)
becomes one :class:`Problem` naming the shard, the array and the reason, and validation goes
on with the rest of the store. Values that decode cleanly are range-checked against the
bounds documented in :mod:`mob_builder.store.schema` (:func:`frame_problems`,
:func:`window_problems`).
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from mob_builder.conventions import TARGET_FPS
from mob_builder.errors import StoreError
from mob_builder.store.reader import MobStore, frame_rows, unpack_volume, volume_bytes
from mob_builder.store.schema import (
    ATTR_SHARD,
    ATTR_VERSION,
    ATTR_WINDOWS,
    FEATURES,
    FRAME_COLUMNS,
    FRAME_GROUP,
    MAX_AXIS_ANGLE_RAD,
    MAX_JOINT_FROM_TRANS_M,
    MAX_TRANS_M,
    OCCUPANCY_BITS,
    OCCUPANCY_GROUP,
    READABLE_VERSIONS,
    ROOT_STATS_ATTR,
    ROTATION_6D_TOLERANCE,
    RUN_COLUMNS,
    SEQUENCE_COLUMNS,
    SEQUENCE_GROUP,
    SHARDS_GROUP,
    STATS_GROUP,
    TEXT_NAMES,
    shard_arrays,
    shard_version,
    stats_columns,
    stored_name,
    window_columns,
)
from mob_builder.store.text import as_text, decode_text

_SHA = re.compile(r"^[0-9a-f]{64}$")
#: Fraction of stored joint positions that must fall in free (human) voxels of their own
#: volume. The body's joints lie inside the body, so a misaligned or flipped volume fails.
MIN_JOINTS_IN_FREE_SPACE = 0.95
#: Longest reason quoted from an exception (zarr's messages can hold whole byte strings).
_MAX_REASON = 200


@dataclass
class Problem:
    level: str  # "error" or "warning"
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.level}: {self.where}: {self.message}"


def describe_error(exc: BaseException) -> str:
    """``Type: message`` of an exception on one line, shortened: the reason of a Problem."""
    text = " ".join(str(exc).split())
    if len(text) > _MAX_REASON:
        text = text[:_MAX_REASON - 3] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _dtype_ok(array, column, version: int = 1) -> bool:
    """Whether stored ``array`` has the data type schema ``version`` gives ``column`` (a v2 text
    column: 2-D uint8; a v1 one: zarr-python's ``string`` type)."""
    if column.dtype == "str" and version >= 2:
        return np.dtype(array.dtype) == np.uint8 and len(array.shape) == 2
    if column.dtype == "str":
        return array.dtype.kind in ("U", "O", "T") or str(array.dtype).startswith("<U") or "str" in str(array.dtype).lower()
    return np.dtype(array.dtype) == np.dtype(column.dtype)


def stored_chunk_problem(array, require_all: bool) -> str | None:
    """Why the stored objects of ``array`` cannot all be real data, or None.

    zarr reads a missing chunk (or shard) file, and an empty shard file, as fill values
    without complaint, so their absence is checked here: an empty object is never valid
    encoded data; a missing one is damage only where the writer stored every chunk
    (``require_all``, see ``writer.ARRAY_CONFIG``).
    """
    from zarr.core.sync import sync

    store, prefix = array.store_path.store, array.store_path.path
    grid = [math.ceil(n / c) for n, c in zip(array.shape, array.shards or array.chunks)]
    for coords in itertools.product(*(range(n) for n in grid)):
        key = array.metadata.encode_chunk_key(coords)
        try:
            size = sync(store.getsize(f"{prefix}/{key}" if prefix else key))
        except FileNotFoundError:
            if require_all:
                return f"chunk file {key} is missing (zarr would read it as zeros)"
            continue
        if size == 0:
            return f"chunk file {key} is empty (0 bytes)"
    return None


@dataclass
class GroupRead:
    """Arrays of one zarr group, each read whole: ``values`` and the ``arrays`` themselves
    (metadata) by name, and a problem for every array that is missing or cannot be read."""

    values: dict[str, np.ndarray] = field(default_factory=dict)
    arrays: dict[str, object] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)
    version: int = 1  # schema version of the shard read (read_shard)


def read_arrays(group, names: Iterable[str], where: str, require_all_chunks: bool = False) -> GroupRead:
    """Read the arrays ``names`` (paths relative to ``group``) whole; never raises.

    ``where`` names the group in problems (``shards/<name>``); each problem is one line:
    ``<where>/<array>: missing`` or ``<where>/<array>: cannot read: <Type>: <message>``.
    """
    out = GroupRead()
    for name in names:
        at = f"{where}/{name}"
        try:
            try:  # one metadata read, not a membership test and then a read (each a request on S3)
                array = group[name]
            except KeyError:
                out.problems.append(Problem("error", at, "missing"))
                continue
            damage = stored_chunk_problem(array, require_all_chunks)
            if damage:
                out.problems.append(Problem("error", at, f"cannot read: {damage}"))
                continue
            out.values[name] = np.asarray(array[...])
            out.arrays[name] = array
        except Exception as exc:  # any decode or storage error is a finding about this array
            out.problems.append(Problem("error", at, f"cannot read: {describe_error(exc)}"))
    return out


def decode_text_columns(read: GroupRead, version: int, where: str) -> None:
    """Replace the text columns in ``read`` (stored by schema ``version``) by their strings, keyed
    ``sequence/<name>`` as every other column; a v2 column that does not decode becomes a problem."""
    for name in TEXT_NAMES:
        stored = f"{SEQUENCE_GROUP}/{stored_name(name, version)}"
        key = f"{SEQUENCE_GROUP}/{name}"
        if stored not in read.values:
            continue
        raw = read.values.pop(stored)
        read.arrays[key] = read.arrays.pop(stored)
        try:
            read.values[key] = decode_text(raw, f"{where}/{stored}") if version >= 2 else as_text(raw)
        except StoreError as exc:
            read.problems.append(Problem("error", f"{where}/{stored}", f"cannot decode: {exc}"))


def read_shard(root, name: str) -> tuple[object | None, GroupRead]:
    """Open committed shard ``name`` and read every array of its motion part (as its schema version
    stores them, :func:`~mob_builder.store.schema.shard_arrays`); never raises.

    Returns the shard group (None when it is missing or cannot be opened) and what was read, text
    columns decoded and keyed ``sequence/<name>`` in both versions (``read.version``).
    A shard that does not open, or whose read has problems, is unreadable (``repair`` drops it).
    """
    where = f"{SHARDS_GROUP}/{name}"
    try:
        if name not in root[SHARDS_GROUP]:
            return None, GroupRead(problems=[Problem("error", where, "listed in the index but missing")])
        group = root[f"{SHARDS_GROUP}/{name}"]
        attrs = group.attrs.asdict()
        marker = attrs.get(ATTR_SHARD, {})
        version = shard_version(attrs)
    except Exception as exc:
        return None, GroupRead(problems=[Problem("error", where, f"cannot open: {describe_error(exc)}")])
    read = read_arrays(group, shard_arrays(version), where, require_all_chunks=bool(marker.get("all_chunks_stored")))
    read.version = version
    decode_text_columns(read, version, where)
    if not marker.get("complete"):
        read.problems.insert(0, Problem("error", where, "shard was never marked complete"))
    return group, read


def _first(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(v) for v in np.argwhere(mask)[0])


def _row(row: int, offsets: np.ndarray | None) -> str:
    if offsets is None or not len(offsets):
        return f"row {row}"
    return f"row {row} (sequence row {int(np.searchsorted(offsets, row, side='right')) - 1})"


def frame_problems(frames: Mapping[str, np.ndarray], where: str, frame_offset: np.ndarray | None = None) -> list[Problem]:
    """Finiteness and plausibility of a shard's ``frame/*`` arrays (any subset of them).

    ``frames``: ``poses [N, 52, 3]`` rad, ``trans [N, 3]`` m, ``joints [N, 22, 3]`` m, as
    stored. Bounds (``schema``): ``|trans| <= MAX_TRANS_M``, every joint within
    ``MAX_JOINT_FROM_TRANS_M`` of its frame's ``trans`` (or ``|joints|`` within both bounds
    when ``trans`` is not given), axis-angle norms ``<= MAX_AXIS_ANGLE_RAD``. Each problem
    names ``<where>/frame/<array>``, the first bad row (and, with ``frame_offset``, its
    sequence row) and the value.
    """
    problems: list[Problem] = []
    finite: dict[str, np.ndarray] = {}
    for name in ("poses", "trans", "joints"):
        if name not in frames:
            continue
        values = np.asarray(frames[name])
        at = f"{where}/{FRAME_GROUP}/{name}"
        bad = ~np.isfinite(values)
        if bad.any():
            rows = np.nonzero(bad.reshape(len(values), -1).any(axis=1))[0]
            problems.append(Problem("error", at, f"holds {int(bad.sum())} non-finite values, first at "
                                    f"{_row(int(rows[0]), frame_offset)}"))
        else:
            finite[name] = values
    with np.errstate(over="ignore", invalid="ignore"):
        trans = finite.get("trans")
        if trans is not None and trans.ndim == 2 and trans.shape[1:] == (3,):
            far = np.abs(trans) > MAX_TRANS_M
            if far.any():
                r, k = _first(far)
                problems.append(Problem("error", f"{where}/{FRAME_GROUP}/trans",
                                        f"{_row(r, frame_offset)}: {'xyz'[k]} = {float(trans[r, k]):.6g} m, beyond the "
                                        f"+-{MAX_TRANS_M:g} m bound"))
        joints = finite.get("joints")
        if joints is not None and joints.ndim == 3 and joints.shape[2] == 3:
            if trans is not None and trans.shape == (len(joints), 3):
                reference, what, bound = trans, "from the root translation (frame/trans)", MAX_JOINT_FROM_TRANS_M
            else:  # without trans: as far as a joint can be from the origin
                reference, what = np.zeros((len(joints), 3), np.float32), "from the origin"
                bound = MAX_TRANS_M + MAX_JOINT_FROM_TRANS_M
            far = np.linalg.norm(joints - reference[:, None, :], axis=-1) > bound
            if far.any():
                r, j = _first(far)
                exact = float(np.linalg.norm(joints[r, j].astype(np.float64) - reference[r].astype(np.float64)))
                problems.append(Problem("error", f"{where}/{FRAME_GROUP}/joints",
                                        f"{_row(r, frame_offset)} joint {j} is {exact:.6g} m {what}, beyond the "
                                        f"{bound:g} m bound"))
        poses = finite.get("poses")
        if poses is not None and poses.ndim == 3 and poses.shape[2] == 3:
            norm = np.linalg.norm(poses, axis=-1)
            far = norm > MAX_AXIS_ANGLE_RAD
            if far.any():
                r, j = _first(far)
                exact = float(np.linalg.norm(poses[r, j].astype(np.float64)))
                problems.append(Problem("error", f"{where}/{FRAME_GROUP}/poses",
                                        f"{_row(r, frame_offset)} joint {j}: axis-angle norm {exact:.6g} rad, beyond "
                                        f"the {MAX_AXIS_ANGLE_RAD:.4g} rad bound"))
    return problems


def check_frames(frames: Mapping[str, np.ndarray], where: str, frame_offset: np.ndarray | None = None) -> None:
    """Raise :class:`StoreError` with the first of :func:`frame_problems`, if any.

    For builders that read a shard's frames before deriving data from them (windows):
    ``check_frames({"poses": p, "trans": t, "joints": j}, f"{store}: shards/{name}")``.
    """
    problems = frame_problems(frames, where, frame_offset)
    if problems:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise StoreError(f"{problems[0].where}: {problems[0].message}{more}")


def _rotation_6d_fields() -> dict[str, list[tuple[str, slice]]]:
    """Per windows array (x, h, y): (field, slice) of every 6D rotation field in its layout."""
    from mob_builder.canonical.features import HISTORY_LAYOUT, STATE_LAYOUT, TARGET_LAYOUT

    def fields(layout, base: int = 0, prefix: str = "") -> list[tuple[str, slice]]:
        out = []
        for f in layout.fields:
            s = layout[f.name]
            if f.units == "6D":
                out.append((prefix + f.name, slice(base + s.start, base + s.stop)))
        return out

    state = TARGET_LAYOUT["next_state"]
    return {"x": fields(STATE_LAYOUT), "h": fields(HISTORY_LAYOUT),
            "y": fields(STATE_LAYOUT, state.start, "next_state.") + fields(TARGET_LAYOUT)}


def window_problems(windows: Mapping[str, np.ndarray], where: str) -> list[Problem]:
    """Finiteness of ``windows/{x,h,y}`` and unit, orthogonal 6D rotation columns.

    Each 6D rotation is the first two columns of a rotation matrix (``geometry.matrix_to_rot6d``),
    so both have norm 1 and are orthogonal, to ``ROTATION_6D_TOLERANCE``. A problem names
    ``<where>/<array>``, the feature, the first bad window row and the value.
    """
    problems: list[Problem] = []
    for key, rotations in _rotation_6d_fields().items():
        if key not in windows:
            continue
        values = np.asarray(windows[key])
        at = f"{where}/{key}"
        bad = ~np.isfinite(values)
        if bad.any():
            problems.append(Problem("error", at, f"holds non-finite values, first at window row {_first(bad)[0]}"))
            continue
        if values.ndim != 2:
            continue
        for name, cols in rotations:
            if cols.stop > values.shape[1]:
                continue
            pairs = values[:, cols].astype(np.float64).reshape(len(values), -1, 2, 3)
            norm = np.linalg.norm(pairs, axis=-1)
            dot = np.abs((pairs[..., 0, :] * pairs[..., 1, :]).sum(axis=-1))
            off = (np.abs(norm - 1.0) > ROTATION_6D_TOLERANCE).any(axis=-1) | (dot > ROTATION_6D_TOLERANCE)
            if off.any():
                r, k = _first(off)
                problems.append(Problem("error", at, f"window row {r}: 6D rotation {name}[{k}] has column norms "
                                        f"{norm[r, k, 0]:.6g}, {norm[r, k, 1]:.6g} and dot {dot[r, k]:.3g} "
                                        f"(a rotation has 1, 1 and 0, tolerance {ROTATION_6D_TOLERANCE:g})"))
    return problems


@dataclass
class _Seen:
    """Store-wide state across shards: ids, sources and mirror links seen so far."""

    ids: dict[str, str] = field(default_factory=dict)
    sources: dict[tuple, str] = field(default_factory=dict)
    mirror_links: list[tuple[str, str]] = field(default_factory=list)


def validate_store(path: str, deep: bool = True, storage_options: dict | None = None) -> list[Problem]:
    """All problems found in the store at ``path`` (a local path or fsspec URL; schema v1 or v2)
    (empty list: valid). Never raises.

    ``deep`` also unpacks every volume, checks that the stored joints lie in free space and
    recomputes windows of a sequence per shard.
    """
    try:
        store = MobStore(path, storage_options)
    except StoreError as exc:
        return [Problem("error", path, str(exc))]
    except Exception as exc:
        return [Problem("error", path, f"cannot open: {describe_error(exc)}")]
    problems: list[Problem] = []
    root = store.root
    meta = store.meta
    if "conventions" not in meta or "voxel_spec" not in meta:
        problems.append(Problem("error", path, "root attribute 'mob' lacks conventions or voxel_spec"))
    names = store.shard_names
    if len(set(names)) != len(names):
        problems.append(Problem("error", path, "index lists a shard twice"))
    try:
        present = set(root[SHARDS_GROUP].group_keys()) if SHARDS_GROUP in root else set()
    except Exception as exc:
        problems.append(Problem("error", SHARDS_GROUP, f"cannot list: {describe_error(exc)}"))
        present = set(names)
    for orphan in sorted(present - set(names)):
        problems.append(Problem("warning", f"{SHARDS_GROUP}/{orphan}", "not in the index (left by an interrupted "
                                "build; ignored by readers, removed by the next build)"))
    seen = _Seen()
    for entry in store.index:
        where = f"{SHARDS_GROUP}/{entry['name']}"
        try:
            problems += _check_shard(root, entry, deep, seen)
        except Exception as exc:  # a check itself failed on odd data: report it, go on
            problems.append(Problem("error", where, f"check failed: {describe_error(exc)}"))
    for sid, original in seen.mirror_links:
        if original not in seen.ids:
            problems.append(Problem("error", sid, f"mirror_of {original!r} is not in the store"))
    problems += validate_windows(store, deep=deep)
    return problems


def _check_shard(root, entry: dict, deep: bool, seen: _Seen) -> list[Problem]:
    """Problems of one committed shard (``entry`` of the index)."""
    name = entry["name"]
    where = f"{SHARDS_GROUP}/{name}"
    group, read = read_shard(root, name)
    problems = list(read.problems)
    if group is None:
        return problems

    def error(at: str, message: str) -> None:
        problems.append(Problem("error", at, message))

    store_version = int(root.attrs.get(ATTR_VERSION, 1))
    if read.version not in READABLE_VERSIONS:
        error(where, f"schema version {read.version}; this validator knows {', '.join(map(str, READABLE_VERSIONS))}")
        return problems
    if read.version < store_version:
        error(where, f"a schema v{read.version} shard in a schema v{store_version} store")
    elif read.version > store_version:
        problems.append(Problem("warning", where, f"schema v{read.version} shard in a v{store_version} store: an "
                                "upgrade was interrupted (rerun mob-builder upgrade)"))

    table = {k.split("/", 1)[1]: v for k, v in read.values.items() if k.startswith(SEQUENCE_GROUP + "/")}
    frames = {k.split("/", 1)[1]: v for k, v in read.values.items() if k.startswith(FRAME_GROUP + "/")}
    for column in SEQUENCE_COLUMNS:
        array = read.arrays.get(f"{SEQUENCE_GROUP}/{column.name}")
        if array is not None and not _dtype_ok(array, column, read.version):
            expected = "[S, L] uint8 (UTF-8)" if column.dtype == "str" and read.version >= 2 else column.dtype
            error(f"{where}/{SEQUENCE_GROUP}/{stored_name(column.name, read.version)}",
                  f"dtype {array.dtype}, expected {expected}")
    count = entry["sequences"]
    for key, values in table.items():
        if values.shape[0] != count:
            error(f"{where}/{SEQUENCE_GROUP}/{key}", f"{values.shape[0]} rows, index says {count} sequences")
    complete_table = len(table) == len(SEQUENCE_COLUMNS) and all(v.shape[0] == count for v in table.values())
    if not complete_table:
        # without every sequence column the offsets cannot be checked; the frames still can
        problems += frame_problems(frames, where)
        return problems
    frame_count = table["frame_count"].astype(np.int64)
    if (frame_count < 2).any():
        error(where, "a sequence has fewer than 2 frames")
    expected_offsets = np.concatenate([[0], np.cumsum(frame_count)[:-1]])
    if not np.array_equal(table["frame_offset"], expected_offsets):
        error(where, "frame_offset is not the running sum of frame_count (overlap or gap)")
    total_frames = int(frame_count.sum())
    if total_frames != entry["frames"]:
        error(where, f"sequences hold {total_frames} frames, index says {entry['frames']}")
    for column in FRAME_COLUMNS:
        values = frames.get(column.name)
        if values is not None and values.shape != (total_frames,) + column.tail:
            error(f"{where}/{FRAME_GROUP}/{column.name}", f"shape {values.shape}, expected {(total_frames,) + column.tail}")
            del frames[column.name]
    problems += frame_problems(frames, where, expected_offsets)
    shapes = table["occ_shape"].astype(np.int64)
    if (shapes < 1).any():
        error(where, "a volume has a non-positive shape")
    needed = (np.prod(shapes, axis=1) + 7) // 8
    if not np.array_equal(table["occ_nbytes"], needed):
        error(where, "occ_nbytes does not match ceil(X*Y*Z/8) of occ_shape")
    expected_occ = np.concatenate([[0], np.cumsum(table["occ_nbytes"])[:-1]])
    if not np.array_equal(table["occ_offset"], expected_occ):
        error(where, "occ_offset is not the running sum of occ_nbytes (overlap or gap)")
    bits = read.values.get(f"{OCCUPANCY_GROUP}/{OCCUPANCY_BITS}")
    if bits is not None and int(table["occ_nbytes"].sum()) != bits.shape[0]:
        error(where, f"occupancy/bits has {bits.shape[0]} bytes, volumes need {int(table['occ_nbytes'].sum())}")
    if not (table["occ_unit"] > 0).all() or not np.isfinite(table["occ_origin"]).all():
        error(where, "a volume has a non-positive unit or non-finite origin")
    if not np.allclose(table["fps"], TARGET_FPS):
        error(where, f"stored frame rate is not {TARGET_FPS}")
    for i in range(count):
        sid = str(table["sequence_id"][i])
        at = f"{where} row {i} ({sid})"
        if sid in seen.ids:
            error(at, f"sequence id also in {seen.ids[sid]}")
        seen.ids[sid] = where
        if not _SHA.match(str(table["source_sha256"][i])):
            error(at, "source_sha256 is not 64 hex digits")
        key = (str(table["corpus"][i]), str(table["source_sha256"][i]), int(table["person"][i]),
               bool(table["mirrored"][i]))
        if key in seen.sources:
            error(at, f"same source, person and mirror flag already stored in {seen.sources[key]} (duplicate)")
        seen.sources[key] = where
        if str(table["split"][i]) not in ("train", "test"):
            error(at, f"split {table['split'][i]!r} is not train or test")
        if bool(table["mirrored"][i]) != bool(str(table["mirror_of"][i])):
            error(at, "mirrored and mirror_of disagree")
        if bool(table["mirrored"][i]):
            seen.mirror_links.append((sid, str(table["mirror_of"][i])))
    if deep and "joints" in frames and bits is not None and not any(p.level == "error" for p in problems):
        from mob_builder.canonical.volumes import voxel_index

        for i in range(count):
            shape = tuple(int(v) for v in shapes[i])
            scene = unpack_volume(bits[volume_bytes(table, i)], shape)
            joints = frames["joints"][frame_rows(table, i)].reshape(-1, 3)
            index = voxel_index(joints, table["occ_origin"][i], table["occ_unit"][i])
            inside = ((index >= 0) & (index < np.array(shape))).all(axis=1)
            free = np.zeros(len(index), dtype=bool)
            free[inside] = ~scene[tuple(index[inside].T)]
            if free.mean() < MIN_JOINTS_IN_FREE_SPACE:
                error(f"{where} row {i} ({table['sequence_id'][i]})",
                      f"only {free.mean():.1%} of joint positions lie in free space: volume and motion disagree")
            if scene.all():
                error(f"{where} row {i}", "volume is solid everywhere")
    return problems


def window_array_names() -> tuple[str, ...]:
    """Arrays of a shard's windows part (the schema's window and run columns, then the shard's
    statistics sums), read whole by :func:`validate_windows` (and ``repair``)."""
    return (tuple(c.name for c in window_columns() + RUN_COLUMNS)
            + tuple(f"{STATS_GROUP}/{c.name}" for c in stats_columns()))


def read_windows(root, entry: dict) -> tuple[object | None, GroupRead]:
    """Open the windows group that index ``entry`` names and read its arrays; never raises.

    The group is None when the shard or its windows group is missing or does not open (the
    problem says which); otherwise ``read`` holds the arrays of :func:`window_array_names` that
    could be read, and a problem for each that could not.
    """
    from mob_builder.store.windows import windows_group

    name = entry["name"]
    try:
        group_name = windows_group(entry)
    except StoreError as exc:
        return None, GroupRead(problems=[Problem("error", f"{SHARDS_GROUP}/{name}", str(exc))])
    where = f"{SHARDS_GROUP}/{name}/{group_name}"
    try:
        shard = root[f"{SHARDS_GROUP}/{name}"]
        if group_name not in shard:
            return None, GroupRead(problems=[Problem("error", where, "index lists windows but the group is missing")])
        group = shard[group_name]
        every_chunk = bool(group.attrs.asdict().get(ATTR_WINDOWS, {}).get("all_chunks_stored"))
    except Exception as exc:
        return None, GroupRead(problems=[Problem("error", where, f"cannot open: {describe_error(exc)}")])
    return group, read_arrays(group, window_array_names(), where, require_all_chunks=every_chunk)


def validate_windows(store: MobStore, deep: bool = True) -> list[Problem]:
    """Invariants of the windows group of every shard that the index says has one (the group its
    entry names), of the root statistics, and leftovers of interrupted windows runs (warnings)."""
    from mob_builder.store.windows import leftover_groups, stats_group, windows_digest

    problems: list[Problem] = []
    with_windows = [e for e in store.index if "windows" in e]
    for entry in with_windows:
        where = f"{SHARDS_GROUP}/{entry['name']}"
        try:
            shard_open = entry["name"] in store.root[SHARDS_GROUP]
        except Exception:
            shard_open = False
        if not shard_open:
            continue  # the shard check has reported it
        try:
            problems += _check_windows(store, entry, deep)
        except Exception as exc:
            problems.append(Problem("error", where, f"check failed: {describe_error(exc)}"))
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


def _check_windows(store: MobStore, entry: dict, deep: bool) -> list[Problem]:
    from mob_builder.canonical.features import layout_version_problem
    from mob_builder.canonical.volumes import SceneVolumes
    from mob_builder.canonical.windows import sequence_windows
    from mob_builder.store.windows import windows_group

    name = entry["name"]
    group, read = read_windows(store.root, entry)
    problems = list(read.problems)
    if group is None:
        return problems
    where = f"{SHARDS_GROUP}/{name}/{windows_group(entry)}"
    meta = group.attrs.asdict().get(ATTR_WINDOWS, {})
    if not meta.get("complete"):
        problems.append(Problem("error", where, "windows were never marked complete"))
    stale = layout_version_problem(meta.get("feature_layout_version"), "windows")
    if stale:
        problems.append(Problem("warning", where, f"{stale} (run mob-builder windows --force)"))
        return problems
    wg = read.values
    count = int(meta.get("windows", -1))
    for column in window_columns():
        if column.name in wg and wg[column.name].shape[0] != count:
            problems.append(Problem("error", f"{where}/{column.name}", f"{wg[column.name].shape[0]} rows, "
                                    f"expected {count}"))
    if any(p.level == "error" for p in problems):
        return problems
    for column in window_columns():  # the widths the layouts and the grid fix
        if column.name in FEATURES + ("occupancy",) and wg[column.name].shape[1] != column.tail[0]:
            problems.append(Problem("error", f"{where}/{column.name}", f"width {wg[column.name].shape[1]}, "
                                    f"expected {column.tail[0]}"))
    if any(p.level == "error" for p in problems):
        return problems
    problems += window_problems(wg, where)
    offsets, lengths = wg["run_offset"], wg["run_length"]
    if not np.array_equal(offsets, np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(offsets.dtype)) or \
            int(lengths.sum()) != count:
        problems.append(Problem("error", where, "run_offset/run_length do not tile the windows"))
    rows = wg["sequence"]
    try:
        table = store.sequence_table(name)
    except Exception:
        return problems  # the shard check names the unreadable sequence columns
    if rows.size and (rows.max() >= len(table["sequence_id"]) or rows.min() < 0):
        problems.append(Problem("error", where, "a window names a sequence row outside the shard"))
        return problems
    frames = wg["frame_index"]
    if rows.size and (frames >= table["frame_count"][rows]).any():
        problems.append(Problem("error", where, "a window's frame_index is past its sequence's end"))
    if deep and rows.size:
        # recompute the windows of the shard's first sequence and compare with what is stored
        row = int(rows[0])
        try:
            seq = store.read(name, row)
        except Exception:
            return problems  # the shard check names the motion array that cannot be read
        volume = SceneVolumes.from_dense([seq.scene], [seq.grid.origin], [seq.grid.unit])
        fresh = sequence_windows(seq.joints, seq.poses, table["foot_rest_height"][row], volume,
                                 meta.get("contact_rule") == "soft")
        mine = rows == row
        for key in ("x", "h", "y"):
            stored = wg[key][mine]
            if stored.shape != fresh[key].shape or not np.allclose(stored, fresh[key], atol=1e-4):
                problems.append(Problem("error", f"{where}/{key}", f"stored windows of row {row} differ from "
                                        "features recomputed from the stored motion"))
        if not np.array_equal(wg["occupancy"][mine], fresh["occupancy"]):
            problems.append(Problem("error", f"{where}/occupancy", f"stored occupancy of row {row} differs from "
                                    "the canonical occupancy of the stored volume"))
    return problems
