"""Dynamic and YAML scenes, presets, scans, the one source loader and the scene CLI."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
import yaml

from mob_builder.canonical.occupancy import canonical_occupancy
from mob_builder.scene import SceneError, load_scene, load_scene_source
from mob_builder.scene.dynamic import DynamicScene
from mob_builder.scene.mesh import clean_mesh, concatenate
from mob_builder.scene.voxels import voxelize_mesh
from mob_builder.scene.yaml_scene import PRESETS, box_mesh, scene_from_spec

DOOR = {"min": [0.0, -0.175, 0.0], "max": [1.5, 0.175, 2.2]}


def doors_spec(**extra) -> dict:
    spec = {"unit": 0.04, "bounds": [[-2, -2, -0.02], [2, 2, 2.3]],
            "moving": [{"name": f"door{n}", "box": copy.deepcopy(DOOR),
                        "motion": {"rotate": {"deg_per_s": 15, "phase_deg": 120 * n + 7}}} for n in range(3)]}
    spec.update(extra)
    return spec


def posed_reference(scene, specs, t):
    """The parts posed at t, voxelized directly on the scene's grid."""
    posed = []
    for part, spec in zip(scene.parts, specs):
        rotation, offset = part.motion.pose(t)
        posed.append(box_mesh(spec["box"]["min"], spec["box"]["max"]).transformed(rotation, offset))
    return voxelize_mesh(clean_mesh(concatenate(posed)), scene.grid)


@pytest.fixture(scope="module")
def doors():
    return scene_from_spec(doors_spec(), "doors.yaml")


def test_dynamic_occupancy_equals_voxelizing_the_posed_parts(doors):
    assert isinstance(doors, DynamicScene) and doors.dynamic
    for t in (0.0, 1.3, 4.1):
        volume, grid = doors.grid_at(t)
        reference = posed_reference(doors, doors_spec()["moving"], t)
        iou = (volume & reference).sum() / (volume | reference).sum()
        assert iou >= 0.98, (t, iou)
    # a full turn of 120 degrees (8 s at 15 deg/s) brings the three doors back onto each other
    np.testing.assert_array_equal(doors.grid_at(0.5)[0], doors.grid_at(8.5)[0])


def test_slide_and_keyframed_parts_follow_their_poses():
    # corners off the voxel lattice: a face exactly on a voxel face may fall on either side once posed
    boxes = [{"min": [-1.011, -0.213, 0.007], "max": [-0.617, 0.195, 0.813]},
             {"min": [0.309, 0.291, 0.211], "max": [0.893, 0.707, 0.619]}]
    spec = {"unit": 0.04, "bounds": [[-2, -2, -0.5], [2, 2, 2]], "moving": [
        {"box": boxes[0], "motion": {"slide": {"path": [[0, 0, 0], [1.5, 0, 0]], "speed": 0.5}}},
        {"box": boxes[1], "motion": {"keyframes": [{"t": 0}, {"t": 2, "translate": [0, 0, 0.5],
                                                              "quat": [math.cos(0.4), math.sin(0.4), 0, 0]}]}}]}
    scene = scene_from_spec(spec, "moving.yaml")
    for t in (0.0, 1.0, 4.5):  # 4.5 s: the slide is on its way back (pingpong)
        volume, _ = scene.grid_at(t)
        reference = posed_reference(scene, spec["moving"], t)
        assert (volume & reference).sum() / (volume | reference).sum() >= 0.98, t
    assert np.allclose(scene.parts[0].motion.pose(4.5)[1], [0.75, 0, 0])


def test_occupancy_at_is_the_volume_the_controller_reads(doors):
    point = torch.tensor([[[0.0, 1.0, 1.0]]], dtype=torch.float64)  # on door0's arc, 1 m from the axis
    index = torch.zeros(1, dtype=torch.long)
    solid = []
    for t in np.arange(0, 8, 0.5):
        volumes = doors.occupancy_at(float(t))
        assert len(volumes) == 1
        solid.append(bool(volumes.solid_at(index, point)[0, 0]))
    assert any(solid) and not all(solid)  # the doors sweep through it
    occupancy = canonical_occupancy(doors.occupancy_at(2.0), index, torch.tensor([[0.0, 0.0, 0.9]]), torch.zeros(1))
    assert 0 < int(occupancy.sum()) < occupancy.numel()


def test_steps_reuse_volumes_without_leaking_marks_or_changing_held_ones(doors):
    # a step restores only the boxes a pooled volume's previous use marked: a run of steps must
    # give the voxels of a scene that never reused one, and must leave volumes the caller holds alone
    held = doors.occupancy_at(1.9)
    kept = held.solid.clone()
    buffers = set()
    for t in (0.0, 0.7, 3.1, 5.9, 2.2, 7.4, 0.7, 11.3, 6.05, 4.4, 9.9, 1.2):
        stepped = doors.occupancy_at(t)
        fresh = DynamicScene(doors.base, doors.grid, doors.parts)  # its first step: a fresh copy of the base
        assert torch.equal(stepped.solid, fresh.occupancy_at(t).solid), t
        buffers.add(stepped.solid.data_ptr())
        del stepped
    assert torch.equal(held.solid, kept)
    assert len(buffers) <= 6  # volumes are reused once nobody holds them: memory stays bounded
    assert doors.occupancy_at(4.4) is doors.occupancy_at(4.4)  # the recent times cost nothing


