"""The streaming training loader: shapes, coverage, partitioning, determinism, resuming, goals, bad shards."""

import json
import logging
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
import zarr

from hoi_controller.data import WindowDataset, WindowLoader, load_stats
from mob_builder.errors import StoreError
from mob_builder.store.reader import MobStore

K = 4

PLAIN_WINDOWS = textwrap.dedent('''
    import json, sys
    import numpy as np, zarr, dask.array as da
    path, shard, first, goal, steps = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
    root = zarr.open_group(path, mode="r")
    w = root["shards"][shard]["windows"]
    seq = root["shards"][shard]["sequence"]
    row = int(w["sequence"][first])
    off, nb = int(seq["occ_offset"][row]), int(seq["occ_nbytes"][row])
    bits = da.from_zarr(root["shards"][shard]["occupancy"]["bits"])[off:off + nb].compute()
    print(json.dumps({
        "x": da.from_zarr(w["x"])[first:first + steps].compute().astype(float).tolist(),
        "y_sum": float(da.from_zarr(w["y"])[first:first + steps].compute().astype(np.float64).sum()),
        "occupancy_sum": int(da.from_zarr(w["occupancy"])[first:first + steps].compute().astype(np.int64).sum()),
        "frame_index": da.from_zarr(w["frame_index"])[first:first + steps].compute().tolist(),
        "goal_world": da.from_zarr(w["goal_world"])[goal].compute().astype(float).tolist(),
        "sequence": row, "mirrored": bool(w["mirrored"][first]), "shape": seq["occ_shape"][row].tolist(),
        "bits": bits.astype(int).tolist(),
        "imported_mob": any(m.split(".")[0] in ("mob_builder", "pipeline", "hoi_controller") for m in sys.modules),
    }))
''')


@pytest.fixture(scope="module")
def store(split_store):
    """Six walks, mirrored, one shard each; one capture lands in the test split (conftest's)."""
    return split_store


def run_starts(path, split="train") -> set[tuple[int, int, int]]:
    """(store 0, shard index, first window) of every run-start, read with plain zarr."""
    root = zarr.open_group(str(path), mode="r")
    out = set()
    for number, entry in enumerate(root.attrs["mob_index"]["shards"]):
        w = root[f"shards/{entry['name']}/windows"]
        split_column = w["split"][...]
        for offset, length in zip(w["run_offset"][...], w["run_length"][...]):
            if split == "all" or split_column[offset] == {"train": 0, "test": 1}[split]:
                out |= {(0, number, int(offset) + i) for i in range(int(length) - K)}
    return out


def keys_of(batches) -> list[tuple[int, int, int]]:
    return [(int(s), int(h), int(w)) for b in batches for s, h, w in zip(b["store"], b["shard"], b["window"])]


def assert_same_batches(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for key, value in x.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, y[key]), key
            elif key == "volumes":
                for field in ("bits", "offsets", "shapes", "origins", "units"):
                    assert torch.equal(getattr(value, field), getattr(y[key], field)), field
            else:
                assert value == y[key], key


def test_batch_shapes_dtypes_and_consecutive_steps(store):
    batch = next(iter(WindowDataset(store, batch_size=32, buffer_size=64)))
    expect = {"x": ((32, K + 1, 269), torch.float32), "h": ((32, K + 1, 37), torch.float32),
              "y": ((32, K + 1, 284), torch.float32), "occupancy": ((32, K + 1, 1954), torch.uint8),
              "frame": ((32, K + 1, 4), torch.float32), "frame_index": ((32, K + 1), torch.int32),
              "goal_world": ((32, 5, 3), torch.float32), "goal_mask": ((32, 5), torch.bool),
              "goal_offset": ((32,), torch.int64), "goal_frame_index": ((32,), torch.int32),
              "store": ((32,), torch.int64), "shard": ((32,), torch.int64), "sequence": ((32,), torch.int64),
              "window": ((32,), torch.int64), "mirrored": ((32,), torch.bool), "volume_index": ((32,), torch.int64)}
    for key, (shape, dtype) in expect.items():
        assert tuple(batch[key].shape) == shape and batch[key].dtype == dtype, key
    assert (torch.diff(batch["frame_index"].long(), dim=1) == 3).all()  # consecutive 10 FPS steps of one run
    volumes = batch["volumes"]
    assert volumes.bits.dtype == torch.uint8 and int(batch["volume_index"].max()) < volumes.offsets.shape[0]
    keys = {(int(h), int(s)) for h, s in zip(batch["shard"], batch["sequence"])}
    assert volumes.offsets.shape[0] == len(keys)  # one volume per distinct sequence
    reader = MobStore(str(store))
    for b in (0, 31):
        v = int(batch["volume_index"][b])
        stored = reader.read(reader.shard_names[int(batch["shard"][b])], int(batch["sequence"][b]))
        lo = int(volumes.offsets[v])
        packed = np.packbits(stored.scene.ravel())
        assert np.array_equal(volumes.bits[lo:lo + packed.size].numpy(), packed)
        assert tuple(volumes.shapes[v].tolist()) == stored.scene.shape
        assert bool(batch["mirrored"][b]) == bool(stored.row["mirrored"])


