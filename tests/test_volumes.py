"""Scene volumes (mob_builder.canonical.volumes): one type, one voxel-index definition, preparations kept
on the instance and shared by everything that reads a batch."""

from __future__ import annotations

import gc
import pickle
import weakref

import numpy as np
import pytest
import torch

from hoi_controller.config import load_config
from hoi_controller.model import Controller
from hoi_controller.train import rollout_losses
from mob_builder.canonical import volumes as volumes_module
from mob_builder.canonical.features import STATE_LAYOUT, TARGET_LAYOUT, state_joints, state_world_joints
from mob_builder.canonical.volumes import SceneVolumes, padded_index, voxel_index
from mob_builder.grid import VoxelGrid
from mob_builder.voxelize import MotionVoxelizer


def random_volumes(seed: int = 0) -> tuple[list[np.ndarray], list, list]:
    rng = np.random.default_rng(seed)
    shapes = [(9, 7, 11), (5, 6, 4)]
    dense = [rng.random(s) < 0.4 for s in shapes]
    return dense, [(0.3, -0.2, -0.1), (-1.0, 0.5, 0.0)], [0.05, 0.04]


def points_on_and_near_voxel_faces(origin, unit, shape, seed: int) -> np.ndarray:
    """World points [P, 3]: random ones, ones exactly on voxel faces (in float64), and ones just
    beside them, inside and around the volume."""
    rng = np.random.default_rng(seed)
    k = rng.integers(-2, np.array(shape) + 2, size=(300, 3)).astype(np.float64)
    faces = np.asarray(origin) + k * unit
    nudged = faces + rng.choice([-1e-9, 1e-9], size=faces.shape)
    free = np.asarray(origin) + rng.uniform(-2, np.array(shape) + 2, size=(300, 3)) * unit
    return np.concatenate([faces, nudged, free])


def test_voxel_index_is_one_definition_for_numpy_torch_and_the_lookups():
    dense, origins, units = random_volumes()
    volumes = SceneVolumes.from_dense(dense, origins, units)
    for v in range(2):
        points = points_on_and_near_voxel_faces(origins[v], units[v], dense[v].shape, seed=v)
        ijk = voxel_index(points, np.asarray(origins[v]), units[v])
        assert ijk.dtype == np.int64
        np.testing.assert_array_equal(ijk, np.floor((points - np.asarray(origins[v])) / units[v]))
        as_torch = voxel_index(torch.as_tensor(points), torch.tensor(origins[v], dtype=torch.float64), units[v])
        np.testing.assert_array_equal(as_torch.numpy(), ijk)
        # the batch lookups use it: solid where the voxel is, outside the volume = solid
        inside = ((ijk >= 0) & (ijk < np.array(dense[v].shape))).all(-1)
        expected = np.ones(len(points), dtype=bool)
        expected[inside] = dense[v][tuple(ijk[inside].T)]
        index = torch.full((1,), v, dtype=torch.int64)
        got = volumes.solid_at(index, torch.as_tensor(points)[None])[0]
        np.testing.assert_array_equal(got.numpy(), expected)
        flat = padded_index(torch.as_tensor(ijk), volumes.shapes[v], volumes.starts[v])
        np.testing.assert_array_equal(volumes.solid[flat].numpy(), expected)


def test_the_int32_lookups_name_the_voxels_voxel_index_names():
    """clamped_voxel_index and SceneVolumes.padded_flat (canonical occupancy's and the body's many
    points) agree with voxel_index and padded_index on faces, beside them, far outside (beyond
    int32 once in voxels) and at NaN (the solid border)."""
    dense, origins, units = random_volumes()
    volumes = SceneVolumes.from_dense(dense, origins, units)
    batches = []
    for v in range(2):
        points = points_on_and_near_voxel_faces(origins[v], units[v], dense[v].shape, seed=v + 5)
        points[:4] = [[1e12, 0, 0], [-1e12, 0, 0], [0, np.nan, 0], [0, 0, np.inf]]
        batches.append(torch.as_tensor(points))
        origin, unit = torch.tensor(origins[v], dtype=torch.float64), units[v]
        want = voxel_index(batches[-1], origin, unit).clamp(-1, 11)  # 11: the longest side of either volume
        want[2, 1], want[3, 2] = -1, 11  # NaN, inf: the border (voxel_index leaves their voxel undefined)
        got = volumes_module.clamped_voxel_index(batches[-1].clone(), origin, unit, 11)
        assert got.dtype == torch.int32
        assert torch.equal(got.long(), want)
    points = torch.stack(batches).to(torch.float32)  # [2, P, 3]
    index = torch.tensor([0, 1])
    ijk = volumes.voxel_index(index, points)
    ijk[:, 2, 1], ijk[:, 3, 2] = -1, 10**6  # NaN, inf: the border
    expected = padded_index(ijk, volumes.shapes[:, None, :], volumes.starts[:, None])
    assert torch.equal(volumes.padded_flat(index, points).long(), expected)