def test_saved_dynamic_scene_loads_without_the_sources(tmp_path, doors):
    path = doors.save(tmp_path / "doors.npz")
    with np.load(path, allow_pickle=False) as data:  # readable without unpickling
        assert str(data["kind"]) == "dynamic"
    loaded = load_scene(path)
    assert isinstance(loaded, DynamicScene) and loaded.grid == doors.grid
    for t in (0.0, 3.7):
        np.testing.assert_array_equal(loaded.grid_at(t)[0], doors.grid_at(t)[0])


@pytest.mark.parametrize("change, message", [
    (lambda s: s.update(colour="red"), r"unknown key\(s\) \['colour'\]"),
    (lambda s: s["moving"][0].pop("box"), "needs exactly one of 'mesh' or 'box'"),
    (lambda s: s["moving"][0]["motion"]["rotate"].update(speed=3), r"moving\[0\]\.motion\.rotate: unknown key"),
    (lambda s: s["moving"][1].update(motion={"spin": {}}), r"unknown key\(s\) \['spin'\]"),
    (lambda s: s["moving"][2]["box"].update(max=[0, 0, 0]), "must exceed min"),
    (lambda s: s.update(static=[{"mesh": "missing.obj"}]), "static\\[0\\]: .*missing.obj: no such mesh file"),
    (lambda s: s.update(bounds=[[0, 0, 0], [4000, 4000, 3]]), "voxels \\(limit"),
    (lambda s: s["moving"][0]["motion"]["rotate"].update(deg_per_s=1.0e-320), r"deg_per_s: must be 0 \(still\)"),
    (lambda s: s["moving"][0]["motion"]["rotate"].update(deg_per_s=1e5), r"deg_per_s: must be 0 \(still\)"),
    (lambda s: s["moving"][0]["motion"]["rotate"].update(deg_per_s=True), r"deg_per_s: expected a number, got True"),
    (lambda s: s["moving"][0]["motion"]["rotate"].update(deg_per_s=float("nan")), r"deg_per_s: expected a finite number"),
    (lambda s: s["moving"][0]["motion"]["rotate"].update(center=[0, 1]), r"rotate\.center: expected 3 finite numbers, got \[0, 1\]"),
    (lambda s: s.update(unit="fine"), r"bad\.yaml: unit: expected a number, got 'fine'"),
    (lambda s: s.update(floor="ground"), r"floor 'ground' is not 'auto', 'none' or a finite height"),
    (lambda s: s.update(floor=float("inf")), r"floor inf is not 'auto', 'none' or a finite height"),
    (lambda s: s.update(unit=10 ** 400), r"unit: expected a number, got 1000000000"),
    (lambda s: s["moving"][2]["box"].update(max=[1, 1, 10 ** 400]), r"moving\[2\]\.box\.max: expected 3 numbers"),
    (lambda s: s["moving"][0].update(translate=[True, 0, 0]), r"moving\[0\]\.translate: expected 3 numbers"),
    (lambda s: s.update({1: "x", "colour": "y"}), r"unknown key\(s\) \['colour', 1\]"),
    (lambda s: s["moving"][0]["motion"]["rotate"].update(phase_deg="a"), r"rotate\.phase_deg: expected a number"),
])
def test_bad_yaml_scenes_name_the_file_and_the_problem(tmp_path, change, message):
    spec = doors_spec()
    change(spec)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(SceneError, match=message) as info:
        load_scene_source(path)
    assert "bad.yaml" in str(info.value)


def test_a_yaml_scene_keeps_its_own_unit_unless_one_is_given(tmp_path):
    path = tmp_path / "coarse.yaml"
    path.write_text(yaml.safe_dump(doors_spec(unit=0.08)))
    assert load_scene_source(path).unit == 0.08
    assert load_scene_source(path, unit=0.05).unit == 0.05
    spec = doors_spec()
    spec.pop("unit")
    path.write_text(yaml.safe_dump(spec))
    assert load_scene_source(path).unit == 0.04  # no unit of its own: the default
    assert load_scene_source("sliding-obstacle", unit=0.08).unit == 0.08  # a preset's is overridden too


def test_presets_are_the_papers_revolving_door_and_a_sliding_obstacle():
    door = PRESETS["revolving-door"]["moving"]
    assert len(door) == 3 and {d["motion"]["rotate"]["deg_per_s"] for d in door} == {15.0}
    widths = {round(d["box"]["max"][1] - d["box"]["min"][1], 3) for d in door}
    assert widths == {0.35} and {d["box"]["max"][0] for d in door} == {1.5}
    scene = load_scene_source("sliding-obstacle", unit=0.1)
    assert scene.dynamic and scene.grid.unit == 0.1
    now, later = scene.grid_at(0.0)[0], scene.grid_at(4.0)[0]
    assert now.sum() == pytest.approx(later.sum(), rel=0.05) and (now != later).any()


