"""Damaged stores: corruption is detected and named (shard, array, reason), never a traceback,
and `mob-builder repair` makes a damaged store consistent and extendable again."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from mob_builder.store.reader import MobStore
from mob_builder.store.validate import validate_store
from pipeline.cli import app
from pipeline.ingest import ingest


@pytest.fixture(scope="module")
def built(walk_corpus, bare_store):
    """A three-shard store (one walk per shard, no windows) and its corpus folder (conftest's)."""
    return walk_corpus, bare_store


@pytest.fixture(scope="module")
def windowed(walk_store):
    """The same store with windows and statistics."""
    return walk_store


def copy_of(src: Path, tmp_path: Path) -> tuple[Path, list[str]]:
    dst = tmp_path / "copy.zarr"
    shutil.copytree(src, dst)
    return dst, MobStore(str(dst)).shard_names


def chunk_file(store: Path, shard: str, array: str) -> Path:
    files = sorted(p for p in (store / "shards" / shard / array / "c").rglob("*") if p.is_file())
    assert len(files) == 1, files
    return files[0]


def damage(store: Path, shard: str, how: str, array: str = "frame/joints") -> None:
    """Damage one array of one shard on disk, the way disks and careless users do."""
    if how == "delete_shard":
        shutil.rmtree(store / "shards" / shard)
        return
    path = chunk_file(store, shard, array)
    data = bytearray(path.read_bytes())
    if how == "flip":  # 8 bytes in the middle of the chunk data (the shard index is at the end)
        middle = len(data) // 3
        data[middle:middle + 8] = bytes(b ^ 0xFF for b in data[middle:middle + 8])
        path.write_bytes(bytes(data))
    elif how == "truncate":
        path.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "delete_chunk":
        path.unlink()
    else:
        raise ValueError(how)


def errors_of(store: Path, deep: bool = True) -> list[str]:
    return [str(p) for p in validate_store(str(store), deep=deep) if p.level == "error"]


def run_cli(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    assert "Traceback" not in result.output
    return result


def zstd_codecs(node):
    if isinstance(node, dict):
        if node.get("name") == "zstd":
            yield node
        for value in node.values():
            yield from zstd_codecs(value)
    elif isinstance(node, list):
        for value in node:
            yield from zstd_codecs(value)


def test_written_chunks_carry_checksums_that_reading_verifies(built, tmp_path):
    store, shards = copy_of(built[1], tmp_path)
    metas = [json.loads(p.read_text()) for p in (store / "shards").rglob("zarr.json")]
    codecs = [c for meta in metas if meta["node_type"] == "array" for c in zstd_codecs(meta)]
    assert codecs and all(c["configuration"]["checksum"] is True for c in codecs)

    # plain zarr (no MOB code) refuses the damaged chunk instead of returning wrong numbers
    damage(store, shards[0], "flip")
    array = zarr.open_array(str(store / "shards" / shards[0] / "frame" / "joints"), mode="r")
    with pytest.raises(Exception, match="checksum"):
        array[...]

    # a store written before (zstd without checksum) still reads and validates
    old = tmp_path / "old.zarr"
    shutil.copytree(built[1], old)
    frames = zarr.open_group(str(old / "shards" / shards[1] / "frame"), mode="r+")
    joints = np.asarray(frames["joints"][...])
    del frames["joints"]
    frames.create_array("joints", data=joints, chunks=joints.shape, compressors=zarr.codecs.ZstdCodec(level=3))
    meta = json.loads((old / "shards" / shards[1] / "frame" / "joints" / "zarr.json").read_text())
    assert [c["configuration"]["checksum"] for c in zstd_codecs(meta)] == [False]
    assert errors_of(old) == []
    np.testing.assert_array_equal(MobStore(str(old)).read(shards[1], 0).joints, joints)


@pytest.mark.parametrize("how, source", [("flip", "built"), ("truncate", "built"), ("empty", "built"),
                                         ("delete_chunk", "built"), ("delete_shard", "windowed")])
def test_damage_is_one_problem_naming_shard_and_array_and_validation_goes_on(request, tmp_path, how, source):
    fixture = request.getfixturevalue(source)
    store, (bad, good, other) = copy_of(fixture[1] if source == "built" else fixture, tmp_path)
    zarr.open_array(str(store / "shards" / other / "frame" / "trans"), mode="r+")[3] = np.nan
    damage(store, bad, how)

    errors = errors_of(store)
    named = [e for e in errors if bad in e]
    assert len(named) == 1, errors
    assert ("missing" in named[0]) if how == "delete_shard" else (f"shards/{bad}/frame/joints: cannot read" in named[0])
    assert not [e for e in errors if good in e], errors  # the healthy shard stays clean
    assert [e for e in errors if f"shards/{other}/frame/trans" in e and "non-finite" in e], errors  # still checked

    result = run_cli("validate", store)
    assert result.exit_code == 1
    assert len(result.output.strip().splitlines()) == 3, result.output  # two problems and the verdict


@pytest.mark.parametrize("how", ["truncate", "delete_shard"])
def test_info_reports_unreadable_shards_and_summarises_the_rest(built, tmp_path, how):
    store, (bad, *_) = copy_of(built[1], tmp_path)
    table = MobStore(str(store)).table
    rest = int(table["frame_count"][table["shard"] != bad].sum())  # the frames of the two readable shards
    damage(store, bad, how, array="sequence/frame_count")
    result = run_cli("info", store)
    assert result.exit_code == 0, result.output
    assert f"UNREADABLE shard {bad}" in result.output
    assert f"2 sequences, {rest} frames" in result.output
    summary = json.loads(run_cli("info", store, "--json").output)
    assert [u["shard"] for u in summary["unreadable_shards"]] == [bad] and summary["sequences"] == 2


def test_range_checks_name_the_array_row_and_value(built, tmp_path):
    from mob_builder.errors import StoreError
    from mob_builder.store.validate import check_frames

    store, (first, second, third) = copy_of(built[1], tmp_path)
    # written consistently through zarr: every chunk decodes, only the values are wrong
    joints = zarr.open_array(str(store / "shards" / second / "frame" / "joints"), mode="r+")
    shifted = joints[...]
    shifted[..., 0] += np.float32(1e6)  # 1000 km along x
    joints[...] = shifted
    poses = zarr.open_array(str(store / "shards" / third / "frame" / "poses"), mode="r+")
    poses[7, 4] = [50.0, 0.0, 0.0]
    for deep in (True, False):
        errors = errors_of(store, deep=deep)
        assert [e for e in errors if f"shards/{second}/frame/joints: row 0 (sequence row 0) joint 0 is 1e+06" in e], errors
        assert [e for e in errors if f"shards/{third}/frame/poses: row 7 (sequence row 0) joint 4: axis-angle norm 50"
                in e], errors
        assert not [e for e in errors if first in e], errors

    frames = {k: np.asarray(zarr.open_array(str(store / "shards" / second / "frame" / k), mode="r")[...])
              for k in ("poses", "trans", "joints")}
    with pytest.raises(StoreError, match=f"shards/{second}/frame/joints: row 0"):
        check_frames(frames, f"shards/{second}")
    frames["joints"][..., 0] -= np.float32(1e6)
    check_frames(frames, f"shards/{second}")  # plausible frames pass
    frames["trans"] = frames["trans"] + np.float32(2e4)
    frames["joints"] = frames["joints"] + np.float32(2e4)
    with pytest.raises(StoreError, match="frame/trans: row 0: x = 20000"):
        check_frames(frames, f"shards/{second}")


def test_windows_rotations_must_be_rotations(windowed, tmp_path):
    from mob_builder.canonical.features import STATE_LAYOUT

    store, (_, _, last) = copy_of(windowed, tmp_path)
    assert validate_store(str(store), deep=False) == []
    x = zarr.open_array(str(store / "shards" / last / "windows" / "x"), mode="r+")
    row = x.shape[0] - 1
    values = x[row]
    values[STATE_LAYOUT["root_rotation"]] *= 2.0
    x[row] = values
    errors = errors_of(store, deep=False)  # the range check needs no recomputation
    assert [e for e in errors if f"shards/{last}/windows/x: window row {row}: 6D rotation root_rotation[0]" in e], errors


def test_repair_drops_damaged_shards_and_ingest_restores_exactly_them(built, windowed, tmp_path):
    corpus = built[0]
    store, (flipped, deleted, kept) = copy_of(windowed, tmp_path)
    table = MobStore(str(store)).table
    ids = dict(zip(table["shard"], map(str, table["sequence_id"])))
    source_of = dict(zip(table["shard"], map(str, table["source_path"])))
    # a stale failure recorded for a lost source would make the next ingest skip it
    root = zarr.open_group(str(store), mode="r+")
    report = root.attrs["mob_build_report"]
    sha = str(table["source_sha256"][list(table["shard"]).index(flipped)])
    report["failed"] = [{"corpus": "amass", "sha256": sha, "source_id": source_of[flipped], "reason": "old"}]
    root.attrs["mob_build_report"] = report
    damage(store, flipped, "flip")
    damage(store, deleted, "delete_shard")
    damage(store, kept, "truncate", array="windows/x")
    assert len(errors_of(store, deep=False)) == 3

    dry = run_cli("repair", store, "--dry-run")
    assert dry.exit_code == 0 and "nothing changed" in dry.output
    assert len(MobStore(str(store)).index) == 3 and len(errors_of(store, deep=False)) == 3

    result = run_cli("repair", store)
    assert result.exit_code == 0, result.output
    out = result.output
    assert f"dropped shards/{flipped}: frame/joints: cannot read" in out and f"lost {ids[flipped]}" in out
    assert f"dropped shards/{deleted}: listed in the index but missing" in out
    assert "lost 1 sequences (their ids cannot be read; count from the index)" in out
    assert f"dropped the windows of shards/{kept}: windows/x: cannot read" in out
    assert "removed 1 build-report entries" in out
    assert errors_of(store) == []
    assert [e["name"] for e in MobStore(str(store)).index] == [kept]

    again = ingest(corpus, store, workers=0, progress=False, shard_size=1)
    assert again.already == 1 and again.ingested_files == 2 and not again.failed
    restored = MobStore(str(store)).table
    assert sorted(map(str, restored["source_path"])) == sorted(source_of.values())
    new_shards = set(restored["shard"]) - {kept}
    assert sorted(str(p) for p, s in zip(restored["source_path"], restored["shard"]) if s in new_shards) == \
        sorted([source_of[flipped], source_of[deleted]])
    assert errors_of(store) == []

    nothing = run_cli("repair", store)
    assert nothing.exit_code == 0 and "nothing to repair" in nothing.output
    usage = run_cli("repair", tmp_path / "no-such.zarr")
    assert usage.exit_code == 2 and "not a readable" in usage.output
    assert os.path.isdir(store / "shards" / kept / "frame")


def test_windows_refuse_implausible_motion_and_keep_the_previous_windows(windowed, tmp_path):
    """`windows --force` over corrupt-but-decodable motion fails naming the shard and array, and
    writes nothing into windows or statistics (the previous ones stay in use)."""
    store, (first, second, _) = copy_of(windowed, tmp_path)
    before = MobStore(str(store))
    joints = zarr.open_array(str(store / "shards" / second / "frame" / "joints"), mode="r+")
    shifted = joints[...]
    shifted[..., 2] += np.float32(3e21)
    joints[...] = shifted
    result = run_cli("windows", store, "--force", "--workers", "0", "--no-progress")
    assert result.exit_code != 0
    assert f"shards/{second}/frame/joints: row 0" in result.output, result.output
    after = MobStore(str(store))
    assert after.attrs["mob_window_stats"] == before.attrs["mob_window_stats"]
    assert [e["windows"] for e in after.index] == [e["windows"] for e in before.index]
    assert sorted(p.name for p in (store / "shards" / second).iterdir() if p.name.startswith("windows")) == ["windows"]
