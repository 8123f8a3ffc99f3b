"""Reading MOB stores of schema v1 and v2 (ours; other projects can use any Zarr v3 reader, see the
README section "Reading a store without this package")."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import zarr

from mob_builder.errors import StoreError
from mob_builder.grid import VoxelGrid
from mob_builder.store.location import store_location
from mob_builder.store.schema import (
    ATTR_INDEX,
    ATTR_META,
    ATTR_REPORT,
    ATTR_VERSION,
    FRAME_GROUP,
    OCCUPANCY_BITS,
    OCCUPANCY_GROUP,
    READABLE_VERSIONS,
    SEQUENCE_GROUP,
    SEQUENCE_NAMES,
    SHARDS_GROUP,
    TEXT_NAMES,
    shard_version,
    stored_name,
)
from mob_builder.store.text import as_text, decode_text


def open_root(location: str, mode: str = "r", storage_options: dict | None = None) -> zarr.Group:
    """The root group of the store at ``location`` (a :func:`store_location` result): every open of
    a store's root goes through here, so local paths and fsspec URLs (with their storage options)
    are opened alike."""
    kwargs = {"storage_options": storage_options} if storage_options and "://" in location else {}
    return zarr.open_group(location, mode=mode, zarr_format=3, **kwargs)


def location_of(root: zarr.Group) -> str:
    """Where an opened store lives: its local path, or ``<protocol>://<path>`` of an fsspec store."""
    store = root.store
    local = getattr(store, "root", None)
    if local is not None:
        return str(local)
    fs, path = getattr(store, "fs", None), getattr(store, "path", "")
    if fs is not None:
        protocol = fs.protocol[0] if isinstance(fs.protocol, (tuple, list)) else fs.protocol
        return store_location(f"{protocol}://{path.lstrip('/')}") if protocol not in ("file", "local") else str(path)
    return str(store)


def read_sequence_column(group: zarr.Group, column: str, version: int, what: str = "") -> np.ndarray:
    """Sequence column ``column`` of a shard's ``sequence`` group, stored by schema ``version``, with
    the same values for both: text columns as :data:`~mob_builder.store.text.TEXT_DTYPE` strings.
    ``KeyError`` when the array is missing; ``what`` names it in decoding errors."""
    values = np.asarray(group[stored_name(column, version)][...])
    if column not in TEXT_NAMES:
        return values
    return decode_text(values, what or column) if version >= 2 else as_text(values)


