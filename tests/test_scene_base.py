"""The Scene seam: static scenes, saving and loading them, and a MOB sample as a scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mob_builder.canonical.occupancy import canonical_occupancy
from mob_builder.grid import VoxelGrid
from mob_builder.scene import SceneError, StaticScene, load_scene


def _scene() -> StaticScene:
    volume = np.zeros((20, 30, 10), dtype=bool)
    volume[:, :, 0] = True  # a floor
    volume[5:8, 10:12, :6] = True  # a pillar
    return StaticScene(volume, VoxelGrid((-0.4, -0.6, -0.04), 0.04, volume.shape), name="pillar")


def test_static_scene_is_one_volume_for_all_time():
    scene = _scene()
    now, later = scene.occupancy_at(0.0), scene.occupancy_at(12.5)
    assert now is later and len(now) == 1  # not recomputed
    index = torch.zeros(3, dtype=torch.long)
    points = torch.tensor([[[-0.4 + 6.5 * 0.04, -0.6 + 10.5 * 0.04, 0.1]],  # inside the pillar
                           [[0.0, 0.0, 0.2]],  # free air
                           [[5.0, 0.0, 0.2]]], dtype=torch.float64)  # outside the volume: solid
    assert now.solid_at(index, points)[:, 0].tolist() == [True, False, True]
    occupancy = canonical_occupancy(now, index[:1], torch.tensor([[0.0, 0.0, 0.9]]), torch.zeros(1))
    assert occupancy.shape == (1, 25**3) and 0 < int(occupancy.sum()) < 25**3


def test_saved_scene_round_trips_without_pickle(tmp_path):
    scene = _scene()
    path = scene.save(tmp_path / "pillar.npz")
    loaded = load_scene(path)
    np.testing.assert_array_equal(loaded.volume, scene.volume)
    assert loaded.grid == scene.grid and loaded.name == "pillar"
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize("damage, message", [
    (lambda d: d.pop("bits"), "no 'bits' member"),
    (lambda d: d.update(format=np.int64(99)), "scene format 99"),
    (lambda d: d.update(unit=np.float64(-1.0)), "must be finite"),
    (lambda d: d.update(shape=np.array([4096, 4096, 4096])), "limit"),
    (lambda d: d.update(bits=np.zeros(3, dtype=np.uint8)), "needs"),
    (lambda d: d.update(bits=np.array([object()], dtype=object)), "not a readable scene file|damaged"),
])
def test_damaged_scene_files_name_the_file_and_problem(tmp_path, damage, message):
    path = _scene().save(tmp_path / "s.npz")
    with np.load(path, allow_pickle=True) as data:
        members = {k: data[k] for k in data.files}
    damage(members)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **members)
    with pytest.raises(SceneError, match=message) as info:
        load_scene(bad)
    assert "bad.npz" in str(info.value)


def test_a_compressed_bits_bomb_is_refused_before_decompressing(tmp_path):
    members = {"format": np.int64(1), "kind": np.str_("static"), "shape": np.array([4, 4, 4]),
               "origin": np.zeros(3), "unit": np.float64(0.1), "bits": np.zeros(32 << 20, dtype=np.uint8)}
    bomb = tmp_path / "bomb.npz"
    np.savez_compressed(bomb, **members)
    assert bomb.stat().st_size < 200_000  # 32 MB of zeros inside
    with pytest.raises(SceneError, match=r"bomb\.npz: damaged scene file \(member bits\.npy unpacks to"):
        load_scene(bomb)


def test_mesh_grid_refuses_non_finite_bounds():
    from mob_builder.scene.voxels import mesh_grid

    with pytest.raises(SceneError, match=r"door\.yaml: the scene's bounds .* are not finite"):
        mesh_grid(np.array([0.0, 0.0, np.nan]), np.array([1.0, 1.0, 1.0]), 0.04, "door.yaml")


def test_not_a_scene_file(tmp_path):
    bad = tmp_path / "junk.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(SceneError, match="junk.npz: not a readable scene file"):
        load_scene(bad)


def test_mob_sample_as_scene(walk_store):
    from mob_builder.store.reader import MobStore

    store = MobStore(str(walk_store))
    sequence_id = str(store.table["sequence_id"][0])
    scene = StaticScene.from_store(walk_store, sequence_id)
    shard, row = store.find(sequence_id)
    stored = store.read(shard, row)
    np.testing.assert_array_equal(scene.volume, stored.scene)
    assert scene.grid == stored.grid and scene.name == sequence_id
