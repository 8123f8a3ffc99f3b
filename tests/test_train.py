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
from mob_builder.canonical.features import STATE_LAYOUT, TARGET_LAYOUT


def tiny(*extra: str):
    return load_config(None, ["train.batch_size=16", "train.num_workers=0", "train.log_every=10", *extra], preset="tiny")


def run(store, out, steps, *extra, resume=False):
    return train(tiny(*extra), RunOptions(stores=[str(store)], out=out, max_steps=steps, resume=resume,
                                          progress=False, tensorboard=False))


@pytest.mark.slow
def test_tiny_config_halves_the_loss_in_60_steps(demo_store, tmp_path):
    # the sampling ramp shortened to 100 iterations, so predictions are fed back (p > 0.4) by the end
    history = run(demo_store, tmp_path / "run", 60, "train.sampling_ramp_epochs=1",
                  "train.iterations_per_epoch=100")["history"]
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


# --- the authors' training rules (issue 13) -----------------------------------------------------

def test_authors_rule_updates_at_every_rollout_step_and_old_checkpoints_resume(demo_store, tmp_path):
    """Under the default (authors') rule an iteration of K = 4 steps is 4 Adam updates; a format-2
    checkpoint written before the rule existed (its config lacks the new keys) still resumes, as
    trained: one update per batch, and the new default it is given for the draw is reported."""
    out = tmp_path / "run"
    first = run(demo_store, out, 1, "train.checkpoint_every=1")
    assert first["history"][0]["updates"] == 4
    path = latest_checkpoint(out)
    payload = torch.load(path, weights_only=True)
    assert {state["step"].item() for state in payload["optimizer"]["state"].values()} == {4.0}
    for key in ("update_every_rollout_step", "sampling_draw", "occupancy_height_dropout"):
        del payload["config"]["train"][key]
    del payload["config"]["model"]["occupancy_rule"]
    torch.save(payload, path)
    said = []
    resumed = train(tiny("train.checkpoint_every=1", "train.update_every_rollout_step=false"),
                    RunOptions(stores=[str(demo_store)], out=out, max_steps=2, resume=True, progress=False,
                               tensorboard=False), log=said.append)
    assert resumed["history"][0]["updates"] == 1
    assert "train.sampling_draw 'step' -> 'rollout'" in said[0] and "update_every" not in said[0], said
    payload = load_checkpoint(latest_checkpoint(out))
    assert {state["step"].item() for state in payload["optimizer"]["state"].values()} == {5.0}
    assert payload["contact_rule"] == "hard"  # the demo store's windows: what inference recomputes contacts with


@pytest.fixture(scope="module")
def demo_batch(demo_store):
    """One batch of 16 examples (K = 4) of the demo store and its statistics."""
    from hoi_controller.data import WindowDataset, load_stats

    dataset = WindowDataset([str(demo_store)], batch_size=16, buffer_size=2048, drop_last=True, seed=3)
    batch = next(iter(dataset))
    return {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}, load_stats([str(demo_store)])


def tiny_model(stats, *extra: str):
    from hoi_controller.model import Controller

    config = tiny(*extra)
    torch.manual_seed(0)
    return Controller(config.model, stats), config


def fed_back_masks(demo_batch, *extra: str) -> torch.Tensor:
    """``[K, B]``: which rows ran each step of one rollout on their own predictions (p = 0.5)."""
    from hoi_controller.train import Rollout, start_rollout

    batch, stats = demo_batch
    model, config = tiny_model(stats, *extra)
    state = start_rollout(batch, config, 0.5, torch.Generator().manual_seed(4))
    with torch.no_grad():
        Rollout(model, config)(state, state.steps)
    return torch.stack(state.fed_back)


def test_a_sample_is_self_fed_at_every_step_of_its_rollout_or_at_none(demo_batch):
    masks = fed_back_masks(demo_batch)  # default: train.sampling_draw=rollout
    assert masks.shape == (4, 16) and not masks[0].any()  # step 0 starts from the ground truth
    assert (masks[1:] == masks[1]).all()  # each row: self-fed at steps 1..3, or never
    assert 0 < masks[1].sum() < 16
    per_step = fed_back_masks(demo_batch, "train.sampling_draw=step")
    assert ((per_step[1:] != per_step[1]).any(0)).any()  # the per-step option redraws


