"""``windows --force`` and the statistics are replaced atomically: a run killed at any point leaves a
store that validates and reads with the windows it had, and the next run cleans up and finishes."""

import os
import shutil

import numpy as np
import pytest
import zarr

import mob_builder.store.windows as windows_module
import pipeline.windows as pipeline_windows
from hoi_controller.data import WindowDataset, load_stats
from mob_builder.errors import StoreError
from mob_builder.store.validate import validate_store
from pipeline.windows import build_windows


class Killed(BaseException):
    """Stands in for SIGKILL: not an Exception, so no task runner catches it as a shard failure."""


@pytest.fixture
def store(store_copy):
    """A private copy of conftest's three walks, one shard each, windows (hard contacts) and statistics."""
    return store_copy


def index(path) -> list[dict]:
    return zarr.open_group(str(path), mode="r").attrs["mob_index"]["shards"]


def group_of(entry) -> str:
    """The windows group an entry names, read straight from the index (the public contract)."""
    return entry["windows"].get("group", "windows")


def stored_x(path) -> dict[tuple[int, int], np.ndarray]:
    """(shard number, window) -> x, with plain zarr from the groups the index names."""
    root = zarr.open_group(str(path), mode="r")
    out = {}
    for number, entry in enumerate(index(path)):
        x = root[f"shards/{entry['name']}/{group_of(entry)}/x"][...]
        out.update({(number, w): x[w] for w in range(x.shape[0])})
    return out


def streamed_x(path) -> dict[tuple[int, int], np.ndarray]:
    """(shard number, first window) -> x of the first step of every example the loader yields."""
    out = {}
    for batch in WindowDataset(str(path), split="all", batch_size=64, buffer_size=128):
        for shard, window, x in zip(batch["shard"], batch["window"], batch["x"][:, 0]):
            out[(int(shard), int(window))] = x.numpy()
    return out


def assert_reads(path, expected: dict) -> None:
    got = streamed_x(path)
    assert got and set(got) <= set(expected)
    assert all(np.array_equal(v, expected[k]) for k, v in got.items())


def errors(path) -> list[str]:
    return [str(p) for p in validate_store(str(path)) if p.level == "error"]


def window_dirs(path) -> dict[str, list[str]]:
    """Windows and statistics groups on disk: shard name -> windows*, and 'root' -> stats*."""
    out = {e["name"]: sorted(n for n in os.listdir(path / "shards" / e["name"]) if n.startswith("windows"))
           for e in index(path)}
    out["root"] = sorted(n for n in os.listdir(path) if n.startswith("stats"))
    return out


def assert_clean(path) -> None:
    """Exactly the named groups are on disk, statistics under their documented name."""
    assert window_dirs(path) == dict({e["name"]: [group_of(e)] for e in index(path)}, root=["stats"])


def kill_when(monkeypatch, module, name, hit):
    """Make ``module.name`` raise :class:`Killed` on the first call for which ``hit(*args)`` holds."""
    real = getattr(module, name)

    def wrapper(*args, **kwargs):
        if hit(*args, **kwargs):
            raise Killed
        return real(*args, **kwargs)
    monkeypatch.setattr(module, name, wrapper)


def test_killed_while_writing_the_first_new_group(store, monkeypatch):
    old = stored_x(store)
    calls = []
    kill_when(monkeypatch, windows_module, "_array", lambda *a: calls.append(1) or len(calls) == 3)
    with pytest.raises(Killed):
        build_windows(str(store), workers=0, progress=False, force=True, soft_contacts=True)
    monkeypatch.undo()
    assert errors(store) == []
    assert_reads(store, old)
    assert load_stats(store)["x_mean"].shape == (269,)
    summary = build_windows(str(store), workers=0, progress=False)  # plain rerun: cleans up
    assert summary.removed and summary.built == 0
    assert_clean(store)
    assert errors(store) == []
    assert_reads(store, old)


def test_killed_after_every_new_group_before_the_switch(store, monkeypatch):
    old, names = stored_x(store), [group_of(e) for e in index(store)]
    kill_when(monkeypatch, windows_module, "_array", lambda group, *a: group.path.startswith("stats"))
    with pytest.raises(Killed):
        build_windows(str(store), workers=0, progress=False, force=True, soft_contacts=True)
    monkeypatch.undo()
    assert [group_of(e) for e in index(store)] == names
    assert errors(store) == []
    assert_reads(store, old)
    load_stats(store)
    build_windows(str(store), workers=0, progress=False, force=True, soft_contacts=True)  # forced rerun finishes
    assert_clean(store)
    assert errors(store) == []
    new = stored_x(store)
    assert any(not np.array_equal(new[k], old[k]) for k in old)  # soft contacts did change the features
    assert_reads(store, new)


def test_killed_after_the_switch_while_deleting_old_groups(store, monkeypatch):
    kill_when(monkeypatch, windows_module, "_delete", lambda group, name: name == "windows")
    with pytest.raises(Killed):
        build_windows(str(store), workers=0, progress=False, force=True, soft_contacts=True)
    monkeypatch.undo()
    assert all(group_of(e) != "windows" for e in index(store))
    assert errors(store) == []
    new = stored_x(store)
    assert_reads(store, new)
    load_stats(store)
    summary = build_windows(str(store), workers=0, progress=False)
    assert summary.removed and summary.built == 0
    assert_clean(store)
    assert errors(store) == []
    assert_reads(store, new)


