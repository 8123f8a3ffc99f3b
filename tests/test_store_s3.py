"""Stores on object storage, against a real S3 endpoint on loopback (moto's server, through s3fs):
a killed ingest resumed, windows, validate and training all reading and writing ``s3://``; the
writer lock refuses a second writer and a dead writer's lease is taken over."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mob_builder.errors import StoreBusyError
from mob_builder.store.lock import StoreLock
from mob_builder.store.reader import MobStore
from pipeline.cli import app
from tests.factories import walk_corpus

REPO = Path(__file__).resolve().parents[1]
BUCKET = "mob-test"
SECRET = "not-a-real-secret-but-never-print-it"


@pytest.fixture(scope="module")
def s3():
    """An S3 endpoint on 127.0.0.1 (a free port) with one bucket: (storage options, endpoint URL)."""
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    options = {"key": "testing", "secret": SECRET, "client_kwargs": {"endpoint_url": endpoint,
                                                                    "region_name": "us-east-1"}}
    import s3fs

    s3fs.S3FileSystem(**options).call_s3("create_bucket", Bucket=BUCKET)
    yield options, endpoint
    server.stop()


def _cli_options(endpoint: str) -> list[str]:
    return ["--storage-option", "key=testing", "--storage-option", f"secret={SECRET}",
            "--storage-option", f"client_kwargs.endpoint_url={endpoint}",
            "--storage-option", "client_kwargs.region_name=us-east-1"]


def _index(fs, url: str) -> list[str]:
    try:
        attrs = json.loads(fs.cat_file(url.removeprefix("s3://") + "/zarr.json"))["attributes"]
    except FileNotFoundError:
        return []
    return [e["name"] for e in attrs.get("mob_index", {}).get("shards", [])]


@pytest.mark.s3
@pytest.mark.slow
def test_killed_ingest_resumes_then_windows_validate_and_training_read_s3(s3, tmp_path, monkeypatch):
    import s3fs

    options, endpoint = s3
    fs = s3fs.S3FileSystem(**options, skip_instance_cache=True)
    corpus = walk_corpus(tmp_path / "amass", 2, 45)
    url = f"s3://{BUCKET}/mob.zarr"
    ingest_args = ["ingest", str(corpus), "--out", url, *_cli_options(endpoint), "--workers", "0",
                   "--shard-size", "1", "--no-progress"]
    env = dict(os.environ, PYTHONPATH=str(REPO), MOB_LOCK_LEASE_SECONDS="1", OMP_NUM_THREADS="1")
    writer = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *ingest_args], env=env, cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 300
        while not _index(fs, url) and writer.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert writer.poll() is None, writer.stdout.read().decode()
        # a second writer while the first holds the lock is refused, naming it
        with pytest.raises(StoreBusyError, match=f"pid {writer.pid} since"):
            StoreLock(url, "a second writer", timeout=0, storage_options=options).acquire()
        writer.send_signal(signal.SIGKILL)  # after its first shard was committed
        writer.wait(timeout=30)
    finally:
        if writer.poll() is None:
            writer.kill()
            writer.wait()
    assert len(_index(fs, url)) == 1 and fs.exists(f"{BUCKET}/mob.zarr.lock")  # the dead writer's lease

    runner = CliRunner()
    resumed = runner.invoke(app, ingest_args)
    assert resumed.exit_code == 0, resumed.output
    assert "taking it over" in resumed.output and "1 already in store, 1 ingested" in resumed.output
    assert SECRET not in resumed.output
    windows = runner.invoke(app, ["windows", url, *_cli_options(endpoint), "--workers", "0", "--no-progress"])
    assert windows.exit_code == 0, windows.output
    checked = runner.invoke(app, ["validate", url, *_cli_options(endpoint)])
    assert checked.exit_code == 0 and "valid MOB store" in checked.output, checked.output
    assert not fs.exists(f"{BUCKET}/mob.zarr.lock")  # released by each writer
    store = MobStore(url, options)
    assert store.version == 2 and len(store.index) == 2 and len(store) == 2
    assert SECRET not in json.dumps(store.attrs)  # options are never recorded

    # hoi-train reads s3:// with the endpoint and credentials from the environment
    from hoi_controller.config import load_config
    from hoi_controller.train import RunOptions, train

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", SECRET)
    monkeypatch.setenv("AWS_ENDPOINT_URL_S3", endpoint)
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    config = load_config(None, ["train.batch_size=8", "train.num_workers=0", "train.log_every=1"], preset="tiny")
    summary = train(config, RunOptions(stores=[url], out=tmp_path / "run", max_steps=2, progress=False,
                                       tensorboard=False), log=lambda *a: None)
    assert [r["step"] for r in summary["history"]] == [1, 2]
    assert all(np.isfinite(r["total"]) for r in summary["history"])