def test_scan_points_give_a_floor_surfaces_and_free_space(tmp_path):
    rng = np.random.default_rng(3)
    floor = np.c_[rng.uniform(-2, 2, (20000, 2)), rng.normal(0.0, 0.003, 20000)]
    top = np.c_[rng.uniform(0.0, 1.0, (3000, 2)), np.full(3000, 0.45)]  # a table top scanned from above
    path = tmp_path / "scan.npz"
    np.savez(path, points=np.concatenate([floor, top]))
    scene = load_scene_source(path, unit=0.05)
    volume, grid = scene.grid_at()
    z = grid.origin[2] + grid.unit * (np.arange(grid.shape[2]) + 0.5)
    i, j = (int((v - grid.origin[a]) / grid.unit) for a, v in enumerate((0.5, 0.5)))
    assert volume[:, :, z < -0.06].all()  # below the detected floor
    top_layer = int((0.45 - grid.origin[2]) / grid.unit)
    assert volume[i, j, top_layer] and not volume[i, j, (z > 0.1) & (z < 0.35)].any()  # carved under the top
    far = int((-1.5 - grid.origin[0]) / grid.unit)
    assert not volume[far, far, z > 0.1].any()


def test_source_loader_dispatches_and_refuses_unknown_files(tmp_path, doors):
    box = box_mesh([0, 0, 0], [0.5, 0.5, 0.5])
    obj = tmp_path / "box.obj"
    obj.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in box.vertices)
                   + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in box.faces))
    mesh_scene = load_scene_source(obj, unit=0.1, floor="auto")
    assert not mesh_scene.dynamic and mesh_scene.grid_at()[0].sum() > 0
    saved = load_scene_source(mesh_scene.save(tmp_path / "box.npz"))
    np.testing.assert_array_equal(saved.grid_at()[0], mesh_scene.grid_at()[0])
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(SceneError, match="notes.txt: .txt is not a scene"):
        load_scene_source(tmp_path / "notes.txt")
    with pytest.raises(SceneError, match="no such scene file, and not a preset"):
        load_scene_source("revolving-doors")


def test_scene_cli_voxelizes_and_renders(tmp_path):
    from typer.testing import CliRunner

    from pipeline.cli import app

    box = box_mesh([0.02, 0.02, 0.02], [0.48, 0.48, 0.48])  # faces inside voxels: 5 x 5 x 5
    obj = tmp_path / "box.obj"
    obj.write_text("".join(f"v {x} {z} {-y}\n" for x, y, z in box.vertices)  # written y-up
                   + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in box.faces))
    runner = CliRunner()
    out = tmp_path / "box.npz"
    result = runner.invoke(app, ["scene", "voxelize", str(obj), "--unit", "0.1", "--up", "y", "--out", str(out)])
    assert result.exit_code == 0, result.output
    volume, grid = load_scene(out).grid_at()
    assert volume.sum() == 5 * 5 * 5 and grid.upper[2] >= 2.5  # the box stands up, headroom above it
    png = tmp_path / "box.png"
    result = runner.invoke(app, ["scene", "render", str(out), "--out", str(png)])
    assert result.exit_code == 0 and png.stat().st_size > 1000
    result = runner.invoke(app, ["scene", "voxelize", str(tmp_path / "nope.obj"), "--out", str(out)])
    assert result.exit_code == 2 and "nope.obj" in result.output and "Traceback" not in result.output


def _members(path):
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("damage, message", [
    # 8 MB of zeros compress to a few kB: refused from the zip's sizes, never decompressed
    (lambda d: d.update(part0_bits=np.zeros(8 << 20, dtype=np.uint8)), r"part0_bits\.npy unpacks to"),
    (lambda d: d.update(parts=np.int64(10**9)), "moving parts"),
    # a step restores only the parts' posed boxes: samples far outside a part's box are refused
    (lambda d: d.update(part1_samples=d["part1_samples"] + np.float32(40.0)), "part 'door1' has surface samples "
                                                                                 "outside its box"),
])
def test_saved_dynamic_scene_members_are_bounded_before_decompressing(tmp_path, doors, damage, message):
    members = _members(doors.save(tmp_path / "doors.npz"))
    damage(members)
    bad = tmp_path / "bad.npz"
    np.savez_compressed(bad, **members)
    with pytest.raises(SceneError, match=message) as info:
        load_scene(bad)
    assert "bad.npz" in str(info.value)


def test_parts_together_are_bounded_by_the_voxel_limit(tmp_path, doors):
    path = doors.save(tmp_path / "doors.npz")
    one = int(np.prod(doors.parts[0].grid.shape))
    limit = int(np.prod(doors.grid.shape)) + 2 * one  # each part fits, the volume and all three do not
    with pytest.raises(SceneError, match=r"doors\.npz: the volume and parts 0-2 are .* voxels together"):
        load_scene(path, max_voxels=limit)
