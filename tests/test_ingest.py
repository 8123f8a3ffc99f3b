"""Ingest end to end: bad sources are reported and skipped, reruns resume, kills leave no damage."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from mob_builder.store.reader import MobStore
from mob_builder.store.validate import validate_store
from pipeline.cli import app
from pipeline.ingest import ingest
from tests.factories import amass_npz


def write_bad_corpus(root):
    """Two good files and one of each kind of bad input, in an AMASS-style tree."""
    good = [amass_npz(root / "S1" / "good_a_poses.npz", seed=1),
            amass_npz(root / "S1" / "good_b_poses.npz", seed=2, rate_key="mocap_frame_rate", gender=b"male")]
    bad = {}
    trunc = amass_npz(root / "S2" / "truncated_poses.npz", seed=3)
    data = trunc.read_bytes()
    trunc.write_bytes(data[: len(data) // 2])
    bad["truncated_poses.npz"] = "cannot read file"
    poses = np.zeros((40, 156))
    poses[10, 7] = np.nan
    amass_npz(root / "S2" / "nan_poses.npz", poses=poses)
    bad["nan_poses.npz"] = "non-finite"
    amass_npz(root / "S2" / "wide_poses.npz", poses=np.zeros((40, 100)))
    bad["wide_poses.npz"] = "100 values per frame"
    amass_npz(root / "S2" / "notrans_poses.npz", trans=None)
    bad["notrans_poses.npz"] = "missing key 'trans'"
    amass_npz(root / "S2" / "norate_poses.npz", mocap_framerate=None)
    bad["norate_poses.npz"] = "missing frame rate"
    amass_npz(root / "S2" / "mm_poses.npz", trans=np.linspace([0, 0, 900.0], [1000.0, 0, 900.0], 40))
    bad["mm_poses.npz"] = "wrong units"
    (root / "S2" / "garbage_poses.npz").write_bytes(b"this is not a zip file at all")
    bad["garbage_poses.npz"] = "not an npz file"
    jump = np.zeros((40, 3))
    jump[20:, 1] = 3.0
    amass_npz(root / "S2" / "jump_poses.npz", trans=jump)
    bad["jump_poses.npz"] = "root jumps 3.00 m between frames 19 and 20"
    np.savez(root / "S1" / "shape.npz", betas=np.zeros(16), gender=np.array("female"))
    return good, bad


def test_bad_sources_are_reported_and_the_build_goes_on(tmp_path):
    root = tmp_path / "amass"
    good, bad = write_bad_corpus(root)
    out = tmp_path / "mob.zarr"
    result = CliRunner().invoke(app, ["ingest", str(root), "--out", str(out), "--workers", "0", "--no-progress"])
    assert result.exit_code == len(bad), result.output
    store = MobStore(str(out))
    assert sorted(store.table["source_path"]) == sorted(f"S1/{p.name}" for p in good)
    failed = {f["source_id"].split("/")[-1]: f["reason"] for f in store.report["failed"]}
    assert set(failed) == set(bad)
    for name, reason in bad.items():
        assert reason in failed[name], (name, failed[name])
        assert name in failed[name] or name in [f["path"].split("/")[-1] for f in store.report["failed"]]
    assert [s["source_id"] for s in store.report["skipped"]] == ["S1/shape.npz"]
    assert "body-shape file" in store.report["skipped"][0]["reason"]
    assert not [p for p in validate_store(str(out)) if p.level == "error"]
    # info lists the failures with their files
    shown = CliRunner().invoke(app, ["info", str(out), "--failures"])
    assert shown.exit_code == 0 and "truncated_poses.npz" in shown.output

    # a rerun does no new work: committed, failed and skipped sources are all known
    again = ingest(root, out, workers=0, progress=False)
    assert again.ingested_files == 0 and not again.failed and again.already == again.files
    # fixing a bad file (new content) gets it ingested; the old failure stays for the old bytes
    amass_npz(root / "S2" / "nan_poses.npz", seed=9)
    fixed = ingest(root, out, workers=0, progress=False)
    assert fixed.ingested_files == 1
    assert "S2/nan_poses.npz" in set(MobStore(str(out)).table["source_path"])


def test_ingest_refuses_a_different_unit_and_unknown_folders(tmp_path):
    root = tmp_path / "amass"
    amass_npz(root / "a_poses.npz")
    out = tmp_path / "mob.zarr"
    ingest(root, out, workers=0, progress=False)
    from mob_builder.errors import MobError
    from mob_builder.record import VoxelSpec

    with pytest.raises(MobError, match="unit=0.04"):
        ingest(root, out, workers=0, progress=False, spec=VoxelSpec(unit=0.02))
    other = tmp_path / "mystery"
    other.mkdir()
    with pytest.raises(MobError, match="pass --corpus"):
        ingest(other, out, workers=0, progress=False)
    with pytest.raises(MobError, match="no amass source files"):
        ingest(other, out, corpus="amass", workers=0, progress=False)


def committed(out):
    try:
        return len(zarr.open_group(str(out), mode="r").attrs["mob_index"]["shards"])
    except Exception:
        return 0


@pytest.mark.slow
def test_killed_build_resumes_without_duplicates(tmp_path):
    root = tmp_path / "amass"
    count = 6  # killed once 2 are committed: 4 left to resume (1.5 s walks; the length is not the point)
    for i in range(count):
        amass_npz(root / f"S{i % 2}" / f"m{i}_poses.npz", num_frames=180, fps=120.0, seed=i, walk=0.5 + 0.1 * i)
    out = tmp_path / "mob.zarr"
    cmd = [sys.executable, "-m", "pipeline.cli", "ingest", str(root), "--out", str(out), "--workers", "1",
           "--shard-size", "1", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while committed(out) < 2 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    done_before_kill = committed(out)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers, mid-build
    proc.wait()
    assert 1 <= done_before_kill < count, "the build was not interrupted mid-way"
    resumed = ingest(root, out, workers=2, progress=False)
    assert resumed.already >= done_before_kill and resumed.ingested_files == count - resumed.already
    store = MobStore(str(out))
    ids = list(store.table["sequence_id"])
    assert len(ids) == len(set(ids)) == count
    assert not [p for p in validate_store(str(out)) if p.level == "error"]
    assert not [p for p in validate_store(str(out)) if p.level == "warning"]  # orphans were removed

    # the same corpus built in one process gives identical volumes and motion
    reference = tmp_path / "ref.zarr"
    ingest(root, reference, workers=0, progress=False)
    ref = MobStore(str(reference))
    for sid in ids:
        a, b = store.read(*store.find(sid)), ref.read(*ref.find(sid))
        np.testing.assert_array_equal(a.scene, b.scene)
        np.testing.assert_array_equal(a.poses, b.poses)
        assert a.grid == b.grid


def test_real_trumans_smplx_dict_file_through_the_generic_adapter(shared, tmp_path, mannequin):
    """The real TRUMANS SMPL-X pickle: y-up, no frame rate stored (30), empty betas, gender None."""
    from mob_builder.corpora.common import median_up_z

    folder = shared / "data/motion/smplx"
    out = tmp_path / "mob.zarr"
    result = CliRunner().invoke(app, ["ingest", str(folder), "--corpus", "smplx_dict", "--source-up", "y",
                                      "--out", str(out), "--workers", "0", "--no-progress"])
    assert result.exit_code == 0, result.output
    store = MobStore(str(out))
    table = store.table
    assert list(table["source_path"]) == ["trumans_sitting_yup.pkl"]
    assert table["source_fps"][0] == 30.0 and table["frame_count"][0] == 2660
    assert table["num_betas"][0] == 0 and table["gender"][0] == "neutral" and table["family"][0] == "smplx"
    seq = store.read(*store.find(table["sequence_id"][0]))
    from mob_builder.motion import MotionSequence

    motion = MotionSequence(poses=seq.poses, trans=seq.trans, betas=np.zeros(0), gender="neutral", fps=30,
                            family="smplx", source="t")
    assert median_up_z(motion) > 0.9  # y-up turned z-up: the body stands
    head_over_feet = seq.joints[:, 15, 2] - seq.joints[:, [10, 11], 2].min(axis=1)
    assert np.percentile(head_over_feet, 90) > 1.3  # standing and walking most of the time
    assert seq.joints[:, 0, 2].min() < 0.75  # ... and sitting down at some point (pelvis low)
    assert (seq.grid.extent[:2] > 2.0).all()  # walks across the room
    assert not [p for p in validate_store(str(out)) if p.level == "error"]
    wrong = CliRunner().invoke(app, ["ingest", str(folder), "--corpus", "amass", "--source-up", "y",
                                     "--out", str(tmp_path / "x.zarr"), "--workers", "0"])
    assert wrong.exit_code == 2 and "takes no options" in wrong.output


@pytest.mark.slow
def test_ingest_attaches_to_a_running_cluster_by_address(tmp_path):
    """--scheduler ADDRESS: the work goes to an existing dask cluster (how it scales past one
    machine); the store equals an in-process build."""
    from dask.distributed import LocalCluster

    root = tmp_path / "amass"
    for i in range(3):
        amass_npz(root / f"m{i}_poses.npz", num_frames=60, fps=60.0, seed=20 + i)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result = CliRunner().invoke(app, ["ingest", str(root), "--out", str(tmp_path / "remote.zarr"),
                                          "--scheduler", cluster.scheduler_address, "--no-progress"])
        assert result.exit_code == 0, result.output
        assert "build_shard" in cluster.scheduler.task_prefixes  # the tasks ran on that cluster
    ingest(root, tmp_path / "local.zarr", workers=0, progress=False)
    remote, local = MobStore(str(tmp_path / "remote.zarr")), MobStore(str(tmp_path / "local.zarr"))
    assert sorted(remote.table["sequence_id"]) == sorted(local.table["sequence_id"])
    for sid in local.table["sequence_id"]:
        np.testing.assert_array_equal(remote.read(*remote.find(sid)).scene, local.read(*local.find(sid)).scene)
