"""``mob-builder upgrade STORE``: rewrite a schema v1 store as v2, in place, shard by shard.

Only the text columns differ between the versions (:mod:`mob_builder.store.schema`), so a shard
is upgraded by writing its v2 text arrays (``sequence/<name>.utf8``) beside the v1 ones, reading
them back to check they decode to the same strings, then rewriting the shard's ``mob_shard``
attribute with ``schema_version: 2`` (one write of the shard's ``zarr.json``: the shard's
commit), and only then deleting the v1 arrays. Readers take each shard in the version it records,
so a run killed at any point leaves a store that reads and validates; the next run skips the
shards already committed, rewrites any half-written v2 arrays and deletes the v1 arrays a killed
run left. Once every committed shard is v2 the root's ``mob_schema_version`` becomes 2. Shard
names, windows and statistics are untouched, so training resumes on an upgraded store exactly
as before.

The whole run holds the store's writer lock (:mod:`mob_builder.store.lock`).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np

from mob_builder.errors import StoreError
from mob_builder.store.lock import DEFAULT_LOCK_TIMEOUT, StoreLock
from mob_builder.store.reader import MobStore, open_root
from mob_builder.store.schema import (
    ATTR_SHARD,
    ATTR_VERSION,
    SCHEMA_VERSION,
    SEQUENCE_CHUNK,
    SEQUENCE_COLUMNS,
    SEQUENCE_GROUP,
    SHARDS_GROUP,
    shard_version,
    stored_name,
)
from mob_builder.store.text import as_text, decode_text
from mob_builder.store.writer import store_writes, write_column


@dataclass
class UpgradeResult:
    store: str
    upgraded: list[str] = field(default_factory=list)  # shards rewritten by this run
    already: int = 0  # shards that were v2 before this run
    cleaned: list[str] = field(default_factory=list)  # v1 arrays a killed run left beside committed v2 ones
    version_before: int = 1
    version_after: int = 1


def _text_columns():
    return [c for c in SEQUENCE_COLUMNS if c.dtype == "str"]


def upgrade_shard(shard_group, where: str) -> bool:
    """Upgrade one shard group to v2 (see the module); False when it already was."""
    seq = shard_group[SEQUENCE_GROUP]
    attrs = shard_group.attrs.asdict()
    if shard_version(attrs) >= 2:
        return False
    texts = {}
    for column in _text_columns():
        try:
            texts[column.name] = as_text(seq[column.name][...])
        except KeyError:
            raise StoreError(f"{where}: v1 text column {SEQUENCE_GROUP}/{column.name} is missing") from None
    for column in _text_columns():
        name = stored_name(column.name, 2)
        if name in seq:
            del seq[name]  # a half-written array of a killed run
        write_column(seq, column, np.asarray(texts[column.name]), SEQUENCE_CHUNK, version=2)
        back = decode_text(np.asarray(seq[name][...]), f"{where}/{SEQUENCE_GROUP}/{name}")
        if back.tolist() != texts[column.name].tolist():
            raise StoreError(f"{where}/{SEQUENCE_GROUP}/{name}: reads back different text than was written")
    marker = dict(attrs.get(ATTR_SHARD) or {}, schema_version=2)
    shard_group.attrs.update({ATTR_SHARD: marker})  # the shard's commit
    _drop_v1_columns(shard_group)
    return True


def _drop_v1_columns(shard_group) -> list[str]:
    """Delete the v1 text arrays of a shard that is committed as v2; return their names."""
    seq = shard_group[SEQUENCE_GROUP]
    gone = []
    for column in _text_columns():
        if column.name in seq:
            del seq[column.name]
            gone.append(column.name)
    return gone


def upgrade_store(path: str, lock_timeout: float = DEFAULT_LOCK_TIMEOUT, storage_options: dict | None = None,
                  progress: bool = False) -> UpgradeResult:
    """Upgrade the store at ``path`` (local path or fsspec URL) to schema v2; resumable (module).

    :class:`StoreError` when it is not a MOB store of a version this package reads;
    :class:`~mob_builder.errors.StoreBusyError` when another writer holds it."""
    from tqdm import tqdm

    with StoreLock(path, f"mob-builder upgrade {path}", lock_timeout, storage_options=storage_options):
        store = MobStore(path, storage_options)
        result = UpgradeResult(store=store.path, version_before=store.version)
        root = open_root(store.location, "r+", storage_options)
        with store_writes(store.location, "the upgraded shards"):
            bar = tqdm(store.shard_names, desc="upgrade", unit="shard", disable=not progress, file=sys.stderr)
            for name in bar:
                where = f"{store.path}: {SHARDS_GROUP}/{name}"
                try:
                    group = root[f"{SHARDS_GROUP}/{name}"]
                except KeyError:
                    raise StoreError(f"{where}: listed in the index but missing (run mob-builder repair "
                                     "first)") from None
                if upgrade_shard(group, where):
                    result.upgraded.append(name)
                else:
                    result.already += 1
                    result.cleaned += [f"{name}/{SEQUENCE_GROUP}/{c}" for c in _drop_v1_columns(group)]
            bar.close()
            if store.version < SCHEMA_VERSION:
                root = open_root(store.location, "r+", storage_options)  # attributes as stored now
                root.attrs.update({ATTR_VERSION: SCHEMA_VERSION})
        result.version_after = SCHEMA_VERSION
    return result


def format_upgrade(result: UpgradeResult) -> str:
    """One line of what :func:`upgrade_store` did."""
    cleaned = f", removed {len(result.cleaned)} v1 arrays left by an interrupted run" if result.cleaned else ""
    if not result.upgraded and result.version_before == result.version_after:
        return f"{result.store}: already schema v{result.version_after} ({result.already} shards){cleaned}"
    return (f"{result.store}: schema v{result.version_before} -> v{result.version_after}: upgraded "
            f"{len(result.upgraded)} shards, {result.already} already v2{cleaned}")
