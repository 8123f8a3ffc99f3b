"""The store contract: what a reader with plain zarr + dask sees, and what validate catches."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import zarr

from mob_builder.store.reader import MobStore
from mob_builder.store.schema import schema_table
from mob_builder.store.validate import validate_store

PLAIN_READER = textwrap.dedent('''
    import json, sys
    import numpy as np, zarr, dask.array as da
    root = zarr.open_group(sys.argv[1], mode="r")
    assert root.attrs["mob_schema_version"] == 2
    shard = root.attrs["mob_index"]["shards"][0]["name"]
    g = root["shards"][shard]
    seq = g["sequence"]
    s = 0
    lo, n = int(seq["frame_offset"][s]), int(seq["frame_count"][s])
    poses = da.from_zarr(g["frame"]["poses"])[lo:lo + n].compute()
    joints = da.from_zarr(g["frame"]["joints"])[lo:lo + n].compute()
    off, nb = int(seq["occ_offset"][s]), int(seq["occ_nbytes"][s])
    shape = tuple(int(v) for v in seq["occ_shape"][s])
    bits = da.from_zarr(g["occupancy"]["bits"])[off:off + nb].compute()
    volume = np.unpackbits(bits, count=int(np.prod(shape))).reshape(shape).astype(bool)
    origin, unit = seq["occ_origin"][s], float(seq["occ_unit"][s])
    # the pelvis of every frame lies in free space (False) of its volume
    idx = np.floor((joints[:, 0] - origin) / unit).astype(int)
    print(json.dumps({
        "sequence_id": bytes(seq["sequence_id.utf8"][s]).rstrip(b"\\0").decode(), "frames": n, "shape": shape, "unit": unit,
        "solid": int(volume.sum()), "poses_sum": float(poses.astype(np.float64).sum()),
        "pelvis_free": bool((~volume[tuple(idx.T)]).all()),
        "imported_mob": any(m.split(".")[0] in ("mob_builder", "pipeline", "hoi_controller") for m in sys.modules),
    }))
''')


@pytest.fixture(scope="module")
def small_store(bare_store):
    """Three walks recorded at 120, 59.94 and 30 fps (both AMASS rate keys), no windows (conftest's)."""
    return bare_store


def test_plain_zarr_and_dask_reconstruct_a_sequence(small_store):
    result = subprocess.run([sys.executable, "-c", PLAIN_READER, str(small_store)], capture_output=True, text=True,
                            check=True, cwd=small_store.parent)
    plain = json.loads(result.stdout)
    assert plain["imported_mob"] is False
    store = MobStore(str(small_store))
    ours = store.read(*store.find(plain["sequence_id"]))
    assert plain["frames"] == ours.poses.shape[0]
    assert tuple(plain["shape"]) == ours.scene.shape
    assert plain["solid"] == int(ours.scene.sum())
    assert plain["poses_sum"] == pytest.approx(float(ours.poses.astype(np.float64).sum()))
    assert plain["pelvis_free"] is True
    assert 0 < plain["solid"] < np.prod(plain["shape"])


def test_store_records_provenance(small_store):
    store = MobStore(str(small_store))
    table = store.table
    assert sorted(table["source_fps"].round(2)) == [30.0, 59.94, 120.0]
    assert set(table["corpus"]) == {"amass"}
    assert all(len(h) == 64 for h in table["source_sha256"])
    assert set(table["body_model"]) == {"mannequin-wooden"}
    assert (table["fps"] == 30).all() and (table["occ_unit"] == 0.04).all()
    assert (table["num_betas"] == 16).all()
    assert set(table["split"]) <= {"train", "test"}
    seq = store.read(*store.find(table["sequence_id"][0]))
    # floor at the lowest vertex: the lowest free voxel layer is at z = 0
    free_layers = np.nonzero((~seq.scene).any(axis=(0, 1)))[0]
    assert seq.grid.origin[2] + free_layers[0] * seq.grid.unit == pytest.approx(0.0, abs=1e-6)
    assert store.attrs["mob"]["conventions"]["up"] == "+z"


def test_schema_table_lists_every_array():
    table = schema_table()
    for name in ("sequence/occ_origin", "frame/poses", "occupancy/bits", "sequence/source_sha256.utf8"):
        assert f"`{name}`" in table


def corrupt_copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    root = zarr.open_group(str(dst), mode="r+")
    return root, root.attrs["mob_index"]["shards"][0]["name"]


def test_validate_passes_then_catches_corruption(small_store, tmp_path):
    assert [p for p in validate_store(str(small_store)) if p.level == "error"] == []

    root, shard = corrupt_copy(small_store, tmp_path / "offsets.zarr")
    arr = root[f"shards/{shard}/sequence/frame_offset"]
    arr[0] = 5
    errors = [str(p) for p in validate_store(str(tmp_path / "offsets.zarr")) if p.level == "error"]
    assert any("frame_offset" in e for e in errors), errors

    root, shard = corrupt_copy(small_store, tmp_path / "flipped.zarr")
    bits = root[f"shards/{shard}/occupancy/bits"]
    bits[:] = np.invert(bits[:])  # free <-> solid: the joints now sit in solid space
    errors = [str(p) for p in validate_store(str(tmp_path / "flipped.zarr")) if p.level == "error"]
    assert any("free space" in e for e in errors), errors

    root, shard = corrupt_copy(small_store, tmp_path / "missing.zarr")
    del root["shards"][shard]
    errors = [str(p) for p in validate_store(str(tmp_path / "missing.zarr")) if p.level == "error"]
    assert any("missing" in e and shard in e for e in errors), errors

    root, shard = corrupt_copy(small_store, tmp_path / "nan.zarr")
    trans = root[f"shards/{shard}/frame/trans"]
    trans[3] = np.nan
    errors = [str(p) for p in validate_store(str(tmp_path / "nan.zarr")) if p.level == "error"]
    assert any("non-finite" in e for e in errors), errors


def test_validate_rejects_non_stores(tmp_path):
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w")
    problems = validate_store(str(tmp_path / "plain.zarr"))
    assert problems and "not a MOB store" in problems[0].message
    assert "not a readable" in validate_store(str(tmp_path / "nothing"))[0].message


def test_render_draws_a_sequence(small_store, tmp_path):
    from PIL import Image
    from typer.testing import CliRunner

    from pipeline.cli import app

    sid = str(MobStore(str(small_store)).table["sequence_id"][1])
    out = tmp_path / "seq.png"
    result = CliRunner().invoke(app, ["render", str(small_store), "--sequence", sid, "--out", str(out)])
    assert result.exit_code == 0, result.output
    image = np.asarray(Image.open(out).convert("L"))
    assert image.shape[0] > 300 and image.shape[1] > 600 and image.std() > 10  # a drawing, not a blank page
    missing = CliRunner().invoke(app, ["render", str(small_store), "--sequence", "amass/nope#0", "--out", str(out)])
    assert missing.exit_code == 2 and "no sequence" in missing.output
