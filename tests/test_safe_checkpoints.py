"""Checkpoints load without running code; a bad checkpoint or shard stops training with one clear line.

A tiny 3-shard store and one 2-iteration run (module fixtures) serve every test; each test works
on a copy of the run folder or the store.
"""

from __future__ import annotations

import logging
import os
import pickle
import shutil

import numpy as np
import pytest
import torch
import zarr
from typer.testing import CliRunner

import hoi_controller.train as train_module
from hoi_controller.cli import app
from hoi_controller.config import load_config
from hoi_controller.train import RunOptions, TrainingError, latest_checkpoint, load_checkpoint, train
from mob_builder.body.smplx_body import SmplxBody, find_model_file
from mob_builder.motion import MotionSequence, from_flat_poses
from mob_builder.store.reader import MobStore
from tests.factories import random_smplh_model


@pytest.fixture(scope="module")
def store(walk_store):
    """Three walks, one shard each (conftest's shared store)."""
    return walk_store


def tiny(*extra: str):
    return load_config(None, ["train.batch_size=8", "train.num_workers=0", "train.checkpoint_every=2", *extra],
                       preset="tiny")


def run(store, out, steps, *extra, resume=False, skip=False):
    return train(tiny(*extra), RunOptions(stores=[str(store)], out=out, max_steps=steps, resume=resume,
                                          progress=False, tensorboard=False, skip_bad_shards=skip))


@pytest.fixture(scope="module")
def trained(store, tmp_path_factory):
    """A run folder after 2 iterations (one checkpoint)."""
    out = tmp_path_factory.mktemp("run") / "run"
    run(store, out, 2)
    return out


