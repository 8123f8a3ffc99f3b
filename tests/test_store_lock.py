"""One writer at a time per store: concurrent ingests both land, a killed writer frees the
lock at once and loses nobody else's work, a busy store is refused with who holds it."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zarr
from typer.testing import CliRunner

from mob_builder.errors import StoreBusyError
from mob_builder.store.lock import StoreLock, lock_file
from mob_builder.store.reader import MobStore
from mob_builder.store.validate import validate_store
from pipeline.cli import app
from pipeline.ingest import ingest
from tests.factories import amass_npz

REPO = Path(__file__).resolve().parents[1]

#: ``mob-builder`` with a hook in the shard write (``workers 0``: it runs in this process).
#: barrier: wait until the other writer has a shard ready too, or until the test says the
#: other writer is waiting for the lock (so both writes overlap whenever nothing serializes
#: them). hang: write the shard, then stop before committing it, until killed.
HOOKED_CLI = """
import os, sys, time
from pathlib import Path
import pipeline.tasks as tasks
flags, mode = Path(os.environ["MOB_TEST_FLAGS"]), os.environ["MOB_TEST_MODE"]
write_shard = tasks.write_shard
def hooked(store, name, records, *rest):
    if mode == "barrier":
        (flags / f"ready-{os.getpid()}").touch()
        deadline = time.time() + 60
        while len(list(flags.glob("ready-*"))) < 2 and not (flags / "go").exists() and time.time() < deadline:
            time.sleep(0.02)
        return write_shard(store, name, records, *rest)
    entry = write_shard(store, name, records, *rest)
    (flags / "written").touch()
    time.sleep(600)
tasks.write_shard = hooked
from pipeline.cli import app
app(sys.argv[1:], prog_name="mob-builder")
"""


def corpus(root: Path, name: str, seed: int) -> Path:
    """A one-file AMASS corpus whose sequence id is unique across the test's corpora."""
    amass_npz(root / f"{name}_poses.npz", num_frames=40, fps=120.0, seed=seed, walk=0.3)
    return root


def hooked_writer(tmp_path: Path, mode: str, source: Path, out: Path) -> subprocess.Popen:
    """The hooked CLI ingesting ``source``; stdout goes to ``<tmp>/<pid>.out``, stderr is a pipe."""
    flags = tmp_path / "flags"
    flags.mkdir(exist_ok=True)
    env = dict(os.environ, MOB_TEST_FLAGS=str(flags), MOB_TEST_MODE=mode,
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-c", HOOKED_CLI, "ingest", str(source), "--corpus", "amass", "--out", str(out),
           "--workers", "0", "--no-progress"]
    with open(tmp_path / f"{source.name}.out", "w") as stdout:
        return subprocess.Popen(cmd, env=env, stdout=stdout, stderr=subprocess.PIPE, text=True)


def wait_for(predicate, seconds: float, what: str) -> None:
    deadline = time.time() + seconds
    while not predicate():
        if time.time() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def clean(out: Path) -> None:
    problems = validate_store(str(out))
    assert not problems, [str(p) for p in problems]


@pytest.mark.slow
def test_two_concurrent_ingests_into_one_store_keep_both_shards(tmp_path):
    out = tmp_path / "mob.zarr"
    a = corpus(tmp_path / "a", "walk_a", seed=1)
    b = corpus(tmp_path / "b", "walk_b", seed=2)
    procs = [hooked_writer(tmp_path, "barrier", src, out) for src in (a, b)]
    stderr = {p.pid: [] for p in procs}

    def read(proc):
        for line in proc.stderr:
            stderr[proc.pid].append(line)
            if "is being written by" in line:  # the other one holds the lock: let it finish
                (tmp_path / "flags" / "go").touch()

    readers = [threading.Thread(target=read, args=(p,), daemon=True) for p in procs]
    for thread in readers:
        thread.start()
    for proc in procs:
        proc.wait(timeout=120)
    for thread in readers:
        thread.join(timeout=10)
    for proc, src in zip(procs, (a, b)):
        text = (tmp_path / f"{src.name}.out").read_text()
        assert proc.returncode == 0, (text, "".join(stderr[proc.pid]))
        assert "1 ingested" in text
    store = MobStore(str(out))
    assert len(store.shard_names) == 2
    assert sorted(store.table["source_path"]) == ["walk_a_poses.npz", "walk_b_poses.npz"]
    clean(out)  # no orphans: neither run deleted the other's shard
    # the writer that waited said who held the lock
    waited = [(p, "".join(stderr[p.pid])) for p in procs if "is being written by" in "".join(stderr[p.pid])]
    assert len(waited) == 1
    holder = next(p for p in procs if p is not waited[0][0])
    assert f"by {socket.gethostname()} pid {holder.pid} since " in waited[0][1]
    assert "(mob-builder ingest " in waited[0][1]
    assert not lock_file(out).exists()  # released and removed