@pytest.mark.parametrize("split", ["train", "test", "all"])
def test_epoch_yields_every_run_start_once(store, split):
    batches = list(WindowDataset(store, split=split, batch_size=50, buffer_size=120))
    keys = keys_of(batches)
    assert len(keys) == len(set(keys)) and set(keys) == run_starts(store, split) and keys
    assert all(b["window"].shape[0] == 50 for b in batches[:-1])


def test_workers_and_ranks_split_shards_without_overlap(store):
    seen, shards_of = [], {}
    for rank in range(2):
        loader = WindowLoader(WindowDataset(store, batch_size=40, buffer_size=80, rank=rank, world_size=2),
                              num_workers=2)
        for batch in loader:
            seen += keys_of([batch])
            shards_of.setdefault((rank, batch["worker"]), set()).update(batch["shard"].tolist())
    assert len(seen) == len(set(seen)) and set(seen) == run_starts(store)
    groups = list(shards_of.values())
    assert len(groups) == 4 and sum(map(len, groups)) == len(set().union(*groups))


def test_same_seed_same_batches_and_epochs_reshuffle(store):
    a = list(WindowDataset(store, batch_size=40, buffer_size=80, seed=3))
    b = list(WindowDataset(store, batch_size=40, buffer_size=80, seed=3))
    assert_same_batches(a, b)
    other = WindowDataset(store, batch_size=40, buffer_size=80, seed=3)
    other.set_epoch(1)
    c = list(other)
    assert keys_of(c) != keys_of(a) and set(keys_of(c)) == set(keys_of(a))
    workers = [list(WindowLoader(WindowDataset(store, batch_size=40, buffer_size=80, seed=3), num_workers=2))
               for _ in range(2)]
    assert_same_batches(*workers)


@pytest.mark.parametrize("num_workers, consumed", [(0, 4), (2, 3), (2, 8), (2, 20)])
def test_resume_continues_exactly(store, num_workers, consumed):
    def loader():
        return WindowLoader(WindowDataset(store, batch_size=30, buffer_size=60, seed=1), num_workers=num_workers)

    full = list(loader())
    first = loader()
    it = iter(first)
    head = [next(it) for _ in range(consumed)]
    state = json.loads(json.dumps(first.state_dict()))  # a small, plain dict
    del it
    resumed = loader()
    resumed.load_state_dict(state)
    assert_same_batches(head + list(resumed), full)
    assert resumed.state_dict()["epoch"] == 1 and resumed.state_dict()["consumed"] == []


def test_iterating_again_after_a_break_continues_then_next_epoch(store):
    full = list(WindowDataset(store, batch_size=30, buffer_size=60))
    ds = WindowDataset(store, batch_size=30, buffer_size=60)
    head = []
    for batch in ds:
        head.append(batch)
        if len(head) == 5:
            break
    assert_same_batches(head + list(ds), full)
    assert ds.epoch == 1 and keys_of(list(ds)) != keys_of(full)


def test_state_must_match_the_dataset(store):
    ds = WindowDataset(store, batch_size=30, buffer_size=60)
    next(iter(ds))
    with pytest.raises(ValueError, match="batch_size"):
        WindowDataset(store, batch_size=20, buffer_size=60).load_state_dict(ds.state_dict())
    again = WindowDataset(store, batch_size=30, buffer_size=60)
    again.load_state_dict(ds.state_dict())
    with pytest.raises(ValueError, match="1 loader worker"):
        next(iter(WindowLoader(again, num_workers=2)))


