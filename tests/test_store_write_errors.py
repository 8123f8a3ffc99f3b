"""A store that cannot be written (full disk, read-only, quota) fails the run, not the sources:
one message, exit 1, nothing recorded against any source, and the next run ingests them."""

import errno
import os
import pickle

import pytest
from typer.testing import CliRunner
from zarr.storage import LocalStore

from mob_builder.record import VoxelSpec
from mob_builder.store.reader import MobStore
from mob_builder.store.validate import validate_store
from mob_builder.store.writer import create_or_open_store
from pipeline.cli import app
from tests.factories import amass_npz


def full_disk(monkeypatch, fails):
    """Make every store write whose key satisfies ``fails`` raise ENOSPC, as a full disk does."""
    original = LocalStore.set

    async def set_or_fail(self, key, value):
        if fails(key):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.root / key))
        return await original(self, key, value)

    monkeypatch.setattr(LocalStore, "set", set_or_fail)


def run_ingest(source, out, *extra):
    return CliRunner().invoke(app, ["ingest", str(source), "--corpus", "amass", "--out", str(out),
                                    "--workers", "0", "--no-progress", *extra])


def assert_one_clean_message(result, *words):
    assert result.exit_code == 1, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for word in words:
        assert word in lines[0], (word, lines[0])


def test_full_disk_while_writing_a_shard_blames_no_source(tmp_path, monkeypatch):
    source = tmp_path / "amass"
    for i in range(2):
        amass_npz(source / f"m{i}_poses.npz", num_frames=40, fps=120.0, seed=i, walk=0.3)
    out = tmp_path / "mob.zarr"
    full_disk(monkeypatch, lambda key: key.startswith("shards/") and "/frame/" in key and "/c/" in key)
    result = run_ingest(source, out)
    assert_one_clean_message(result, str(out), "ENOSPC", "while writing shard shards/s-")
    store = MobStore(str(out))
    assert store.shard_names == [] and store.report["failed"] == [] and store.report["runs"] == []

    monkeypatch.undo()  # space freed: a plain rerun (no --retry-failed) ingests both files
    again = run_ingest(source, out)
    assert again.exit_code == 0, again.output
    assert "2 ingested" in again.output and "0 already in store" in again.output
    assert sorted(MobStore(str(out)).table["source_path"]) == ["m0_poses.npz", "m1_poses.npz"]
    assert validate_store(str(out)) == []  # the half-written shard was removed


def test_full_disk_while_committing_the_report_gives_a_message_not_a_traceback(tmp_path, monkeypatch):
    source = tmp_path / "amass"
    source.mkdir()
    (source / "garbage_poses.npz").write_bytes(b"not an npz file")  # a bad source: its failure is recorded
    out = tmp_path / "mob.zarr"
    create_or_open_store(out, VoxelSpec())
    before = (out / "zarr.json").read_bytes()
    full_disk(monkeypatch, lambda key: key == "zarr.json")  # the root attributes: index and build report
    result = run_ingest(source, out)
    assert_one_clean_message(result, str(out), "ENOSPC", "while writing the build report")
    assert (out / "zarr.json").read_bytes() == before

    monkeypatch.undo()
    again = run_ingest(source, out)
    assert again.exit_code == 1 and "FAILED garbage_poses.npz" in again.output  # now the source is blamed
    assert [f["source_id"] for f in MobStore(str(out)).report["failed"]] == ["garbage_poses.npz"]


def test_an_oserror_reading_a_source_stays_a_source_failure(tmp_path, monkeypatch):
    import mob_builder.corpora.amass as amass

    source = tmp_path / "amass"
    amass_npz(source / "good_poses.npz", num_frames=40, fps=120.0, seed=1, walk=0.3)
    amass_npz(source / "unreadable_poses.npz", num_frames=40, fps=120.0, seed=2, walk=0.3)
    read_npz = amass.read_npz

    def flaky(path, *args, **kwargs):
        if path.name == "unreadable_poses.npz":
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(path))
        return read_npz(path, *args, **kwargs)

    monkeypatch.setattr(amass, "read_npz", flaky)
    out = tmp_path / "mob.zarr"
    result = run_ingest(source, out)
    assert result.exit_code == 1 and "FAILED unreadable_poses.npz" in result.output, result.output
    store = MobStore(str(out))
    assert list(store.table["source_path"]) == ["good_poses.npz"]
    assert os.strerror(errno.EIO) in store.report["failed"][0]["reason"]


@pytest.mark.parametrize("code", [errno.EROFS, errno.EACCES, errno.EDQUOT])
def test_store_write_errors_name_the_errno(tmp_path, code):
    from mob_builder.errors import StoreWriteError
    from mob_builder.store.writer import store_writes

    with pytest.raises(StoreWriteError) as info, store_writes("mob.zarr", "shard shards/s-1"):
        raise OSError(code, os.strerror(code), "mob.zarr/shards/s-1/zarr.json")
    again = pickle.loads(pickle.dumps(info.value))  # it travels back from a dask worker
    assert str(again) == str(info.value)
    assert str(again).startswith(f"mob.zarr: {errno.errorcode[code]} while writing shard shards/s-1: ")