def test_a_failed_shard_switches_no_rebuilt_windows(store, monkeypatch):
    old = stored_x(store)
    second = index(store)[1]["name"]
    real = pipeline_windows.build_shard_windows

    def fail_second(path, shard, soft=False, *rest):
        if shard == second:
            raise ValueError("boom")
        return real(path, shard, soft, *rest)
    monkeypatch.setattr(pipeline_windows, "build_shard_windows", fail_second)
    with pytest.raises(StoreError, match=f"{second}.*boom"):
        build_windows(str(store), workers=0, progress=False, force=True, soft_contacts=True)
    assert_clean(store)
    assert errors(store) == []
    assert_reads(store, old)


def pooled_mean(path) -> np.ndarray:
    """Mean of x over all train windows, from the shards' sums (plain zarr, groups the index names)."""
    root = zarr.open_group(str(path), mode="r")
    entries = index(path)
    total = sum(root[f"shards/{e['name']}/{group_of(e)}/stats/x_sum"][...].astype(np.float64) for e in entries)
    return total / sum(e["windows"]["train_windows"] for e in entries)


def test_statistics_finished_after_a_run_killed_between_commit_and_statistics(store, monkeypatch):
    # the second shard gets new windows (soft contacts) as a first build, and the run dies right after
    # committing them, before the statistics: these are stale until the next run rewrites them
    root = zarr.open_group(str(store), mode="r+")
    attrs = root.attrs["mob_index"]
    attrs["shards"][1] = {k: v for k, v in attrs["shards"][1].items() if k != "windows"}
    root.attrs.update({"mob_index": attrs})
    real = pipeline_windows.commit_windows

    def commit_then_die(*args, **kwargs):
        real(*args, **kwargs)
        raise Killed
    monkeypatch.setattr(pipeline_windows, "commit_windows", commit_then_die)
    with pytest.raises(Killed):
        build_windows(str(store), workers=0, progress=False, soft_contacts=True)
    monkeypatch.undo()
    assert errors(store) == []
    stale = zarr.open_group(str(store), mode="r")["stats/x_mean"][...]
    assert not np.allclose(stale, pooled_mean(store), atol=1e-6)
    build_windows(str(store), workers=0, progress=False)
    assert np.allclose(zarr.open_group(str(store), mode="r")["stats/x_mean"][...], pooled_mean(store), atol=1e-5)
    assert_clean(store)


def test_store_without_group_names_reads_validates_and_rebuilds(store):
    # a store written before group names existed: entries and statistics name no group
    root = zarr.open_group(str(store), mode="r+")
    attrs = root.attrs.asdict()
    shards = [dict(e, windows={k: v for k, v in e["windows"].items() if k not in ("group", "created")})
              for e in attrs["mob_index"]["shards"]]
    stats = {k: v for k, v in attrs["mob_window_stats"].items() if k not in ("group", "windows_digest")}
    root.attrs.update({"mob_index": dict(attrs["mob_index"], shards=shards), "mob_window_stats": stats})
    assert errors(store) == []
    old = stored_x(store)
    assert_reads(store, old)
    assert load_stats(store)["x_std"].shape == (269,)
    build_windows(str(store), workers=0, progress=False, force=True, soft_contacts=True)
    assert all(group_of(e) != "windows" for e in index(store))
    assert_clean(store)
    assert errors(store) == []
    assert_reads(store, stored_x(store))


def test_readers_follow_the_group_the_index_names(store):
    build_windows(str(store), workers=0, progress=False, force=True)
    entry = index(store)[1]
    group = group_of(entry)
    assert group != "windows" and group.startswith("windows.")
    zarr.open_group(str(store), mode="r+").create_group(f"shards/{entry['name']}/windows")  # a decoy
    assert_reads(store, stored_x(store))
    assert any(f"shards/{entry['name']}/windows" in str(p) and p.level == "warning" for p in validate_store(str(store)))
    shutil.rmtree(store / "shards" / entry["name"] / group / "x")
    assert any(f"shards/{entry['name']}/{group}/x" in e for e in errors(store))
    with pytest.raises(StoreError, match=f"{entry['name']}.*{group}/x"):
        list(WindowDataset(str(store), split="all", batch_size=64, buffer_size=128))


def test_a_group_name_outside_the_shard_is_refused(store):
    root = zarr.open_group(str(store), mode="r+")
    attrs = root.attrs["mob_index"]
    first = attrs["shards"][0]
    first["windows"] = dict(first["windows"], group=f"../{attrs['shards'][1]['name']}/windows")
    root.attrs.update({"mob_index": attrs})
    assert any(first["name"] in e and "../" in e for e in errors(store))
    with pytest.raises(StoreError, match=f"{first['name']}.*windows group"):
        WindowDataset(str(store), split="all")
    with pytest.raises(StoreError, match=f"{first['name']}.*windows group"):
        build_windows(str(store), workers=0, progress=False, force=True)