def test_goal_is_a_later_step_of_the_same_run(store):
    root = zarr.open_group(str(store), mode="r")
    windows = [{k: root[f"shards/{name}/windows/{k}"][...] for k in ("goal_world", "sequence", "run_offset", "run_length")}
               for name in MobStore(str(store)).shard_names]
    batches = list(WindowDataset(store, split="all", batch_size=64, buffer_size=128, goal_horizon=6))
    offsets = torch.cat([b["goal_offset"] for b in batches])
    assert set(offsets.tolist()) == set(range(7))
    for batch in batches:
        for b in range(batch["window"].shape[0]):
            w = windows[int(batch["shard"][b])]
            last = int(batch["window"][b]) + K
            goal = last + int(batch["goal_offset"][b])
            run = np.searchsorted(w["run_offset"], last, side="right") - 1
            run_end = int(w["run_offset"][run] + w["run_length"][run] - 1)
            assert goal <= run_end and (goal > last or last == run_end)  # later step of this run, if any
            assert int(batch["goal_frame_index"][b]) == int(batch["frame_index"][b, -1]) + 3 * (goal - last)
            assert np.array_equal(w["goal_world"][goal], batch["goal_world"][b].numpy())
            assert int(w["sequence"][goal]) == int(batch["sequence"][b])


@pytest.mark.parametrize("keep, drop_all", [(0.5, 0.2), (0.9, 0.0)])
def test_goal_masking_rates(store, keep, drop_all):
    masks = torch.cat([b["goal_mask"] for epoch in range(3)
                       for b in _epoch(WindowDataset(store, split="all", goal_keep_prob=keep,
                                                     goal_drop_all_prob=drop_all, batch_size=128,
                                                     buffer_size=256), epoch)])
    assert masks.shape[0] > 2000
    none = (~masks).all(dim=1).float().mean().item()
    assert none == pytest.approx(drop_all + (1 - drop_all) * (1 - keep) ** 5, abs=0.03)
    assert masks.float().mean().item() == pytest.approx((1 - drop_all) * keep, abs=0.03)


def _epoch(ds, epoch):
    ds.set_epoch(epoch)
    return list(ds)


def copy_store(store, tmp_path):
    out = tmp_path / "copy.zarr"
    shutil.copytree(store, out)
    return out, MobStore(str(out)).shard_names


def test_missing_windows_group_names_the_shard_or_is_skipped(store, tmp_path, caplog):
    path, names = copy_store(store, tmp_path)
    shutil.rmtree(path / "shards" / names[2] / "windows")
    with pytest.raises(StoreError, match=f"{path}.*{names[2]}.*windows group missing"):
        list(WindowDataset(path, split="all", batch_size=50, buffer_size=100))
    with caplog.at_level(logging.WARNING, logger="hoi_controller.data"):
        keys = keys_of(WindowDataset(path, split="all", batch_size=50, buffer_size=100, skip_bad_shards=True))
    assert names[2] in caplog.text and "skipping" in caplog.text
    assert set(keys) == {k for k in run_starts(store, "all") if k[1] != 2}


def test_unreadable_array_names_the_shard_or_is_skipped(store, tmp_path, caplog):
    path, names = copy_store(store, tmp_path)
    chunk = path / "shards" / names[1] / "windows" / "x" / "c" / "0" / "0"
    chunk.write_bytes(b"\x00garbage" * 64)
    with pytest.raises(StoreError, match=f"{names[1]}.*windows/x"):
        list(WindowDataset(path, split="all", batch_size=50, buffer_size=100))
    with caplog.at_level(logging.WARNING, logger="hoi_controller.data"):
        batches = list(WindowDataset(path, split="all", batch_size=50, buffer_size=100, skip_bad_shards=True))
    assert names[1] in caplog.text and "windows/x" in caplog.text
    assert set(keys_of(batches)) == {k for k in run_starts(store, "all") if k[1] != 1}
    assert any(f"0/{names[1]}" in b["skipped_shards"] for b in batches)