def copy_run(trained, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(trained, out)
    return out, latest_checkpoint(out)


def cli(store, out, *extra):
    return CliRunner().invoke(app, ["--shards", str(store), "--config", "tiny", "--out", str(out), "--no-progress",
                                    "--no-tensorboard", "--set", "train.batch_size=8", *extra])


def leaves(value, where="checkpoint"):
    """(path, leaf) of every non-container value, keys included."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from leaves(key, f"{where} key")
            yield from leaves(item, f"{where}[{key!r}]")
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            yield from leaves(item, f"{where}[{i}]")
    else:
        yield where, value


def test_checkpoint_holds_only_tensors_containers_strings_and_numbers(trained):
    payload = torch.load(latest_checkpoint(trained), map_location="cpu", weights_only=False)  # what is really there
    plain = (torch.Tensor, str, int, float, bool, type(None))
    foreign = [(where, type(leaf).__name__) for where, leaf in leaves(payload) if not isinstance(leaf, plain)]
    assert foreign == []
    assert torch.load(latest_checkpoint(trained), map_location="cpu", weights_only=True)["step"] == 2


class Payload:
    """Unpickling this runs a shell command that creates ``marker``."""

    def __init__(self, marker) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_checkpoint_with_a_pickled_payload_is_refused_and_runs_nothing(trained, store, tmp_path):
    out, good = copy_run(trained, tmp_path)
    marker = tmp_path / "marker"
    payload = torch.load(good, map_location="cpu", weights_only=False)  # our own file
    payload["extra"] = Payload(marker)  # one extra entry in an otherwise real checkpoint
    evil = out / "checkpoints" / "step-9999999.pt"  # the latest: what --resume picks
    torch.save(payload, evil)
    assert latest_checkpoint(out) == evil
    result = cli(store, out, "--resume", "--max-steps", "3", "--set", "train.num_workers=0")
    assert result.exit_code == 2, result.output
    assert not marker.exists()
    line = result.output.strip()
    assert line.startswith(f"error: {evil}: refused: it references ") and "system" in line, line
    assert "\n" not in line and "Traceback" not in line and "weights_only=False" not in line
    with pytest.raises(TrainingError, match="refused"):
        run(store, out, 3, resume=True)
    assert not marker.exists()


def test_files_that_are_not_checkpoints_give_one_line_naming_the_file(trained, tmp_path):
    _, good = copy_run(trained, tmp_path)
    data = good.read_bytes()
    cases = {"truncated.pt": data[: len(data) // 2], "noise.pt": bytes(range(256)) * 40, "empty.pt": b""}
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    torch.save([1, 2, 3], tmp_path / "list.pt")
    torch.save({"checkpoint_version": 2, "model": {}}, tmp_path / "partial.pt")
    torch.save({"weights": np.zeros(3)}, tmp_path / "float-array.pt")  # numpy arrays other than the RNG key
    expect = {"truncated.pt": "not a readable checkpoint", "noise.pt": "not a readable checkpoint",
              "empty.pt": "not a readable checkpoint", "list.pt": "not a hoi-train checkpoint \\(it holds a list\\)",
              "partial.pt": "not a complete hoi-train checkpoint \\(missing step, optimizer",
              "float-array.pt": "not a readable checkpoint"}
    for name, reason in expect.items():
        with pytest.raises(TrainingError, match=f"^{tmp_path / name}: {reason}") as err:
            load_checkpoint(tmp_path / name)
        assert "\n" not in str(err.value) and "weights_only" not in str(err.value)


def test_format_1_checkpoint_with_numpy_rng_state_is_refused_naming_the_format(trained, store, tmp_path):
    """Checkpoints written before this format held numpy's state tuple (a uint32 array). Reading it
    would mean handing numpy's reconstructors to the loader, whose shapes and object lists then come
    from the file unchecked, so such a file is refused with one line, and nothing is loaded."""
    legacy_out, legacy = copy_run(trained, tmp_path / "legacy")
    payload = torch.load(legacy, map_location="cpu", weights_only=True)
    state = payload["rng"]["numpy"]
    payload["rng"]["numpy"] = (state["bit_generator"], state["key"].numpy().astype(np.uint32), state["pos"],
                               state["has_gauss"], state["cached_gaussian"])
    payload["checkpoint_version"] = 1
    torch.save(payload, legacy)
    assert "numpy.ndarray" in torch.serialization.get_unsafe_globals_in_checkpoint(legacy)
    with pytest.raises(TrainingError, match=f"{legacy.name}: not a readable checkpoint: it holds numpy arrays.*format-1 checkpoint.*cannot be "
                       "resumed"):
        load_checkpoint(legacy)


def test_checkpoint_with_a_short_numpy_object_array_is_refused_without_crashing(tmp_path):
    """An object array whose list is shorter than its shape reads out of bounds if numpy builds it:
    the loader must refuse the file before that (run in a subprocess, so a crash fails the test)."""
    import subprocess
    import sys

    path = tmp_path / "checkpoints" / "step-00000001.pt"
    script = f"""
import pickle, sys, torch
import numpy as np
from pathlib import Path
try:
    from numpy._core.multiarray import _reconstruct
except ImportError:
    from numpy.core.multiarray import _reconstruct
class ObjectDtype:
    def __reduce__(self):  # np.dtype("O") built by a bare call, with no BUILD step after it
        return (np.dtype, ("O", False, True))
class Short:
    def __reduce__(self):  # an object array of shape (100000,) whose state lists one object
        return (_reconstruct, (np.ndarray, (0,), b"b"), (1, (100000,), ObjectDtype(), False, [1]))
path = Path({str(path)!r}); path.parent.mkdir(parents=True)
torch.save({{"checkpoint_version": 2, "a": Short()}}, path)
from hoi_controller.train import TrainingError, load_checkpoint
try:
    out = load_checkpoint(path)
    print("LOADED", out["a"].shape)
except TrainingError as exc:
    print("REFUSED", exc)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert "REFUSED" in done.stdout and str(path) in done.stdout, done.stdout + done.stderr[-2000:]


def test_non_finite_loss_on_finite_inputs_names_the_iteration_and_every_shard(trained, store, tmp_path, monkeypatch):
    out, good = copy_run(trained, tmp_path)
    payload = torch.load(good, map_location="cpu", weights_only=False)  # our own file
    payload["model"] = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
                        for k, v in payload["model"].items()}
    torch.save(payload, good)
    seen = []
    moved = train_module.to_device
    monkeypatch.setattr(train_module, "to_device", lambda batch, device: seen.append(batch) or moved(batch, device))
    with pytest.raises(TrainingError) as err:
        run(store, out, 3, resume=True)
    message = str(err.value)
    names = MobStore(str(store)).shard_names
    in_batch = sorted({names[int(i)] for i in seen[-1]["shard"]})
    assert message.startswith("non-finite loss at iteration 3 (")
    assert "its inputs are finite" in message and f"last good checkpoint: {good}" in message
    assert f"8 examples from {store}: shard" in message
    assert [name for name in names if repr(name) in message] == sorted(in_batch, key=names.index)