def unpack_volume(bits: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Packed bytes -> ``[X, Y, Z]`` bool volume (inverse of ``np.packbits(volume.ravel())``)."""
    count = int(np.prod(shape))
    return np.unpackbits(np.asarray(bits, dtype=np.uint8), count=count).reshape(shape).astype(bool)


def frame_rows(table: Mapping[str, np.ndarray], row: int) -> slice:
    """Rows of sequence ``row`` in the shard's ``frame/*`` arrays, given its sequence columns
    ``table`` (``frame_offset``, ``frame_count``): the one place that slices a sequence's frames
    out of the concatenated arrays."""
    start = int(table["frame_offset"][row])
    return slice(start, start + int(table["frame_count"][row]))


def volume_bytes(table: Mapping[str, np.ndarray], row: int) -> slice:
    """Bytes of sequence ``row``'s packed volume in the shard's ``occupancy/bits``, given its
    sequence columns ``table`` (``occ_offset``, ``occ_nbytes``)."""
    start = int(table["occ_offset"][row])
    return slice(start, start + int(table["occ_nbytes"][row]))


@dataclass
class StoredSequence:
    """One sequence read back from a store (arrays as described in the schema)."""

    row: dict
    poses: np.ndarray  # [T, 52, 3] rad
    trans: np.ndarray  # [T, 3] m
    joints: np.ndarray  # [T, 22, 3] m
    grid: VoxelGrid
    scene: np.ndarray  # [X, Y, Z] bool, True = solid


class MobStore:
    """A MOB store opened for reading: ``MobStore("mob.zarr")`` or an fsspec URL."""

    def __init__(self, path: str, storage_options: dict | None = None) -> None:
        self.path = str(path)
        self.location = store_location(self.path)
        self.storage_options = storage_options
        try:
            self.root = open_root(self.location, "r", storage_options)
        except Exception as exc:
            raise StoreError(f"{self.path}: not a readable Zarr v3 group ({type(exc).__name__}: {exc})") from exc
        attrs = self.root.attrs.asdict()
        version = attrs.get(ATTR_VERSION)
        if version is None:
            raise StoreError(f"{self.path}: not a MOB store (no {ATTR_VERSION} attribute)")
        if version not in READABLE_VERSIONS:
            raise StoreError(f"{self.path}: schema version {version}; this reader knows "
                             f"{', '.join(map(str, READABLE_VERSIONS))}")
        self.attrs = attrs
        self._versions: dict[str, int] = {}

    @property
    def version(self) -> int:
        """The store's schema version (its root attribute)."""
        return int(self.attrs[ATTR_VERSION])

    def shard_version(self, name: str) -> int:
        """Schema version of shard ``name`` (v1 and v2 shards mix while an upgrade runs)."""
        if name not in self._versions:
            self._versions[name] = shard_version(self.shard(name).attrs.asdict())
        return self._versions[name]

    @property
    def meta(self) -> dict:
        return self.attrs.get(ATTR_META, {})

    @property
    def index(self) -> list[dict]:
        """Committed shards, in commit order."""
        return list(self.attrs.get(ATTR_INDEX, {}).get("shards", []))

    @property
    def report(self) -> dict:
        return self.attrs.get(ATTR_REPORT, {})

    @property
    def shard_names(self) -> list[str]:
        return [entry["name"] for entry in self.index]

    def shard(self, name: str) -> zarr.Group:
        try:
            return self.root[f"{SHARDS_GROUP}/{name}"]
        except KeyError:
            raise StoreError(f"{self.path}: shard {name!r} is listed in the index but missing") from None

    def sequence_table(self, name: str, columns: tuple[str, ...] = SEQUENCE_NAMES) -> dict[str, np.ndarray]:
        """The per-sequence columns of one shard (all rows)."""
        group = self.shard(name)[SEQUENCE_GROUP]
        version = self.shard_version(name)
        out = {}
        for c in columns:
            try:
                out[c] = read_sequence_column(group, c, version, f"{self.path}: shard {name!r} sequence/{c}")
            except KeyError:
                raise StoreError(f"{self.path}: shard {name!r} lacks sequence column "
                                 f"{stored_name(c, version)!r}") from None
        return out

    @cached_property
    def table(self) -> dict[str, np.ndarray]:
        """Per-sequence columns of every committed shard, concatenated, plus ``shard`` and ``row``."""
        parts = [(name, self.sequence_table(name)) for name in self.shard_names]
        if not parts:
            return {c: np.zeros(0) for c in SEQUENCE_NAMES + ("shard", "row")}
        out = {c: np.concatenate([p[c] for _, p in parts]) for c in SEQUENCE_NAMES}
        out["shard"] = np.concatenate([np.full(len(p["sequence_id"]), n, dtype=object) for n, p in parts])
        out["row"] = np.concatenate([np.arange(len(p["sequence_id"])) for _, p in parts])
        return out

    def __len__(self) -> int:
        return int(sum(e["sequences"] for e in self.index))

    def read(self, shard: str, row: int) -> StoredSequence:
        """Motion, joints and scene volume of sequence ``row`` of ``shard``."""
        # a committed shard never changes: its table is read once per open store, not per sequence
        tables = self.__dict__.setdefault("_read_tables", {})
        table = tables.get(shard)
        if table is None:
            table = tables[shard] = self.sequence_table(shard)
        info = {c: table[c][row] for c in table}
        group = self.shard(shard)
        rows = frame_rows(table, row)
        frames = group[FRAME_GROUP]
        bits = group[f"{OCCUPANCY_GROUP}/{OCCUPANCY_BITS}"][volume_bytes(table, row)]
        shape = tuple(int(v) for v in info["occ_shape"])
        grid = VoxelGrid(tuple(info["occ_origin"]), float(info["occ_unit"]), shape)
        return StoredSequence(
            row=info,
            poses=np.asarray(frames["poses"][rows]),
            trans=np.asarray(frames["trans"][rows]),
            joints=np.asarray(frames["joints"][rows]),
            grid=grid,
            scene=unpack_volume(bits, shape),
        )

    def find(self, sequence_id: str) -> tuple[str, int]:
        """(shard, row) of a sequence id."""
        hits = np.nonzero(self.table["sequence_id"] == sequence_id)[0]
        if hits.size == 0:
            raise StoreError(f"{self.path}: no sequence {sequence_id!r}")
        i = int(hits[0])
        return str(self.table["shard"][i]), int(self.table["row"][i])