def write_array(path, name, change):
    """Rewrite ``name`` (a path inside the store) with ``change(values)``, through zarr (valid chunks)."""
    array = zarr.open_group(str(path), mode="r+")[name]
    values = array[...]
    change(values)
    array[...] = values


@pytest.mark.parametrize("array, value", [("x", np.nan), ("goal_world", np.inf), ("frame", -np.inf)])
def test_non_finite_windows_name_the_shard_and_array_or_are_skipped(store, tmp_path, caplog, array, value):
    path, names = copy_store(store, tmp_path)

    def spoil(values):
        values[7, ..., 1] = value  # one value of one window

    write_array(path, f"shards/{names[3]}/windows/{array}", spoil)
    with pytest.raises(StoreError, match=f"{path}: shard '{names[3]}': windows/{array} holds non-finite values "
                                         r"\(NaN or inf\) in 1 of its \d+ rows, first row 7"):
        list(WindowDataset(path, split="all", batch_size=50, buffer_size=100))
    with caplog.at_level(logging.WARNING, logger="hoi_controller.data"):
        batches = list(WindowDataset(path, split="all", batch_size=50, buffer_size=100, skip_bad_shards=True))
    assert f"{names[3]}': windows/{array} holds non-finite" in caplog.text and "skipping" in caplog.text
    assert set(keys_of(batches)) == {k for k in run_starts(store, "all") if k[1] != 3}
    assert any(f"0/{names[3]}" in b["skipped_shards"] for b in batches)
    assert all(torch.isfinite(b[key]).all() for b in batches for key in ("x", "h", "y", "frame", "goal_world"))


@pytest.mark.parametrize("damage, reason", [("nan", "windows/y holds non-finite values"),
                                           ("garbage", "cannot read windows/y")])
def test_bad_shard_in_a_loader_worker_gives_the_plain_message(store, tmp_path, damage, reason):
    """DataLoader re-raises a worker's error with the worker's traceback folded into its message:
    the loader gives back the worker's own one-line message."""
    path, names = copy_store(store, tmp_path)
    if damage == "nan":
        write_array(path, f"shards/{names[0]}/windows/y", lambda values: values.__setitem__((0, 0), np.nan))
    else:
        (path / "shards" / names[0] / "windows" / "y" / "c" / "0" / "0").write_bytes(b"\x00garbage" * 64)
    loader = WindowLoader(WindowDataset(path, split="all", batch_size=50, buffer_size=100), num_workers=2)
    with pytest.raises(StoreError) as err:
        list(loader)
    assert str(err.value).startswith(f"{path}: shard '{names[0]}': {reason}")
    assert "\n" not in str(err.value) and "Traceback" not in str(err.value)


def test_shard_missing_on_disk_says_the_store_is_damaged(store, tmp_path, caplog):
    path, names = copy_store(store, tmp_path)
    shutil.rmtree(path / "shards" / names[2])  # the index still lists it, with its windows
    with pytest.raises(StoreError) as err:
        list(WindowDataset(path, split="all", batch_size=50, buffer_size=100))
    message = str(err.value)
    assert message == (f"{path}: shard '{names[2]}': listed in the store index but missing on disk: the store is "
                       "damaged; `mob-builder repair` drops such entries")
    with caplog.at_level(logging.WARNING, logger="hoi_controller.data"):
        keys = keys_of(WindowDataset(path, split="all", batch_size=50, buffer_size=100, skip_bad_shards=True))
    assert "missing on disk" in caplog.text and "run mob-builder windows" not in caplog.text
    assert set(keys) == {k for k in run_starts(store, "all") if k[1] != 2}


def test_corrupt_windows_metadata_names_the_shard(store, tmp_path):
    path, names = copy_store(store, tmp_path)
    (path / "shards" / names[3] / "windows" / "zarr.json").write_text("{not json")
    with pytest.raises(StoreError, match=f"{names[3]}.*windows unreadable"):
        list(WindowDataset(path, split="all", batch_size=50, buffer_size=100))


def rewrite_index(path, change):
    root = zarr.open_group(str(path), mode="r+")
    index = root.attrs["mob_index"]
    index["shards"] = [change(i, dict(e)) for i, e in enumerate(index["shards"])]
    root.attrs.update({"mob_index": index})