def spoil_shard(store, tmp_path, number, array="x"):
    copy = tmp_path / "mob.zarr"
    shutil.copytree(store, copy)
    name = MobStore(str(copy)).shard_names[number]
    values = zarr.open_group(str(copy), mode="r+")[f"shards/{name}/windows/{array}"]
    spoilt = values[...]
    spoilt[3, 0, ...] = np.nan
    values[...] = spoilt
    return copy, name


def test_non_finite_shard_stops_training_naming_it_or_is_skipped(trained, store, tmp_path, caplog):
    spoilt, name = spoil_shard(store, tmp_path, 1)
    out, good = copy_run(trained, tmp_path)
    result = cli(spoilt, out, "--resume", "--max-steps", "3", "--set", "train.num_workers=0")
    assert result.exit_code == 1, result.output  # met while training: a failure of the run
    assert result.stdout.startswith(f"resuming {good} at iteration 2")
    line = result.stderr.strip()
    assert line.startswith(f"error: {spoilt}: shard '{name}': windows/x holds non-finite values (NaN or inf) in 1 of")
    assert line.endswith(f"(--skip-bad-shards skips such shards); last good checkpoint: {good}")
    assert "\n" not in line and "Traceback" not in line and "non-finite loss" not in line
    with caplog.at_level(logging.WARNING, logger="hoi_controller.data"):
        summary = run(spoilt, tmp_path / "skipping", 3, skip=True)
    assert summary["steps"] == 3 and all(np.isfinite(r["total"]) for r in summary["history"])
    assert f"shard '{name}': windows/x holds non-finite values" in caplog.text and "skipping" in caplog.text


def test_smplx_folder_with_npz_and_pkl_uses_the_npz_and_says_so(tmp_path, caplog):
    """smplx unpickles .pkl model files: an .npz of the same model, in any layout, wins."""
    (tmp_path / "smplh" / "female").mkdir(parents=True)
    random_smplh_model(tmp_path / "smplh" / "female" / "model.npz")  # AMASS's layout
    marker = tmp_path / "marker"
    (tmp_path / "smplh" / "SMPLH_FEMALE.pkl").write_bytes(pickle.dumps(Payload(marker)))  # smplx.create's
    assert find_model_file(tmp_path, "smplh", "female") == tmp_path / "smplh" / "female" / "model.npz"
    seq = MotionSequence(poses=from_flat_poses(np.zeros((2, 156)), "smplh", "t"), trans=np.zeros((2, 3)),
                         betas=np.zeros(16), gender="female", fps=30, family="smplh", source="t")
    with caplog.at_level(logging.INFO, logger="mob_builder.body.smplx_body"):
        info = SmplxBody(tmp_path).describe(seq)
    assert info["model_file"] == str(tmp_path / "smplh" / "female" / "model.npz")
    assert "model.npz" in caplog.text and not marker.exists()
