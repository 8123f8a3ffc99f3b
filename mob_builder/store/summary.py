"""``mob-builder info``: what a store holds, in numbers."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from mob_builder.store.reader import MobStore, volume_bytes
from mob_builder.store.schema import OCCUPANCY_BITS, OCCUPANCY_GROUP
from mob_builder.store.validate import describe_error

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.int64)


def solid_voxels(bits: np.ndarray) -> int:
    """Number of set bits (solid voxels) in packed bytes; packing pads with zeros."""
    return int(_POPCOUNT[np.asarray(bits, dtype=np.uint8)].sum())


def disk_bytes(path: str) -> int | None:
    """Bytes of the files under a local store (None for a URL or a missing folder)."""
    if "://" in path:
        return None
    root = Path(path)
    if not root.is_dir():
        return None
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def summarize(path: str, storage_options: dict | None = None) -> dict:
    """Counts of the store at ``path`` (a local path or fsspec URL). Shards whose sequence table or
    occupancy cannot be read are listed under ``unreadable_shards`` (shard, reason) and left out of
    every count."""
    store = MobStore(path, storage_options)
    per_corpus: dict[str, dict] = defaultdict(lambda: defaultdict(float))
    splits: dict[str, int] = defaultdict(int)
    free_m3 = []
    unreadable = []
    for name in store.shard_names:
        # a damaged shard is reported, not fatal: the summary covers the shards that read
        try:
            table = store.sequence_table(name)
            bits = np.asarray(store.shard(name)[f"{OCCUPANCY_GROUP}/{OCCUPANCY_BITS}"][...])
        except Exception as exc:
            unreadable.append({"shard": name, "reason": describe_error(exc)})
            continue
        for i in range(len(table["sequence_id"])):
            corpus = str(table["corpus"][i])
            stats = per_corpus[corpus]
            stats["sequences"] += 1
            stats["mirrored"] += bool(table["mirrored"][i])
            stats["frames"] += int(table["frame_count"][i])
            stats["hours"] += int(table["frame_count"][i]) / float(table["fps"][i]) / 3600.0
            splits[str(table["split"][i])] += 1
            voxels = int(np.prod(table["occ_shape"][i]))
            free = voxels - solid_voxels(bits[volume_bytes(table, i)])
            free_m3.append(free * float(table["occ_unit"][i]) ** 3)
    report = store.report
    return {
        "store": path,
        "schema_version": store.attrs.get("mob_schema_version"),
        "voxel_spec": store.meta.get("voxel_spec", {}),
        "shards": len(store.shard_names),
        "sequences": int(sum(s["sequences"] for s in per_corpus.values())),
        "frames": int(sum(s["frames"] for s in per_corpus.values())),
        "hours": float(sum(s["hours"] for s in per_corpus.values())),
        "corpora": {c: {k: (round(v, 4) if k == "hours" else int(v)) for k, v in s.items()} for c, s in sorted(per_corpus.items())},
        "splits": dict(splits),
        "free_space_m3": {"mean": float(np.mean(free_m3)) if free_m3 else 0.0,
                          "min": float(np.min(free_m3)) if free_m3 else 0.0,
                          "max": float(np.max(free_m3)) if free_m3 else 0.0},
        "unreadable_shards": unreadable,
        "failed": report.get("failed", []),
        "skipped": report.get("skipped", []),
        "runs": len(report.get("runs", [])),
        "disk_bytes": disk_bytes(path),
    }


def format_summary(summary: dict, failures: bool = False) -> str:
    spec = summary["voxel_spec"]
    lines = [
        f"MOB store {summary['store']} (schema v{summary['schema_version']}, unit {spec.get('unit')} m, "
        f"{spec.get('fps')} FPS)",
        f"  {summary['shards']} shards, {summary['sequences']} sequences, {summary['frames']} frames, "
        f"{summary['hours']:.2f} h of motion",
    ]
    if summary["disk_bytes"] is not None:
        lines.append(f"  {summary['disk_bytes'] / 1e6:.1f} MB on disk")
    free = summary["free_space_m3"]
    lines.append(f"  free space per sequence: mean {free['mean']:.2f} m^3 (min {free['min']:.2f}, max {free['max']:.2f})")
    lines.append("  splits: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["splits"].items())))
    lines.append(f"  {'corpus':<12} {'sequences':>9} {'mirrored':>8} {'frames':>9} {'hours':>7}")
    for corpus, s in summary["corpora"].items():
        lines.append(f"  {corpus:<12} {s['sequences']:>9} {s['mirrored']:>8} {s['frames']:>9} {s['hours']:>7.2f}")
    for item in summary.get("unreadable_shards", []):
        lines.append(f"  UNREADABLE shard {item['shard']}: {item['reason']} (its sequences are not in the counts above; "
                     "`mob-builder validate` lists the damage, `mob-builder repair` drops the shard)")
    lines.append(f"  build report: {len(summary['failed'])} failed, {len(summary['skipped'])} skipped sources, "
                 f"{summary['runs']} runs")
    shown = summary["failed"] if failures else summary["failed"][:5]
    for f in shown:
        lines.append(f"    FAILED {f['corpus']}/{f['source_id']}: {f['reason']}")
    if not failures and len(summary["failed"]) > 5:
        lines.append(f"    ... {len(summary['failed']) - 5} more (--failures lists all)")
    return "\n".join(lines)


def content_hash(path) -> dict:
    """What a model was trained or evaluated on, as a fingerprint of the store at ``path`` (or an open ``MobStore``):
    ``content_hash`` (sha256 over the schema version and every sequence's id, source sha256,
    split and frame count, in id order: the same sequences give the same hash whatever the
    sharding), and ``sequences`` / ``train`` / ``test`` counts."""
    import hashlib

    store = path if isinstance(path, MobStore) else MobStore(path)
    table = store.table
    rows = sorted(zip(map(str, table["sequence_id"]), map(str, table["source_sha256"]), map(str, table["split"]),
                      (int(n) for n in table["frame_count"])))
    digest = hashlib.sha256(f"mob-schema-{store.attrs.get('mob_schema_version')}\n".encode())
    for row in rows:
        digest.update(("\t".join(map(str, row)) + "\n").encode())
    splits = [r[2] for r in rows]
    return {"content_hash": digest.hexdigest(), "sequences": len(rows), "train": splits.count("train"),
            "test": splits.count("test")}
