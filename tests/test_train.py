"""Training: the loss falls on the demo store, resuming is exact, bad inputs fail clearly."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
import zarr
from typer.testing import CliRunner

import hoi_controller.train as train_module
from hoi_controller.cli import app
from hoi_controller.config import load_config
from hoi_controller.train import (
    RunOptions,
    TrainingError,
    latest_checkpoint,
    load_checkpoint,
    make_scheduler,
    train,
)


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


def scheduled_lrs(config, steps: int) -> list[float]:
    """The learning rate after each of the first ``steps`` iterations of a run with ``config``."""
    optimizer = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=config.train.lr)
    scheduler = make_scheduler(optimizer, config)
    rates = []
    for _ in range(steps):
        optimizer.step()
        scheduler.step()
        rates.append(optimizer.param_groups[0]["lr"])
    return rates


def cli_run(store, out, *extra: str):
    return CliRunner().invoke(app, ["--shards", str(store), "--config", "tiny", "--out", str(out), "--no-progress",
                                    "--no-tensorboard", "--set", "train.batch_size=16", "--set", "train.num_workers=0",
                                    "--set", "train.log_every=10", *extra])


def test_resume_applies_the_given_overrides_and_says_what_changed(demo_store, tmp_path):
    """--resume --set train.lr=... continues on the new schedule (as if the run had used it from
    the start) and prints each key that differs from the checkpoint's config."""
    out = tmp_path / "run"
    first = cli_run(demo_store, out, "--max-steps", "2")
    assert first.exit_code == 0, first.output
    resumed = cli_run(demo_store, out, "--max-steps", "4", "--resume", "--set", "train.lr=5e-4",
                      "--set", "loss.penetration_weight=0.5")
    assert resumed.exit_code == 0, resumed.output
    said = [line for line in resumed.output.splitlines() if line.startswith("resuming ")]
    assert len(said) == 1 and "step-0000002.pt at iteration 2" in said[0], resumed.output
    assert "train.lr 0.001 -> 0.0005" in said[0] and "loss.penetration_weight 2.0 -> 0.5" in said[0], said
    payload = load_checkpoint(latest_checkpoint(out))
    assert payload["step"] == 4
    assert payload["config"]["train"]["lr"] == 5e-4 and payload["config"]["loss"]["penetration_weight"] == 0.5
    new_schedule = scheduled_lrs(tiny("train.lr=5e-4"), 4)
    assert payload["optimizer"]["param_groups"][0]["lr"] == pytest.approx(new_schedule[3], rel=1e-12)
    assert payload["optimizer"]["param_groups"][0]["lr"] != pytest.approx(scheduled_lrs(tiny(), 4)[3], rel=1e-3)


def test_resume_refuses_a_changed_model_or_loader_key_naming_it(demo_store, tmp_path):
    out = tmp_path / "run"
    assert cli_run(demo_store, out, "--max-steps", "1").exit_code == 0
    model = cli_run(demo_store, out, "--max-steps", "2", "--resume", "--set", "model.d_model=32")
    assert model.exit_code == 2, model.output
    assert "model.d_model (checkpoint 64, given 32)" in model.output and "--set model.d_model=64" in model.output
    loader = cli_run(demo_store, out, "--max-steps", "2", "--resume", "--set", "train.batch_size=8")
    assert loader.exit_code == 2, loader.output
    assert "train.batch_size (checkpoint 16, given 8)" in loader.output
    assert latest_checkpoint(out).name == "step-0000001.pt"  # nothing trained


def test_exit_codes_of_hoi_train(demo_store, tmp_path, monkeypatch):
    """2: usage (arguments, config, inputs that cannot start the run); 1: training failed."""
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: [unclosed\n")
    config = CliRunner().invoke(app, ["--shards", str(demo_store), "--config", str(bad)])
    assert config.exit_code == 2 and f"error: {bad}: not valid YAML" in config.output, config.output
    assert CliRunner().invoke(app, ["--config", "tiny"]).exit_code == 2  # no --shards
    assert cli_run(tmp_path / "missing.zarr", tmp_path / "a", "--max-steps", "1").exit_code == 2
    assert cli_run(demo_store, tmp_path / "b", "--max-steps", "1", "--resume").exit_code == 2  # no checkpoint
    assert "Exit status:" in CliRunner().invoke(app, ["--help"]).output

    real = train_module.controller_loss
    monkeypatch.setattr(train_module, "controller_loss",
                        lambda *a, **k: {key: value * float("nan") for key, value in real(*a, **k).items()})
    diverged = cli_run(demo_store, tmp_path / "c", "--max-steps", "1")
    assert diverged.exit_code == 1, diverged.output
    assert diverged.output.startswith("error: non-finite loss at iteration 1"), diverged.output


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


def test_store_without_windows_fails_at_start(bare_store, tmp_path):
    with pytest.raises(TrainingError, match="no training windows .*run mob-builder windows"):
        run(bare_store, tmp_path / "run", 1)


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