def test_the_voxelizer_marks_the_voxel_that_voxel_index_names():
    """A vertex marks exactly the voxel :func:`voxel_index` gives for it, in the voxelizer's
    float32 by-reciprocal rounding: vertices on voxel faces land where they did in stores built
    before (division would move some of them to the neighbouring voxel)."""
    grid = VoxelGrid((0.12, -0.4, -0.04), 0.04, (30, 30, 30))
    rng = np.random.default_rng(4)
    lattice = np.asarray(grid.origin) + rng.integers(0, 30, size=(4000, 3)) * grid.unit  # on voxel faces
    vertices = np.concatenate([lattice, np.asarray(grid.origin) + rng.uniform(0, 30, (4000, 3)) * grid.unit])
    vertices = torch.as_tensor(vertices.astype(np.float32))
    origin = torch.tensor(grid.origin, dtype=torch.float32)
    vox = MotionVoxelizer(grid, np.zeros((0, 3), dtype=np.int64), fill=False)
    vox.add(vertices[None])
    ijk = voxel_index(vertices, origin, grid.unit, by_reciprocal=True).numpy()
    assert (ijk != voxel_index(vertices, origin, grid.unit).numpy()).any()  # the two roundings differ here
    inside = ((ijk >= 0) & (ijk < np.array(grid.shape))).all(-1)
    expected = np.zeros(grid.shape, dtype=bool)
    expected[tuple(ijk[inside].T)] = True
    np.testing.assert_array_equal(vox.result(), expected)
    assert vox.outside_vertices == int((~inside).sum())


def test_preparations_live_on_the_instance_and_die_with_it():
    dense, origins, units = random_volumes(1)
    volumes = SceneVolumes.from_dense(dense, origins, units)
    solid, prefix = volumes.solid, volumes.column_prefix
    assert volumes.solid is solid and volumes.column_prefix is prefix  # made once
    coarse = SceneVolumes.of(volumes, 0.1)  # factors (2, 3)
    assert SceneVolumes.of(volumes, 0.1) is coarse and SceneVolumes.of(volumes, 0.0) is volumes
    assert coarse.bits is None and coarse.units.tolist() == pytest.approx([0.1, 0.12])
    assert volumes.to("cpu") is volumes  # already there: the preparations stay
    # copies carry the stored (packed) form only, and prepare again to the same bits
    copy = pickle.loads(pickle.dumps(volumes))
    assert copy._solid is None and copy._prefix is None and not copy._coarse
    assert len(pickle.dumps(volumes)) == len(pickle.dumps(SceneVolumes.from_dense(dense, origins, units)))
    assert torch.equal(copy.solid, solid) and torch.equal(SceneVolumes.of(copy, 0.1).solid, coarse.solid)
    # nothing outside the instance holds them: dropping the batch frees them
    alive = [weakref.ref(t) for t in (solid, prefix, coarse.solid)]
    del volumes, solid, prefix, coarse
    gc.collect()
    assert all(ref() is None for ref in alive)
    with pytest.raises(TypeError, match="SceneVolumes"):
        SceneVolumes.of(dense[0])


def test_state_joints_is_the_one_decoding_of_a_state():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(3, STATE_LAYOUT.width, generator=gen, dtype=torch.float64)
    joints = state_joints(x)
    assert joints.shape == (3, 22, 3)
    assert torch.equal(joints[:, 0], x[:, STATE_LAYOUT["root_position"]])
    assert torch.equal(joints[:, 1:].flatten(1), x[:, STATE_LAYOUT["joint_positions"]])
    frame = torch.tensor([[0.0, 0.0, torch.pi / 2, 0.9]], dtype=torch.float64).expand(3, 4)  # canonical = world axes
    assert torch.equal(state_world_joints(x, frame), joints)


