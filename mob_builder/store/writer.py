"""Writing MOB stores: create the root, write one shard per task, commit shards (driver only)."""

from __future__ import annotations

import contextlib
import datetime as _dt
import math
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import zarr

from mob_builder import __version__
from mob_builder.conventions import TARGET_FPS
from mob_builder.errors import StoreError, StoreWriteError
from mob_builder.record import SequenceRecord, VoxelSpec
from mob_builder.store.lock import StoreLock
from mob_builder.store.reader import open_root
from mob_builder.store.schema import (
    ATTR_INDEX,
    ATTR_META,
    ATTR_REPORT,
    ATTR_SHARD,
    ATTR_VERSION,
    BITS_CHUNK,
    FRAME_CHUNK,
    FRAME_COLUMNS,
    FRAME_GROUP,
    OCCUPANCY_BITS,
    OCCUPANCY_GROUP,
    READABLE_VERSIONS,
    SCHEMA_VERSION,
    SEQUENCE_CHUNK,
    SEQUENCE_COLUMNS,
    SEQUENCE_GROUP,
    SHARDS_GROUP,
    Column,
    stored_name,
)
from mob_builder.store.text import encode_text

#: Codec of every chunk we write. zstd's content checksum (xxhash of the decoded bytes, 4 bytes
#: a chunk) makes any damaged chunk fail to decode instead of reading as wrong numbers. Chosen
#: over a crc32c codec because it is part of the zstd frame: readers that decode zstd through
#: libzstd (zarr-python via numcodecs, tensorstore, zarrs) verify it by default, with no further
#: codec to support. Stores written before say ``checksum: false`` and read as before.
COMPRESSOR = zarr.codecs.ZstdCodec(level=3, checksum=True)
#: Array settings of the shard arrays: chunks equal to the fill value are stored too, so a
#: missing chunk file means damage (zarr would read it as zeros). Shards so written say
#: ``all_chunks_stored`` in their ``mob_shard`` attributes (``validate`` then requires each).
ARRAY_CONFIG = {"write_empty_chunks": True}

CONVENTIONS = {
    "up": "+z",
    "handedness": "right",
    "units": "m",
    "fps": round(TARGET_FPS),  # an integer in the attribute, as every store has it
    "rotations": "axis-angle (rad), parent-local",
    "occupancy": "True = solid scene (space the body never entered)",
    "occupancy_packing": "numpy.packbits, bitorder big, C order (x slowest, z fastest)",
    "joint_order": "SMPL 22 body joints",
}


def now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


@contextlib.contextmanager
def store_writes(store: object, what: str) -> Iterator[None]:
    """Turn an ``OSError`` while writing ``what`` into the store into :class:`StoreWriteError`.

    A full disk, a read-only or permission-denied store or a quota is the environment's
    failure, not the source's: the run stops and nothing is recorded against any source.
    """
    try:
        yield
    except OSError as exc:
        raise StoreWriteError.from_os_error(store, what, exc) from exc


def _location(root: zarr.Group) -> str:
    """The store's location (a local path or URL, as :func:`store_location` gives it)."""
    from mob_builder.store.reader import location_of

    return location_of(root)


def _fresh(root: zarr.Group) -> zarr.Group:
    """The root group re-read from the store: a ``Group`` caches the attributes it was opened
    with, and rewriting them from that cache would drop what other commits wrote since."""
    return zarr.open_group(store=root.store, path=root.path, mode="r+", zarr_format=3)


