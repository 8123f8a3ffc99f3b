"""Training: the loss falls on the demo store, resuming is exact, bad inputs fail clearly."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
import zarr
from typer.testing import CliRunner

from hoi_controller.cli import app
from hoi_controller.config import load_config
from hoi_controller.train import (
    RunOptions,
    TrainingError,
    latest_checkpoint,
    load_checkpoint,
    train,
)
from mob_builder.demo import write_demo_corpus
from pipeline.ingest import ingest
from pipeline.windows import build_windows


@pytest.fixture(scope="module")
def demo_store(tmp_path_factory):
    """A fixed small subset of the demo corpus: its first 4 motions (walks, sit, crouch)."""
    root = tmp_path_factory.mktemp("train")
    write_demo_corpus(root / "demo", n=4, seed=0)
    ingest(root / "demo", root / "mob.zarr", "amass", workers=0, progress=False)
    build_windows(str(root / "mob.zarr"), workers=0, progress=False)
    return root / "mob.zarr"


def tiny(*extra: str):
    return load_config(None, ["train.batch_size=16", "train.num_workers=0", "train.log_every=10", *extra], preset="tiny")


def run(store, out, steps, *extra, resume=False):
    return train(tiny(*extra), RunOptions(stores=[str(store)], out=out, max_steps=steps, resume=resume,
                                          progress=False, tensorboard=False))


@pytest.mark.slow
def test_tiny_config_halves_the_loss_in_300_steps(demo_store, tmp_path):
    history = run(demo_store, tmp_path / "run", 300)["history"]
    first = history[0]["total"]
    last = float(np.mean([r["total"] for r in history[-10:]]))
    assert last < 0.5 * first, (first, last)
    assert all(np.isfinite(r["total"]) for r in history)
    assert history[-1]["sampling"] > 0.4  # scheduled sampling was feeding predictions back by then


def test_resume_continues_exactly(demo_store, tmp_path):
    """Stop after 4 iterations and resume: iterations 5-8 match an uninterrupted run to 1e-6
    (same CPU, same seed; loader position, RNGs, optimiser and schedule are restored)."""
    extra = ("train.checkpoint_every=4", "train.num_workers=2")
    whole = run(demo_store, tmp_path / "whole", 8, *extra)["history"]
    run(demo_store, tmp_path / "split", 4, *extra)
    resumed = run(demo_store, tmp_path / "split", 8, *extra, resume=True)["history"]
    assert [r["step"] for r in resumed] == [5, 6, 7, 8]
    for a, b in zip(whole[4:], resumed):
        assert b["total"] == pytest.approx(a["total"], rel=1e-6, abs=1e-7)
        assert b["lr"] == pytest.approx(a["lr"], rel=1e-12)
    payload = load_checkpoint(latest_checkpoint(tmp_path / "split"))
    for key in ("model", "optimizer", "scheduler", "loader", "rng", "config", "stats", "code_version"):
        assert key in payload
    assert payload["step"] == 8


def test_cli_trains_and_writes_tensorboard_logs(demo_store, tmp_path):
    out = tmp_path / "cli"
    result = CliRunner().invoke(app, ["--shards", str(demo_store), "--config", "tiny", "--max-steps", "3",
                                      "--out", str(out), "--no-progress", "--set", "train.batch_size=8",
                                      "--set", "train.num_workers=0", "--set", "train.log_every=1"])
    assert result.exit_code == 0, result.output
    assert "trained to iteration 3" in result.output
    events = list((out / "tensorboard").glob("events.*"))
    assert events
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set(EventAccumulator(str(out / "tensorboard")).Reload().Tags()["scalars"])
    assert {"train/total", "train/rotation", "train/other", "train/penetration", "train/field", "train/lr",
            "train/grad_norm", "train/windows_per_s", "train/sampling"} <= tags


def test_unknown_config_key_is_an_error(demo_store, tmp_path):
    result = CliRunner().invoke(app, ["--shards", str(demo_store), "--config", "tiny", "--set", "train.lrr=1",
                                      "--out", str(tmp_path)])
    assert result.exit_code == 2 and "train.lrr" in result.output


def test_store_without_windows_fails_at_start(tmp_path):
    write_demo_corpus(tmp_path / "demo", n=1, seed=1)
    ingest(tmp_path / "demo", tmp_path / "bare.zarr", "amass", workers=0, progress=False)
    with pytest.raises(TrainingError, match="no training windows .*run mob-builder windows"):
        run(tmp_path / "bare.zarr", tmp_path / "run", 1)


def test_checkpoint_of_another_feature_layout_is_refused(demo_store, tmp_path):
    run(demo_store, tmp_path / "run", 1)
    path = latest_checkpoint(tmp_path / "run")
    payload = torch.load(path, weights_only=False)
    payload["feature_layout_version"] = 99
    torch.save(payload, path)
    with pytest.raises(TrainingError, match="feature layout v99"):
        run(demo_store, tmp_path / "run", 2, resume=True)


def test_non_finite_windows_stop_naming_the_shard_and_keep_the_last_good_checkpoint(demo_store, tmp_path):
    store = tmp_path / "mob.zarr"
    shutil.copytree(demo_store, store)
    run(store, tmp_path / "run", 2, "train.checkpoint_every=2")
    good = latest_checkpoint(tmp_path / "run")
    root = zarr.open_group(str(store), mode="r+")
    for entry in root.attrs["mob_index"]["shards"]:
        x = root[f"shards/{entry['name']}/windows/x"]
        values = x[...]
        values[:, 5] = np.nan  # a corrupt feature in every window
        x[...] = values
    with pytest.raises(TrainingError) as err:
        run(store, tmp_path / "run", 4, "train.checkpoint_every=2", resume=True)
    message = str(err.value)
    names = [entry["name"] for entry in root.attrs["mob_index"]["shards"]]
    assert "non-finite loss" not in message  # found in the inputs, before any loss
    assert any(f"{store}: shard {name!r}: windows/x holds non-finite values" in message for name in names), message
    assert "--skip-bad-shards" in message
    assert str(good) in message
    assert latest_checkpoint(tmp_path / "run") == good and load_checkpoint(good)["step"] == 2


@pytest.mark.slow
def test_two_process_ddp_training_under_torchrun(demo_store, tmp_path):
    """torchrun + DDP (gloo on CPU): two ranks, shards split by rank, one checkpoint from rank 0."""
    import subprocess
    import sys

    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "-m", "hoi_controller.cli",
           "--shards", str(demo_store), "--config", "tiny", "--max-steps", "3", "--out", str(out), "--device", "cpu",
           "--no-progress", "--no-tensorboard", "--set", "train.batch_size=8", "--set", "train.num_workers=0"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.count("trained to iteration 3") == 1
    assert load_checkpoint(latest_checkpoint(out))["step"] == 3