def test_store_without_windows_or_other_layout_version(store, tmp_path, caplog):
    path, names = copy_store(store, tmp_path)
    rewrite_index(path, lambda i, e: {k: v for k, v in e.items() if k != "windows" or i != 4})
    with pytest.raises(StoreError, match=f"{names[4]}.*no windows.*mob-builder windows"):
        WindowDataset(path)
    with caplog.at_level(logging.WARNING, logger="hoi_controller.data"):
        keys = keys_of(WindowDataset(path, split="all", batch_size=50, buffer_size=100, skip_bad_shards=True))
    assert names[4] in caplog.text and {k[1] for k in keys} == {0, 1, 2, 3, 5}
    rewrite_index(path, lambda i, e: {k: v for k, v in e.items() if k != "windows"})
    with pytest.raises(StoreError, match="no training windows.*run mob-builder windows"):
        WindowDataset(path, skip_bad_shards=True)
    rewrite_index(path, lambda i, e: dict(e, windows={"windows": 1, "train_windows": 1, "feature_layout_version": 99}))
    with pytest.raises(StoreError, match=r"windows of feature layout v99; this code uses v1 \(run mob-builder windows --force"):
        WindowDataset(path, skip_bad_shards=True)


def test_load_stats(store, tmp_path):
    stats = load_stats(store)
    root = zarr.open_group(str(store), mode="r")
    assert {k: tuple(v.shape) for k, v in stats.items()} == {"x_mean": (269,), "x_std": (269,), "h_mean": (37,),
                                                             "h_std": (37,), "y_mean": (284,), "y_std": (284,)}
    raw = root["stats/x_std"][...]
    assert np.allclose(stats["x_std"].numpy(), raw)
    assert np.array_equal(stats["x_mean"].numpy(), root["stats/x_mean"][...])
    pooled = load_stats([store, store])
    assert all(torch.allclose(pooled[k], stats[k], atol=1e-5) for k in stats)
    path, _ = copy_store(store, tmp_path)
    write_array(path, "stats/h_std", lambda values: values.__setitem__(3, np.nan))
    with pytest.raises(StoreError, match=f"{path}: stats/h_std holds non-finite values"):
        load_stats(path)
    shutil.rmtree(path / "stats")
    with pytest.raises(StoreError, match="run mob-builder windows"):
        load_stats(path)


def test_plain_zarr_and_dask_read_the_same_example(store):
    ds = WindowDataset(store, batch_size=16, buffer_size=32)
    batch = next(iter(ds))
    b = 5
    name = ds.shard_names[0][int(batch["shard"][b])]
    first = int(batch["window"][b])
    goal = first + K + int(batch["goal_offset"][b])
    result = subprocess.run([sys.executable, "-c", PLAIN_WINDOWS, str(store), name, str(first), str(goal), str(K + 1)],
                            capture_output=True, text=True, check=True, cwd=store.parent)
    plain = json.loads(result.stdout)
    assert plain["imported_mob"] is False
    assert np.array_equal(np.array(plain["x"], np.float32), batch["x"][b].numpy())
    assert plain["y_sum"] == pytest.approx(float(batch["y"][b].double().sum()))
    assert plain["occupancy_sum"] == int(batch["occupancy"][b].long().sum())
    assert plain["frame_index"] == batch["frame_index"][b].tolist()
    assert np.array_equal(np.array(plain["goal_world"], np.float32), batch["goal_world"][b].numpy())
    assert plain["sequence"] == int(batch["sequence"][b]) and plain["mirrored"] == bool(batch["mirrored"][b])
    volumes, v = batch["volumes"], int(batch["volume_index"][b])
    lo = int(volumes.offsets[v])
    assert plain["bits"] == volumes.bits[lo:lo + len(plain["bits"])].tolist()
    assert plain["shape"] == volumes.shapes[v].tolist()
    stored = MobStore(str(store)).read(name, plain["sequence"])
    assert plain["bits"] == np.packbits(stored.scene.ravel()).tolist()


def test_fsspec_url_reads_like_a_path(store):
    local = next(iter(WindowDataset(store, batch_size=16, buffer_size=32)))
    url = next(iter(WindowDataset(f"file://{store}", batch_size=16, buffer_size=32)))
    assert_same_batches([local], [url])