def create_or_open_store(path: str | Path, spec: VoxelSpec, storage_options: dict | None = None) -> zarr.Group:
    """Open the store at ``path`` (a local path or fsspec URL, see :mod:`mob_builder.store.location`)
    for building, creating it (schema v2) if needed.

    An existing store must have a schema version this package reads (it is extended in its own
    version: ``mob-builder upgrade`` rewrites v1 as v2) and the same voxel spec; mixing units in
    one store is refused (build into another ``--out``).
    """
    path = str(path)
    try:
        root = open_root(path, "a", storage_options)
    except OSError as exc:
        raise StoreWriteError.from_os_error(path, "the store's root group", exc) from exc
    except Exception as exc:
        raise StoreError(f"{path}: cannot open or create a Zarr v3 group here: {exc}") from exc
    attrs = root.attrs.asdict()
    if ATTR_VERSION not in attrs:
        if len(list(root.keys())) > 0:
            raise StoreError(f"{path}: exists and is not a MOB store (no {ATTR_VERSION} attribute)")
        with store_writes(path, "the new store's root attributes"):
            root.attrs.update({
                ATTR_VERSION: SCHEMA_VERSION,
                ATTR_META: {"conventions": CONVENTIONS, "voxel_spec": spec.to_dict(), "created": now(),
                            "builder_version": __version__},
                ATTR_INDEX: {"shards": []},
                ATTR_REPORT: {"failed": [], "skipped": [], "runs": []},
            })
            root.require_group(SHARDS_GROUP)
        return root
    if attrs[ATTR_VERSION] not in READABLE_VERSIONS:
        raise StoreError(f"{path}: schema version {attrs[ATTR_VERSION]}, this builder writes "
                         f"{', '.join(map(str, READABLE_VERSIONS))}")
    stored = attrs.get(ATTR_META, {}).get("voxel_spec", {})
    wanted = spec.to_dict()
    for key in ("unit", "padding", "fps"):
        if key in stored and not math.isclose(stored[key], wanted[key]):
            raise StoreError(f"{path}: built with {key}={stored[key]}, asked for {wanted[key]}; "
                             "use another --out for a different voxel spec")
    return root


def write_array(group: zarr.Group, name: str, values: np.ndarray, dims: tuple[str, ...], chunk_rows: int,
                dtype: str | None = None, units: str | None = None, doc: str | None = None) -> zarr.Array:
    """Write ``values`` as array ``name`` of ``group``: every array of a store goes through here.

    Chunks of ``chunk_rows`` rows (fewer for a short array, at least 1) and whole trailing
    dimensions, all chunks in one shard file; checksummed :data:`COMPRESSOR`,
    :data:`ARRAY_CONFIG`, dimension names ``dims``. ``dtype`` "str" (a text column of a schema v1
    store, zarr-python's ``string`` type) is one unsharded chunk of variable-length strings.
    ``units``/``doc`` become the ``units`` and ``description`` attributes when given.
    """
    rows = values.shape[0]
    # attributes go in with the metadata: one zarr.json write per array (a request each, on S3)
    described = {"units": units or "", "description": doc or ""} if units is not None or doc is not None else None
    if dtype == "str":
        array = group.create_array(name, shape=(rows,), dtype=str, chunks=(max(rows, 1),), compressors=COMPRESSOR,
                                   dimension_names=dims, config=ARRAY_CONFIG, attributes=described)
    else:
        chunks = (max(min(rows, chunk_rows), 1),) + values.shape[1:]
        shards = (chunks[0] * max(1, math.ceil(rows / chunks[0])),) + values.shape[1:]
        array = group.create_array(name, shape=values.shape, dtype=dtype or values.dtype, chunks=chunks,
                                   shards=shards, compressors=COMPRESSOR, dimension_names=dims, config=ARRAY_CONFIG,
                                   attributes=described)
    if rows:
        array[...] = values
    return array


def write_column(group: zarr.Group, column: Column, values: np.ndarray, chunk_rows: int,
                 attrs: bool = True, version: int = SCHEMA_VERSION) -> zarr.Array:
    """:func:`write_array` of a schema column: its name, dtype and dimension names, and (with
    ``attrs``) its units and meaning as attributes, as schema ``version`` stores it (a text column
    of v2: ``<name>.utf8``, UTF-8 bytes ``[S, L]``, :mod:`mob_builder.store.text`)."""
    described = {"units": column.units, "doc": column.doc} if attrs else {}
    if column.dtype == "str" and version >= 2:
        if attrs:
            described["doc"] = f"{column.doc} (UTF-8 bytes, zero-padded to the longest row)"
        return write_array(group, stored_name(column.name, version), encode_text(values, column.name),
                           column.dims + ("byte",), chunk_rows, "uint8", **described)
    return write_array(group, column.name, values, column.dims, chunk_rows, column.dtype, **described)