def test_a_rollout_prepares_its_batch_once(monkeypatch):
    """The K + 1 steps of a rollout (field, penetration loss, re-sampled canonical occupancy) share
    one unpacking of the batch's volumes and one coarsening, on CPU as on GPU."""
    counts = {"unpack": 0, "coarsen": 0}
    unpack, coarsen = SceneVolumes._unpack, volumes_module.coarsen_volumes

    def counting_unpack(self):
        counts["unpack"] += 1
        return unpack(self)

    def counting_coarsen(*args):
        counts["coarsen"] += 1
        return coarsen(*args)

    monkeypatch.setattr(SceneVolumes, "_unpack", counting_unpack)
    monkeypatch.setattr(volumes_module, "coarsen_volumes", counting_coarsen)
    config = load_config(None, ["train.occupancy_mask_prob=0.0"], preset="tiny")
    torch.manual_seed(0)
    model = Controller(config.model)
    b, steps = 6, 3
    gen = torch.Generator().manual_seed(1)
    free = np.zeros((60, 60, 60), dtype=bool)
    free[:, :, :2] = True  # a floor
    x = torch.zeros(b, steps + 1, STATE_LAYOUT.width)
    x[..., STATE_LAYOUT["root_position"]] = torch.tensor([0.0, 0.0, 0.9])
    x[..., STATE_LAYOUT["joint_positions"]] = torch.randn(b, steps + 1, 63, generator=gen) * 0.3
    batch = {
        "x": x, "h": torch.zeros(b, steps + 1, 37), "y": torch.zeros(b, steps, TARGET_LAYOUT.width),
        "frame": torch.tensor([0.0, 0.0, 0.3, 0.9]).expand(b, steps + 1, 4).clone(),
        "goal_world": torch.zeros(b, 5, 3), "goal_mask": torch.ones(b, 5, dtype=torch.bool),
        "occupancy": torch.zeros(b, steps + 1, 1954, dtype=torch.uint8),
        "volumes": SceneVolumes.from_dense([free, free], [(-1.2, -1.2, -0.08)] * 2, [0.04, 0.04]),
        "volume_index": torch.arange(b) % 2,
        "foot_rest": torch.full((b, 4), 0.05), "soft_contacts": torch.zeros(b, dtype=torch.bool),
    }
    terms = rollout_losses(model, batch, config, 1.0, torch.Generator().manual_seed(2))
    assert torch.isfinite(terms["total"]) and terms["field_speed"] > 0
    assert counts == {"unpack": 1, "coarsen": 1}


def _lattice_cells_by_points(volumes, volume_index, ixy, iz, m, cells):
    """Reference for lattice_cells: every lattice point looked up on its own (padded dense form,
    outside = solid), then each cell the OR of its (m + 1)^3 block."""
    b, n = ixy.shape[0], ixy.shape[1]
    ijk = torch.cat([ixy[:, :, :, None, :].expand(b, n, n, n, 2),
                     iz[:, None, None, :, None].expand(b, n, n, n, 1)], dim=-1)
    shapes, starts = volumes.shapes[volume_index], volumes.starts[volume_index]
    solid = volumes.solid[padded_index(ijk, shapes[:, None, None, None, :], starts[:, None, None, None])]
    out = torch.zeros((b, cells, cells, cells), dtype=torch.bool)
    for i in range(cells):
        for j in range(cells):
            block = solid[:, i * m:i * m + m + 1, j * m:j * m + m + 1]
            for k in range(cells):
                out[:, i, j, k] = block[..., k * m:k * m + m + 1].flatten(1).any(1)
    return out


@pytest.mark.parametrize("m, heights", [(2, (7, 30)), (3, (61, 62, 63, 64, 130))])
def test_lattice_cells_is_the_or_of_each_cells_lattice_points(m, heights, monkeypatch):
    """Point lookups and column words (63 bits a word: columns of 1, 2 and 3 words) both give what looking up every lattice point gives, for indices inside, across and outside the
    volumes, and heights that skip a voxel (float rounding does that)."""
    rng = np.random.default_rng(m)
    dense = [rng.random((9, 11, h)) < 0.004 for h in heights]
    volumes = SceneVolumes.from_dense(dense, np.zeros((len(dense), 3)), np.full(len(dense), 0.04))
    cells, b = 4, 12
    n = cells * m + 1
    volume_index = torch.as_tensor(rng.integers(0, len(dense), b))
    ixy = torch.as_tensor(rng.integers(-1, 11, (b, n, n, 2)))
    tall = np.asarray(heights)[volume_index.numpy()]
    start = torch.as_tensor(rng.integers(-3, tall - n // 2))[:, None]  # some bands cross the bottom or top
    iz = start + torch.cumsum(torch.as_tensor(rng.integers(0, 3, (b, n))), dim=1)  # steps of 0, 1 or 2 voxels
    want = _lattice_cells_by_points(volumes, volume_index, ixy, iz, m, cells)
    monkeypatch.setattr(volumes_module, "BUILD_AFTER", 10**9)  # too few lookups: every point looked up
    monkeypatch.setattr(volumes_module, "POINT_CHUNK", 5)  # ... 5 agents at a time: 12 = 5 + 5 + 2
    got = volumes.lattice_cells(volume_index, ixy, iz, m, cells)
    assert volumes._words is None
    assert got.shape == (b, cells, cells, cells)
    assert torch.equal(got, want)
    monkeypatch.setattr(volumes_module, "BUILD_AFTER", 0)  # enough: column words built, kept and read
    assert torch.equal(volumes.lattice_cells(volume_index, ixy, iz, m, cells), want)
    assert volumes._words is not None
    assert torch.equal(volumes.lattice_cells(volume_index, ixy.int(), iz, m, cells), want)  # int32 indices
    assert 0 < int(want.sum()) < want.numel()  # both solid and free cells were tested