def test_fed_back_contacts_are_the_windows_rule_on_the_predicted_foot_heights(demo_batch):
    """Rows fed their own predictions get foot contacts recomputed from the predicted heights minus
    the sequence's rest heights: 1 below 5 cm (0.5 below 10 cm where the store's rule is soft), never
    the network's regressed contact values."""
    from hoi_controller.train import Rollout, start_rollout

    batch, stats = demo_batch
    batch = dict(batch, soft_contacts=torch.arange(16) % 2 == 0)
    model, config = tiny_model(stats)
    predictions = []
    predict = model.predict
    model.predict = lambda *a, **k: predictions.append(predict(*a, **k)) or predictions[-1]
    state = start_rollout(batch, config, 1.0, torch.Generator().manual_seed(5))
    with torch.no_grad():
        Rollout(model, config)(state, 1)
    y = model.normalizer.denormalise("y", predictions[0].y)[:, TARGET_LAYOUT["next_state"]]
    joints = y[:, :66].reshape(16, 22, 3)  # root, then joints 1-21
    height = joints[:, [7, 8, 10, 11], 2] - batch["foot_rest"]  # left/right ankle, left/right foot
    hard = (height < 0.05).float()
    soft = torch.where(height < 0.05, 1.0, torch.where(height < 0.10, 0.5, 0.0))
    expected = torch.where(batch["soft_contacts"][:, None], soft, hard)
    fed = state.x[:, STATE_LAYOUT["foot_contacts"]]
    assert state.own.all() and torch.equal(fed, expected)
    assert 0 < hard.mean() < 1 and (soft == 0.5).any()
    regressed = y[:, STATE_LAYOUT["foot_contacts"]]
    assert not torch.isin(regressed, torch.tensor([0.0, 0.5, 1.0])).all()


def test_authors_preset_trains_with_centre_occupancy_and_height_dropout(demo_batch):
    """The ``authors`` preset's rules on tiny dimensions: the occupancy the network sees is the
    centre rule's, with nothing solid above the highest joint (height dropout); 4 updates."""
    from hoi_controller.model import Controller
    from hoi_controller.train import Rollout, make_optimizer, train_iteration
    from mob_builder.canonical.features import frame_heading, frame_root
    from mob_builder.canonical.occupancy import canonical_occupancy, cell_centres, unpack_occupancy

    batch, stats = demo_batch
    config = load_config(None, ["model.d_model=64", "model.heads=2", "model.ff=128", "model.noise_dim=64",
                                "train.occupancy_mask_prob=0"], preset="authors")
    assert (config.model.occupancy_rule, config.train.occupancy_height_dropout) == ("centre", True)
    torch.manual_seed(0)
    model = Controller(config.model, stats)
    seen = []
    predict = model.predict
    model.predict = lambda *a, **k: seen.append(a[4]) or predict(*a, **k)
    record = train_iteration(Rollout(model, config), model, make_optimizer(model, config), batch, config, 0.0,
                             torch.Generator().manual_seed(6))
    assert record["updates"] == 4 and np.isfinite(record["total"])
    frame = batch["frame"][:, 0]
    centre = canonical_occupancy(batch["volumes"], batch["volume_index"], frame_root(frame), frame_heading(frame),
                                 rule="centre")
    top = batch["x"][:, 0, STATE_LAYOUT["joint_positions"]].reshape(16, 21, 3)[..., 2].amax(1)
    cell_z = frame[:, 3:4] + cell_centres()[:, 2]
    assert not (seen[0] & ~centre).any()  # dropout only clears cells
    assert not (seen[0] & (cell_z > top[:, None] + 1e-5)).any()
    assert (centre & (cell_z > top[:, None] + 0.1)).any()  # there was solid up there to clear
    assert not torch.equal(centre, unpack_occupancy(batch["occupancy"][:, 0]))  # not the stored (intersect) grids


def test_readme_table_of_differences_is_current_and_complete():
    """Every key where the ``paper`` preset (our defaults) differs from the ``authors`` preset has an
    entry in config.DIFFERENCES, and the README shows the table generated from them."""
    from pathlib import Path

    from hoi_controller.config import DIFFERENCES, PRESETS, differences_table

    ours, authors = PRESETS["paper"].to_dict(), PRESETS["authors"].to_dict()
    differ = {f"{s}.{k}" for s in ours for k in ours[s] if ours[s][k] != authors[s][k]}
    assert differ, "the presets should differ"
    assert differ <= set(DIFFERENCES), sorted(differ - set(DIFFERENCES))
    authors_train = PRESETS["authors"].train
    assert (PRESETS["authors"].loss.other_weight, PRESETS["authors"].loss.field_ratio_weight,
            PRESETS["authors"].loss.field_speed_weight) == (2.0, 0.2, 10.0)
    assert (authors_train.optimizer, authors_train.weight_decay) == ("adam", 1e-4)
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    begin = readme.index("<!-- differences:begin")
    body = readme[readme.index("-->", begin) + 3: readme.index("<!-- differences:end -->")].strip()
    assert body == differences_table(), "README differences table is stale: paste config.differences_table()"


def test_hoi_train_knows_the_authors_preset(demo_store, tmp_path):
    result = CliRunner().invoke(app, ["--shards", str(demo_store), "--config", "authors", "--out", str(tmp_path),
                                      "--set", "model.occupancy_rule=nearest"])
    assert result.exit_code == 2 and "model.occupancy_rule must be one of intersect, centre" in result.output, result.output