def sequence_rows(records: Sequence[SequenceRecord]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """Column arrays for ``records``: (sequence columns, frame columns, packed occupancy bytes)."""
    counts = np.array([r.motion.num_frames for r in records], dtype=np.int64)
    packed = [np.packbits(r.scene.reshape(-1)) for r in records]
    nbytes = np.array([p.size for p in packed], dtype=np.int64)
    width = max([16] + [r.motion.betas.shape[0] for r in records])
    betas = np.zeros((len(records), width), dtype=np.float32)
    for i, r in enumerate(records):
        betas[i, : r.motion.betas.shape[0]] = r.motion.betas
    info = [r.info for r in records]
    seq = {
        "sequence_id": np.array([i["sequence_id"] for i in info], dtype=object),
        "corpus": np.array([r.motion.corpus for r in records], dtype=object),
        "source_path": np.array([r.motion.source for r in records], dtype=object),
        "source_sha256": np.array([i["source_sha256"] for i in info], dtype=object),
        "person": np.array([r.motion.person for r in records], dtype=np.int32),
        "capture": np.array([i["capture"] for i in info], dtype=object),
        "body_model": np.array([i["body_model"] for i in info], dtype=object),
        "family": np.array([r.motion.family for r in records], dtype=object),
        "gender": np.array([r.motion.gender for r in records], dtype=object),
        "fps": np.array([r.motion.fps for r in records], dtype=np.float32),
        "source_fps": np.array([r.motion.meta.get("source_fps", r.motion.fps) for r in records], dtype=np.float64),
        "frame_offset": np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64),
        "frame_count": counts,
        "occ_offset": np.concatenate([[0], np.cumsum(nbytes)[:-1]]).astype(np.int64),
        "occ_nbytes": nbytes,
        "occ_shape": np.array([r.grid.shape for r in records], dtype=np.int32).reshape(-1, 3),
        "occ_origin": np.array([r.grid.origin for r in records], dtype=np.float64).reshape(-1, 3),
        "occ_unit": np.array([r.grid.unit for r in records], dtype=np.float64),
        "num_betas": np.array([r.motion.betas.shape[0] for r in records], dtype=np.int32),
        "betas": betas,
        "floor_shift": np.array([i.get("floor_shift", 0.0) for i in info], dtype=np.float32),
        "foot_rest_height": np.array([i["foot_rest_height"] for i in info], dtype=np.float32).reshape(-1, 4),
        "mirrored": np.array([bool(i.get("mirrored", False)) for i in info], dtype=bool),
        "mirror_of": np.array([i.get("mirror_of", "") for i in info], dtype=object),
        "split": np.array([i["split"] for i in info], dtype=object),
    }
    frames = {
        "poses": np.concatenate([r.motion.poses for r in records]).astype(np.float32),
        "trans": np.concatenate([r.motion.trans for r in records]).astype(np.float32),
        "joints": np.concatenate([r.joints for r in records]).astype(np.float32),
    }
    bits = np.concatenate(packed) if packed else np.zeros(0, np.uint8)
    return seq, frames, bits


def write_shard(store_path: str | Path, name: str, records: Sequence[SequenceRecord],
                storage_options: dict | None = None) -> dict:
    """Write ``records`` as shard ``shards/<name>`` of the store at ``store_path`` (a
    :func:`~mob_builder.store.location.store_location`) in the store's schema version, and return
    its index entry.

    Called by one task per shard. A leftover group of the same name (an interrupted earlier
    attempt) is replaced. The shard is not part of the store until the driver commits it.
    An ``OSError`` of the store (full disk...) raises :class:`StoreWriteError`.
    """
    if not records:
        raise ValueError("a shard needs at least one sequence")
    with store_writes(store_path, f"shard {SHARDS_GROUP}/{name}"):
        return _write_shard(store_path, name, records, storage_options)


def _write_shard(store_path: str | Path, name: str, records: Sequence[SequenceRecord],
                 storage_options: dict | None) -> dict:
    root = open_root(str(store_path), "r+", storage_options)
    version = int(root.attrs.asdict().get(ATTR_VERSION, SCHEMA_VERSION))
    shards = root.require_group(SHARDS_GROUP)
    if name in shards:
        del shards[name]
    group = shards.create_group(name)
    seq, frames, bits = sequence_rows(records)
    seq_group = group.create_group(SEQUENCE_GROUP)
    for column in SEQUENCE_COLUMNS:
        write_column(seq_group, column, seq[column.name], SEQUENCE_CHUNK, version=version)
    frame_group = group.create_group(FRAME_GROUP)
    for column in FRAME_COLUMNS:
        write_column(frame_group, column, frames[column.name], FRAME_CHUNK)
    occ_group = group.create_group(OCCUPANCY_GROUP)
    write_array(occ_group, OCCUPANCY_BITS, bits, ("byte",), BITS_CHUNK, "uint8", units="bits",
                doc="np.packbits of each C-order bool scene volume (True = solid)")
    entry = {
        "name": name,
        "sequences": len(records),
        "frames": int(frames["poses"].shape[0]),
        "occupancy_bytes": int(bits.size),
        "corpora": sorted({r.motion.corpus for r in records}),
        "created": now(),
    }
    marker = dict(entry, complete=True, all_chunks_stored=True)
    if version >= 2:  # v1 shards record no version (readers take an absent one as 1)
        marker["schema_version"] = version
    group.attrs.update({ATTR_SHARD: marker})  # written last
    return entry


