"""Schema v2: every array readable by tensorstore (no zarr-python, no package), the README's
readers run, v1 stores upgrade in place (resumably) and train as before, and store arguments are
paths or URLs of known protocols."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from mob_builder.store.location import StoreLocationError, parse_storage_options, store_location
from mob_builder.store.reader import MobStore
from mob_builder.store.upgrade import upgrade_shard
from mob_builder.store.validate import validate_store
from pipeline.cli import app

REPO = Path(__file__).resolve().parents[1]
V1_FIXTURE = Path(__file__).parent / "data" / "store_v1.zarr"

# Reads every array under a local store with tensorstore alone and saves them to an npz: run
# isolated (-I) so that nothing but the standard library, numpy and tensorstore can be imported.
TENSORSTORE_DUMP = textwrap.dedent('''
    import json, os, sys
    import numpy as np, tensorstore as ts
    root, out = sys.argv[1], sys.argv[2]
    arrays = {}
    for folder, _, files in os.walk(root):
        if "zarr.json" not in files:
            continue
        with open(os.path.join(folder, "zarr.json")) as f:
            if json.load(f)["node_type"] != "array":
                continue
        spec = {"driver": "zarr3", "kvstore": {"driver": "file", "path": folder}}
        arrays[os.path.relpath(folder, root)] = ts.open(spec, open=True).result().read().result()
    np.savez(out, **arrays)
    assert not any(m.split(".")[0] in ("zarr", "mob_builder", "pipeline", "hoi_controller") for m in sys.modules)
    print(len(arrays))
''')


def test_tensorstore_alone_reads_every_array_of_a_v2_store(demo_store, tmp_path):
    out = tmp_path / "arrays.npz"
    subprocess.run([sys.executable, "-I", "-c", TENSORSTORE_DUMP, str(demo_store), str(out)], check=True,
                   capture_output=True, text=True, cwd=tmp_path)
    dumped = dict(np.load(out))
    store = MobStore(str(demo_store))
    assert store.version == 2
    expected = {path for path, node in zarr.open_group(str(demo_store), mode="r").members(max_depth=None)
                if isinstance(node, zarr.Array)}
    assert set(dumped) == expected  # every array of every shard, the windows and statistics included
    text_arrays = 0
    for name in store.shard_names:
        table = store.sequence_table(name)
        shard = store.shard(name)
        for path in (p for p in expected if p.startswith(f"shards/{name}/")):
            inner = path[len(f"shards/{name}/"):]
            values = dumped[path]
            if inner.endswith(".utf8"):  # decoded as the README says, equal to our reader's strings
                column = inner.removeprefix("sequence/").removesuffix(".utf8")
                assert values.dtype == np.uint8 and values.ndim == 2
                assert [bytes(r).rstrip(b"\0").decode() for r in values] == table[column].tolist()
                text_arrays += 1
            else:
                np.testing.assert_array_equal(values, np.asarray(shard[inner][...]), err_msg=path)
    assert text_arrays == 10 * len(store.shard_names)


def readme_readers() -> dict[str, str]:
    """The python blocks of the README's section on reading a store without this package, by the
    library each imports."""
    readme = (REPO / "README.md").read_text()
    section = readme.split("### Reading a store without this package", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.DOTALL)
    return {("tensorstore" if "tensorstore" in b.splitlines()[0] else "zarr"): b for b in blocks}


@pytest.mark.parametrize("library", ["zarr", "tensorstore"])
def test_readme_reader_runs_without_the_package(library, demo_store):
    code = readme_readers()[library]
    probe = textwrap.dedent('''
        import json, sys
        print(json.dumps({"sequence_id": sequence_id, "frames": int(poses.shape[0]), "solid": int(scene.sum()),
                          "origin": [float(v) for v in origin], "x_rows": int(x.shape[0]),
                          "imported": sorted({m.split(".")[0] for m in sys.modules} & {"mob_builder", "pipeline",
                                                                                       "hoi_controller", "zarr"})}))
    ''')
    result = subprocess.run([sys.executable, "-I", "-c", code + probe], capture_output=True, text=True,
                            cwd=demo_store.parent, check=True)
    seen = json.loads(result.stdout.strip().splitlines()[-1])
    assert seen["imported"] == (["zarr"] if library == "zarr" else [])
    store = MobStore(str(demo_store))
    shard, row = store.find(seen["sequence_id"])
    assert (shard, row) == (store.shard_names[0], 0)
    ours = store.read(shard, row)
    assert seen["frames"] == ours.poses.shape[0] and seen["solid"] == int(ours.scene.sum())
    assert seen["origin"] == pytest.approx(list(ours.grid.origin))
    assert seen["x_rows"] == store.index[0]["windows"]["windows"]


def test_store_locations_are_paths_or_known_urls(tmp_path):
    assert store_location(f"file://{tmp_path}/a.zarr") == str(tmp_path / "a.zarr")
    assert store_location("s3://bucket/mob.zarr/") == "s3://bucket/mob.zarr"
    assert store_location("memory://x/mob.zarr") == "memory://x/mob.zarr"
    for bad, named in (("foo://bar", "'foo'"), ("file://relative/x", "absolute"), ("s3://", "no location")):
        with pytest.raises(StoreLocationError, match=named):
            store_location(bad)
    assert parse_storage_options(["client_kwargs.endpoint_url=http://h:1", "anon=false", "key=k"]) == {
        "client_kwargs": {"endpoint_url": "http://h:1"}, "anon": False, "key": "k"}
    with pytest.raises(Exception, match="number 1: expected KEY=VALUE") as info:
        parse_storage_options(["s3cr3t"])
    assert "s3cr3t" not in str(info.value)  # a value typed without its key is never echoed


def test_out_takes_file_and_memory_urls_and_refuses_unknown_protocols(walk_corpus, tmp_path):
    runner = CliRunner()
    foo = runner.invoke(app, ["ingest", str(walk_corpus), "--out", "foo://bar", "--workers", "0", "--no-progress"])
    assert foo.exit_code == 2 and "unknown protocol 'foo'" in foo.output
    assert not (Path.cwd() / "foo:").exists()
    target = tmp_path / "data" / "mob.zarr"
    local = runner.invoke(app, ["ingest", str(walk_corpus), "--out", f"file://{target}", "--workers", "0",
                                "--limit", "1", "--no-progress"])
    assert local.exit_code == 0, local.output
    assert (target / "zarr.json").is_file() and not (Path.cwd() / "file:").exists()
    assert MobStore(str(target)).version == 2 and not [p for p in validate_store(str(target)) if p.level == "error"]
    memory = runner.invoke(app, ["ingest", str(walk_corpus), "--out", "memory://tests/mob.zarr", "--workers", "0",
                                 "--limit", "1", "--no-progress"])
    assert memory.exit_code == 0, memory.output
    assert not [p for p in validate_store("memory://tests/mob.zarr") if p.level == "error"]
    assert MobStore("memory://tests/mob.zarr").table["sequence_id"].tolist() == \
        MobStore(str(target)).table["sequence_id"].tolist()
    checked = runner.invoke(app, ["validate", "memory://tests/mob.zarr", "--quick"])
    assert checked.exit_code == 0 and "valid MOB store" in checked.output
    workers = runner.invoke(app, ["ingest", str(walk_corpus), "--out", "memory://tests/other.zarr", "--workers", "2"])
    assert workers.exit_code == 2 and "--workers 0" in workers.output


def _losses(store: Path, out: Path) -> list[float]:
    from hoi_controller.config import load_config
    from hoi_controller.train import RunOptions, train

    config = load_config(None, ["train.batch_size=8", "train.num_workers=0", "train.log_every=1", "train.seed=3"],
                         preset="tiny")
    summary = train(config, RunOptions(stores=[str(store)], out=out, max_steps=1, progress=False, tensorboard=False),
                    log=lambda *a: None)
    return [r["total"] for r in summary["history"]]


def test_v1_store_upgrades_in_place_resumably_and_trains_the_same(tmp_path):
    store_path = tmp_path / "store_v1.zarr"
    shutil.copytree(V1_FIXTURE, store_path)
    before = MobStore(str(store_path))
    table_before = before.table
    seq_before = before.read(before.shard_names[1], 0)
    losses_before = _losses(store_path, tmp_path / "run-v1")

    # an upgrade killed after its first shard: a mixed store still reads and validates (a warning)
    first = zarr.open_group(str(store_path), mode="r+")[f"shards/{before.shard_names[0]}"]
    assert upgrade_shard(first, "first shard")
    # ... and one killed after committing the second but before deleting its v1 arrays
    second = zarr.open_group(str(store_path), mode="r+")[f"shards/{before.shard_names[1]}"]
    attrs = dict(second.attrs["mob_shard"], schema_version=2)
    from mob_builder.store.schema import SEQUENCE_COLUMNS
    from mob_builder.store.writer import write_column

    for column in (c for c in SEQUENCE_COLUMNS if c.dtype == "str"):
        write_column(second["sequence"], column, np.asarray(before.sequence_table(before.shard_names[1])[column.name]),
                     1 << 16, version=2)
    second.attrs["mob_shard"] = attrs
    mixed = validate_store(str(store_path), deep=False)  # structure, versions and text; the deep checks follow
    assert not [p for p in mixed if p.level == "error"], mixed
    assert any("upgrade was interrupted" in p.message for p in mixed)
    assert MobStore(str(store_path)).table["sequence_id"].tolist() == table_before["sequence_id"].tolist()

    result = CliRunner().invoke(app, ["upgrade", str(store_path), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "upgraded 0 shards, 2 already v2, removed 10 v1 arrays" in result.output
    after = MobStore(str(store_path))
    assert after.version == 2 and all(after.shard_version(n) == 2 for n in after.shard_names)
    for name in after.shard_names:
        stored = set(zarr.open_group(str(store_path), mode="r")[f"shards/{name}/sequence"].array_keys())
        assert "sequence_id.utf8" in stored and "sequence_id" not in stored
    problems = validate_store(str(store_path))
    assert not [p for p in problems if p.level == "error"] and not problems, problems
    for key, values in table_before.items():  # the same Python values, dtypes included
        assert after.table[key].dtype == values.dtype and after.table[key].tolist() == values.tolist(), key
    seq_after = after.read(*after.find(str(seq_before.row["sequence_id"])))
    assert seq_after.row.keys() == seq_before.row.keys()
    assert all(np.array_equal(seq_after.row[k], seq_before.row[k]) for k in seq_before.row)
    np.testing.assert_array_equal(seq_after.scene, seq_before.scene)
    assert _losses(store_path, tmp_path / "run-v2") == losses_before  # same seed, same loss
    again = CliRunner().invoke(app, ["upgrade", str(store_path), "--no-progress"])
    assert again.exit_code == 0 and "already schema v2" in again.output


def test_validate_names_a_v2_text_column_that_does_not_decode(store_copy):
    root = zarr.open_group(str(store_copy), mode="r+")
    name = root.attrs["mob_index"]["shards"][0]["name"]
    array = root[f"shards/{name}/sequence/corpus.utf8"]
    raw = np.asarray(array[...])
    raw[0, 0] = 0xFF  # not UTF-8
    array[...] = raw
    problems = [p for p in validate_store(str(store_copy), deep=False) if p.level == "error"]
    assert [p.where for p in problems] == [f"shards/{name}/sequence/corpus.utf8"]
    assert "not UTF-8" in problems[0].message