@pytest.mark.slow
def test_busy_store_is_refused_and_a_killed_writer_frees_the_lock_at_once(tmp_path):
    out = tmp_path / "mob.zarr"
    ingest(corpus(tmp_path / "c", "walk_c", seed=3), out, "amass", workers=0, progress=False)
    committed = MobStore(str(out)).shard_names
    a = corpus(tmp_path / "a", "walk_a", seed=1)
    b = corpus(tmp_path / "b", "walk_b", seed=2)
    holder = hooked_writer(tmp_path, "hang", a, out)
    try:
        wait_for(lambda: (tmp_path / "flags" / "written").exists() or holder.poll() is not None, 120,
                 "the first writer to write its shard")
        assert holder.poll() is None, holder.communicate()[1]
        in_flight = set(zarr.open_group(str(out), mode="r")["shards"].group_keys()) - set(committed)
        assert len(in_flight) == 1

        args = ["ingest", str(b), "--corpus", "amass", "--out", str(out), "--workers", "0", "--no-progress"]
        refused = CliRunner().invoke(app, args + ["--lock-timeout", "0"])
        assert refused.exit_code == 1, refused.output
        assert refused.exception is None or isinstance(refused.exception, SystemExit)
        assert f"store {out} is being written by {socket.gethostname()} pid {holder.pid} since " in refused.output
        assert f"(mob-builder ingest {a})" in refused.output and "--lock-timeout 0" in refused.output
        started = time.monotonic()
        waited = CliRunner().invoke(app, args + ["--lock-timeout", "0.5"])
        assert waited.exit_code == 1 and time.monotonic() - started >= 0.5
        assert "waiting up to 0.5 s" in waited.output and "gave up after waiting 0.5 s" in waited.output
        # neither refused writer touched the store: the live writer's shard is still there
        assert in_flight <= set(zarr.open_group(str(out), mode="r")["shards"].group_keys())
        assert MobStore(str(out)).shard_names == committed
    finally:
        holder.kill()  # SIGKILL, mid-write: its shard is written but never committed
        holder.communicate()
    assert holder.returncode == -signal.SIGKILL

    after = CliRunner().invoke(app, args + ["--lock-timeout", "0"])  # the lock is free at once
    assert after.exit_code == 0, after.output
    store = MobStore(str(out))
    assert store.shard_names[0] == committed[0] and len(store.shard_names) == 2
    assert sorted(store.table["source_path"]) == ["walk_b_poses.npz", "walk_c_poses.npz"]
    clean(out)  # the killed writer's shard was removed as a leftover, nothing else was
    rerun = ingest(a, out, "amass", workers=0, progress=False, lock_timeout=0)
    assert rerun.ingested_files == 1
    assert not lock_file(out).exists()  # the killed writer's lock file was reused, then removed


def test_lock_is_reentrant_for_one_thread_and_exclusive_between_threads(tmp_path):
    store = tmp_path / "mob.zarr"
    with StoreLock(store, "outer", timeout=0) as outer:
        assert outer.exclusive and outer.held
        with StoreLock(str(store), "inner (build -> ingest)", timeout=0) as inner:
            assert inner.held
        assert outer.held  # leaving the inner one does not release the outer

        errors = []

        def other_thread():
            try:
                StoreLock(store, "other", timeout=0).acquire()
            except StoreBusyError as exc:
                errors.append(str(exc))

        thread = threading.Thread(target=other_thread)
        thread.start()
        thread.join()
        assert errors and f"pid {os.getpid()}" in errors[0] and "(outer)" in errors[0]
    assert not lock_file(store).exists()
    with StoreLock(store, "again", timeout=0) as again:
        assert again.held


def test_without_flock_the_writer_warns_and_removes_no_shards(tmp_path, monkeypatch):
    """A file system whose flock fails (ENOLCK): written unlocked, with a warning, and the
    unlisted shards (possibly another writer's, in flight) are kept."""
    import errno
    import fcntl

    out = tmp_path / "mob.zarr"
    source = corpus(tmp_path / "a", "walk_a", seed=1)
    ingest(source, out, "amass", workers=0, progress=False)
    root = zarr.open_group(str(out), mode="r+")
    root["shards"].create_group("s-in-flight")

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(fcntl, "flock", no_flock)
    messages = []
    with StoreLock(out, "test", notify=messages.append) as lock:
        from mob_builder.store.writer import remove_orphans

        assert not lock.exclusive
        assert remove_orphans(root, lock) == []
    assert "ENOLCK" in messages[0] and "concurrent writers are not detected" in messages[0]
    assert "s-in-flight" in zarr.open_group(str(out), mode="r")["shards"].group_keys()