def commit_shards(root: zarr.Group, entries: Sequence[dict], failed: Sequence[dict] = (),
                  skipped: Sequence[dict] = ()) -> None:
    """Driver only, holding the store's writer lock: list finished shards (and report entries)
    in the root, in one atomic write merged into the attributes as stored now."""
    what = f"the index (committing {', '.join(e['name'] for e in entries)})" if entries else "the build report"
    with store_writes(_location(root), what):
        _commit_shards(_fresh(root), entries, failed, skipped)


def _commit_shards(root: zarr.Group, entries: Sequence[dict], failed: Sequence[dict],
                   skipped: Sequence[dict]) -> None:
    attrs = root.attrs.asdict()
    index = dict(attrs.get(ATTR_INDEX, {"shards": []}))
    known = {e["name"] for e in index["shards"]}
    index["shards"] = list(index["shards"]) + [e for e in entries if e["name"] not in known]
    index["sequences"] = int(sum(e["sequences"] for e in index["shards"]))
    index["frames"] = int(sum(e["frames"] for e in index["shards"]))
    report = dict(attrs.get(ATTR_REPORT, {"failed": [], "skipped": [], "runs": []}))
    if failed:
        done = {(f["corpus"], f["sha256"]) for f in failed}
        report["failed"] = [f for f in report.get("failed", []) if (f["corpus"], f["sha256"]) not in done] + list(failed)
    if skipped:
        seen = {(s["corpus"], s["sha256"]) for s in report.get("skipped", [])}
        report["skipped"] = list(report.get("skipped", [])) + [s for s in skipped if (s["corpus"], s["sha256"]) not in seen]
    root.attrs.update({ATTR_INDEX: index, ATTR_REPORT: report})


def forget_failures(root: zarr.Group, keys: set[tuple[str, str]]) -> None:
    """Driver only, holding the writer lock: drop report failures for (corpus, sha256) that
    have now been ingested (merged into the attributes as stored now)."""
    with store_writes(_location(root), "the build report"):
        root = _fresh(root)
        report = dict(root.attrs.asdict().get(ATTR_REPORT, {}))
        before = report.get("failed", [])
        after = [f for f in before if (f["corpus"], f["sha256"]) not in keys]
        if len(after) != len(before):
            report["failed"] = after
            root.attrs.update({ATTR_REPORT: report})


def record_run(root: zarr.Group, run: dict) -> None:
    """Driver only, holding the writer lock: append ``run`` to the build report's runs."""
    with store_writes(_location(root), "the build report"):
        root = _fresh(root)
        report = dict(root.attrs.asdict().get(ATTR_REPORT, {}))
        report["runs"] = list(report.get("runs", [])) + [run]
        root.attrs.update({ATTR_REPORT: report})


def remove_orphans(root: zarr.Group, lock: StoreLock) -> list[str]:
    """Driver only: delete shard groups that no index entry lists (interrupted writes).

    Only under an exclusive writer ``lock``: an unlisted shard may otherwise be another live
    writer's shard in flight. Without one (URL stores, file systems without ``flock``) nothing
    is removed; readers ignore unlisted shards anyway.
    """
    if not lock.exclusive:
        return []
    if not lock.held or lock.location != _location(root):
        raise StoreError(f"{_location(root)}: leftover shards may only be removed while holding the writer lock")
    with store_writes(_location(root), "removing leftover shards"):
        root = _fresh(root)
        listed = {e["name"] for e in root.attrs.asdict().get(ATTR_INDEX, {}).get("shards", [])}
        shards = root.require_group(SHARDS_GROUP)
        orphans = [name for name in shards.group_keys() if name not in listed]
        for name in orphans:
            del shards[name]
    return orphans
