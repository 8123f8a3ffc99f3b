"""Field regulation (hoi_controller.field) and the training objective (hoi_controller.losses).

Both read the scene volumes (True = solid, outside = solid): the penetration loss the fine
ones, the field the same coarsened to ``field_unit`` (8 cm by default, a coarse voxel free if
any of its voxels is). Hand cases use small hand-made :class:`SceneVolumes` and the frame
``(0, 0, pi/2, root z)`` whose canonical axes are the world axes (x right, y forward, z up,
metres); displacements are metres per 0.1 s step. Hand cases of the field's geometry are built
on the 4 cm voxels and run with ``field_unit=0`` (the scene as it is). The last tests run on
real windows built from a small store (ground-truth motion).
"""

from __future__ import annotations

import math
import pickle
import time

import numpy as np
import pytest
import torch

from hoi_controller.config import LossConfig
from hoi_controller.field import (
    FIELD,
    FieldOutput,
    band_columns,
    column_weights,
    column_window,
    field_anchor,
    field_correction,
    regulate,
    shift_basis,
    voxel_weight,
)
from hoi_controller.losses import (
    controller_loss,
    field_loss_terms,
    nearest_free_voxels,
    penetration_per_sample,
    predicted_joints,
    reconstruction_terms,
    rotation_mask,
)
from hoi_controller.model import Normalizer
from mob_builder.canonical.features import (
    STATE_LAYOUT,
    TARGET_LAYOUT,
    frame_to_world,
    to_canonical,
)
from mob_builder.canonical.volumes import SceneVolumes, coarsen_volumes, coarsening_factors

ROOT_HEIGHT = 0.9
UNIT = 0.04
ORIGIN = (-1.5, -1.5, -0.04)  # voxel centres at -1.48 + 0.04 i (x, y) and -0.02 + 0.04 k (z)
SHAPE = (75, 75, 55)  # 3 x 3 x 2.2 m


def scene(fill=None, unit=UNIT, origin=ORIGIN, shape=SHAPE) -> SceneVolumes:
    """One scene volume, solid where ``fill(x, y, z)`` holds on the voxel centres (world m)."""
    if fill is None:
        return SceneVolumes.from_dense([np.zeros(shape, dtype=bool)], [origin], [unit])
    axes = [origin[a] + (np.arange(shape[a]) + 0.5) * unit for a in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    return SceneVolumes.from_dense([np.asarray(fill(x, y, z), dtype=bool)], [origin], [unit])


def frame(b: int = 1, heading: float = math.pi / 2, origin=(0.0, 0.0)) -> torch.Tensor:
    """``[b, 4]`` frames; the default has canonical axes = world axes."""
    return torch.tensor([[origin[0], origin[1], heading, ROOT_HEIGHT]]).expand(b, -1)


def state(feet_height: float = 0.05, b: int = 1) -> torch.Tensor:
    """Physical state ``[b, 269]``: root at height 0.9, feet at (+-0.1, 0, feet_height)."""
    x = torch.zeros(1, STATE_LAYOUT.width)
    x[0, STATE_LAYOUT["root_position"]] = torch.tensor([0.0, 0.0, ROOT_HEIGHT])
    joints = torch.zeros(21, 3)
    joints[9] = torch.tensor([-0.1, 0.0, feet_height])  # left_foot (joint 10)
    joints[10] = torch.tensor([0.1, 0.0, feet_height])  # right_foot (joint 11)
    x[0, STATE_LAYOUT["joint_positions"]] = joints.flatten()
    return x.expand(b, -1).clone()


def moving(dp, b: int = 1) -> torch.Tensor:
    """A prediction ``[b, 284]`` whose next root moves by ``dp`` (x, y) from the root."""
    y = torch.zeros(b, TARGET_LAYOUT.width)
    s = TARGET_LAYOUT["next_state"].start
    y[:, s:s + 3] = torch.tensor([dp[0], dp[1], ROOT_HEIGHT])
    return y


def correct(dp, volumes, direction="projection", feet_height=0.05, field_unit=0.0) -> torch.Tensor:
    """The field's correction ``[3]`` of a root displacement ``dp`` (x, y) in ``volumes`` (by default as they are)."""
    _, out = regulate(moving(dp), state(feet_height), frame(), volumes, torch.zeros(1, dtype=torch.int64),
                      direction=direction, field_unit=field_unit)
    return out.correction[0]


def coarsened(volume: np.ndarray, f: int) -> np.ndarray:
    """``volume`` coarsened by ``f`` (numpy): a block is solid only if all its voxels are; the tail padded solid."""
    padded = np.pad(volume, [(0, -n % f) for n in volume.shape], constant_values=True)
    x, y, z = padded.shape
    return padded.reshape(x // f, f, y // f, f, z // f, f).all(axis=(1, 3, 5))


def brute_force_field(volumes: SceneVolumes, x, fr, dp, direction="projection") -> torch.Tensor:
    """The field at one step summed over every solid voxel of the volume (no columns), float64."""
    shape = [int(s) for s in volumes.shapes[0]]
    padded = [s + 2 for s in shape]
    solid = volumes.solid[: padded[0] * padded[1] * padded[2]].view(*padded)[1:-1, 1:-1, 1:-1]
    centres = volumes.origins[0] + (solid.nonzero().double() + 0.5) * volumes.units[0]  # [N, 3] world
    origin = torch.tensor([float(fr[0]), float(fr[1]), 0.0], dtype=torch.float64)
    canonical = to_canonical(centres[None], origin[None], fr[2:3].double())[0]
    anchor, lower, upper = field_anchor(x[None].double())
    band = (canonical[:, 2] >= lower - 1e-6) & (canonical[:, 2] <= upper + 1e-6)
    rel = canonical[band, :2] - anchor
    distance = torch.linalg.vector_norm(rel, dim=-1)
    weight = column_weights(distance) * voxel_weight(float(volumes.units[0]))
    u = rel / distance[:, None]
    dp = torch.as_tensor(dp, dtype=torch.float64)
    toward = torch.clamp(u @ dp, min=0)
    if direction == "projection":
        raw = -FIELD.scale * ((weight * toward)[:, None] * u).sum(0)
    else:
        raw = -FIELD.scale * (weight * toward).sum() / dp.norm() * dp
    along, size2 = float(dp @ -raw), float(raw @ raw)
    factor = min(FIELD.cap * along / max(size2, 1e-20), float(dp @ dp) / max(along, 1e-20), 1.0)
    return raw * max(factor, 0.0)


# --- scene lookups ----------------------------------------------------------------------------


def test_scene_lookups_points_columns_and_outside():
    gen = np.random.default_rng(0)
    shape = (9, 7, 11)
    volume = gen.random(shape) < 0.4
    origin, unit = np.array([0.3, -0.2, -0.1]), 0.05
    packed = SceneVolumes.from_dense([np.zeros((2, 3, 4), bool), volume], [origin - 1, origin], [0.04, unit])
    for source in (packed, pickle.loads(pickle.dumps(packed))):
        s = SceneVolumes.of(source)
        assert SceneVolumes.of(source) is s and SceneVolumes.of(s) is s  # prepared once per object
        ijk = torch.as_tensor(np.stack(np.meshgrid(*[np.arange(-2, n + 2) for n in shape], indexing="ij"), -1)
                              .reshape(-1, 3))
        inside = ((ijk >= 0) & (ijk < torch.tensor(shape))).all(-1)
        expected = torch.ones(len(ijk), dtype=torch.bool)  # outside = solid
        i = ijk[inside]
        expected[inside] = torch.as_tensor(volume)[i[:, 0], i[:, 1], i[:, 2]]
        vol = torch.ones(1, dtype=torch.int64)
        assert torch.equal(s.solid_voxels(vol, ijk[None])[0], expected)
        centres = s.voxel_centres(vol, ijk[None])
        assert torch.equal(s.solid_at(vol, centres)[0], expected)
        # columns: any band, partly or wholly outside the volume
        ixy = ijk[ijk[:, 2] == 0][:, :2]  # every column, plus a ring outside
        for low, high in [(0, 10), (3, 5), (-4, 2), (8, 14), (-3, 13), (12, 15), (-5, -2), (6, 5)]:
            got = s.column_counts(vol, ixy[None], torch.tensor([low]), torch.tensor([high]))[0]
            ks = torch.arange(low, high + 1)
            cells = torch.cat([ixy[:, None, :].expand(-1, len(ks), -1), ks[None, :, None].expand(len(ixy), -1, 1)], -1)
            want = s.solid_voxels(vol, cells[None])[0].sum(-1) if len(ks) else torch.zeros(len(ixy), dtype=torch.int64)
            assert torch.equal(got, want), (low, high)


def test_frame_to_world_inverts_to_canonical():
    gen = torch.Generator().manual_seed(0)
    fr = torch.tensor([[0.7, -1.2, 0.4, 0.9], [2.0, 3.0, -2.5, 1.0]])
    points = torch.randn(2, 5, 3, generator=gen)
    world = frame_to_world(points, fr)
    origin = torch.stack([fr[:, 0], fr[:, 1], torch.zeros(2)], -1)
    torch.testing.assert_close(to_canonical(world, origin, fr[:, 2]), points)
    assert torch.equal(frame_to_world(points, frame(2)), points)  # heading pi/2: canonical axes = world axes


# --- field regulation -------------------------------------------------------------------------


def test_column_window_covers_the_annulus():
    window = column_window(UNIT)
    assert window.shape == (1080, 2) and column_window(0.08).shape == (288, 2)
    reach = torch.linalg.vector_norm(window.double(), dim=-1) * UNIT
    assert reach.max() <= FIELD.radius + UNIT and reach.min() >= FIELD.offset - UNIT
    assert voxel_weight(0.04) == pytest.approx(1 / 8) and voxel_weight(0.08) == pytest.approx(1.0)


@pytest.mark.parametrize("direction,field_unit", [("projection", 0.0), ("velocity", 0.0), ("projection", 0.08)])
def test_columns_sum_exactly_the_scene_voxels(direction, field_unit):
    """At any heading the column sum equals the paper's sum over every solid voxel centre.

    At ``field_unit = 0.08`` the voxels are those of the 4 cm scene coarsened (numpy, 2^3 blocks).
    """
    gen = np.random.default_rng(1)
    blobs = gen.uniform(-0.9, 0.9, size=(12, 2))
    volumes = scene(lambda x, y, z: (np.min((x[..., None] - blobs[:, 0]) ** 2 + (y[..., None] - blobs[:, 1]) ** 2,
                                             axis=-1) < 0.15 ** 2) | (z < 0.0))
    seen = volumes  # what the field sees
    if field_unit:
        fine = volumes.solid.view(*(n + 2 for n in SHAPE))[1:-1, 1:-1, 1:-1].numpy()
        seen = SceneVolumes.from_dense([coarsened(fine, 2)], [ORIGIN], [2 * UNIT])
    x = state(0.12)
    for heading, origin, dp in [(0.3, (0.05, -0.02), (0.05, 0.1)), (2.2, (-0.1, 0.1), (-0.08, 0.02)),
                                (-1.0, (0.13, 0.07), (0.0, -0.12)), (math.pi / 2, (0.0, 0.0), (0.1, 0.1))]:
        fr = frame(heading=heading, origin=origin)
        _, out = regulate(moving(dp).double(), x.double(), fr.double(), volumes, torch.zeros(1, dtype=torch.int64),
                          direction=direction, field_unit=field_unit)
        expected = brute_force_field(seen, x[0], fr[0], dp, direction)
        torch.testing.assert_close(out.correction[0, :2], expected, rtol=1e-6, atol=1e-12)  # dp went via float32
        assert out.correction[0].abs().sum() > 0


def test_free_space_leaves_velocity_unchanged():
    assert torch.equal(correct([0.0, 0.12], scene()), torch.zeros(3))
    y = torch.randn(1, TARGET_LAYOUT.width)
    regulated, out = regulate(y, state(), frame(), scene(), torch.zeros(1, dtype=torch.int64))
    assert torch.equal(regulated, y) and torch.equal(out.correction, torch.zeros(1, 3)) and out.cells.item() == 0


def test_floor_and_overhead_outside_the_band_are_ignored():
    # floor (z < 0.1 m) and a ceiling above the band (z > 1.0 m for feet at 0.05) everywhere
    slabs = scene(lambda x, y, z: (z < 0.09) | (z > 1.01))
    assert torch.equal(correct([0.0, 0.12], slabs), torch.zeros(3))
    # a raised foot lifts the band: the same ceiling now brakes (evenly all around: straight back)
    dv = correct([0.0, 0.12], slabs, feet_height=0.3)
    assert dv[1] < 0 and abs(dv[0]) < 1e-6


def test_wall_ahead_brakes_only_motion_toward_it():
    wall = scene(lambda x, y, z: (y > 0.5) & (y < 0.6))  # 0.5 m ahead, 3 m wide, floor to ceiling
    forward = torch.tensor([0.0, 0.12, 0.0])
    dv = correct(forward, wall)
    assert dv[1] < 0 and abs(dv[0]) < 1e-6 and dv[2] == 0  # symmetric wall: straight back
    assert 0 < forward[1] + dv[1] < forward[1]  # slower, same direction
    assert torch.equal(correct([0.0, -0.12], wall), torch.zeros(3))  # moving away
    sideways = torch.tensor([0.12, 0.0, 0.0])
    dv = correct(sideways, wall)
    assert dv[0] <= 0 and dv[1] <= 0 and sideways[0] + dv[0] > 0  # braked, pushed off the wall, not reversed


def test_single_column_matches_the_formula():
    """One solid voxel column: the correction is the paper's term with the authors' constants."""
    column = scene(lambda x, y, z: (np.abs(x - 0.16) < 0.01) & (np.abs(y - 0.36) < 0.01))
    # voxel centres in the band [0.1, 1.0] m: z = 0.10, 0.14, ..., 0.98 (23 voxels of 1/8 cell each)
    x, fr, index = state(), frame(), torch.zeros(1, dtype=torch.int64)
    anchor, lower, upper = field_anchor(x)
    _, counts = band_columns(SceneVolumes.of(column), index, fr, anchor, lower, upper, column_window(UNIT))
    assert counts.sum().item() == pytest.approx(23 / 8)
    v = torch.tensor([0.16, 0.36])
    d = float(torch.linalg.vector_norm(v))
    u = v / d
    weight = 2.0 * max(0.0, 1.0 / (d - 0.15 + 1e-4) ** 0.85 - 1.6)
    dp = torch.tensor([0.03, 0.05])
    toward = float(dp @ u)
    expected = -(6.0 / 15625) * (23 / 8) * weight * toward * u  # projection (authors' code)
    got = correct([0.03, 0.05], column)
    torch.testing.assert_close(got[:2], expected, rtol=1e-5, atol=1e-9)
    # the component across v is untouched: only motion toward the voxels is removed
    assert abs(float(got[:2] @ torch.tensor([-u[1], u[0]]))) < 1e-9
    expected = -(6.0 / 15625) * (23 / 8) * weight * toward / float(torch.linalg.vector_norm(dp)) * dp  # paper
    torch.testing.assert_close(correct([0.03, 0.05], column, "velocity")[:2], expected, rtol=1e-5, atol=1e-9)


def test_strength_is_physical_whatever_the_voxel_unit():
    """The same wall at 4 cm and at 8 cm voxels brakes about equally ((unit / 8 cm)^3 per voxel)."""
    fine = scene(lambda x, y, z: (y > 0.32) & (y < 0.96) & (z > 0.12) & (z < 0.92))
    coarse = scene(lambda x, y, z: (y > 0.32) & (y < 0.96) & (z > 0.12) & (z < 0.92), unit=0.08,
                   origin=(-1.52, -1.52, -0.08), shape=(38, 38, 28))
    dv_fine, dv_coarse = correct([0.0, 0.12], fine), correct([0.0, 0.12], coarse)
    assert dv_fine[1] < 0 and dv_coarse[1] < 0
    assert dv_coarse[1] / dv_fine[1] == pytest.approx(1.0, abs=0.15)


def test_weights_vanish_inside_the_offset_and_beyond_the_radius():
    d = torch.tensor([0.10, 0.15, 0.3, FIELD.radius - 1e-3, FIELD.radius + 1e-3, 1.5])
    w = column_weights(d)
    assert w[0] == 0 and w[1] == 0 and w[2] > 0 and w[3] > 0 and w[4] == 0 and w[5] == 0
    assert FIELD.radius == pytest.approx(0.15 + 1.6 ** (-1 / 0.85))


@pytest.mark.parametrize("direction", ["projection", "velocity"])
def test_never_flips_never_accelerates_and_is_capped(direction):
    gen = torch.Generator().manual_seed(0)
    b, j = 64, 3
    lattice = column_window(UNIT).float() * UNIT  # [C, 2]
    counts = (torch.rand(b, len(lattice), generator=gen) < 0.5) * torch.randint(0, 25, (b, len(lattice)), generator=gen)
    dp = torch.randn(b, j, 3, generator=gen) * 0.1
    anchor = torch.rand(b, j, 2, generator=gen) * 0.6 - 0.3
    dv = field_correction(dp, lattice - anchor[..., None, :], counts.float() / 8, direction)
    after = dp[..., :2] + dv[..., :2]
    assert (dv[..., 2] == 0).all()
    assert ((after * dp[..., :2]).sum(-1) >= -1e-7).all(), "velocity reversed"
    assert (torch.linalg.vector_norm(after, dim=-1) <= torch.linalg.vector_norm(dp[..., :2], dim=-1) + 1e-6).all()
    assert ((dv[..., :2] * dp[..., :2]).sum(-1) <= 1e-7).all(), "the field may only brake"
    size = torch.linalg.vector_norm(dv[..., :2], dim=-1)
    along = (dp[..., :2] * -dv[..., :2]).sum(-1) / size.clamp_min(1e-12)
    assert (size <= FIELD.cap * along + 1e-6).all()
    assert (size > 0).float().mean() > 0.3  # the cases exercise the field


def test_head_on_into_a_dense_obstacle_stops_without_reversing():
    """Where the field outgrows the velocity (cap 1.05x) the joint halts instead of bouncing back."""
    block = scene(lambda x, y, z: y > 0.14)  # floor to ceiling, everything from 0.16 m ahead
    forward = torch.tensor([0.0, 0.15])
    x, fr, index = state(), frame(), torch.zeros(1, dtype=torch.int64)
    anchor, lower, upper = field_anchor(x)
    offsets, counts = band_columns(SceneVolumes.of(block), index, fr, anchor, lower, upper, column_window(UNIT))
    distance = torch.linalg.vector_norm(offsets[0], dim=-1)
    toward = torch.clamp(offsets[0] @ forward / distance, min=0)
    raw = FIELD.scale * (counts[0] * column_weights(distance) * toward * offsets[0, :, 1] / distance).sum()
    assert 0.15 < raw < 1.05 * 0.15  # within the 1.05x cap, yet it would reverse the step
    dense = 3 * counts  # three times denser than solid: the 1.05x cap binds
    after = forward + field_correction(torch.tensor([[[0.0, 0.15, 0.0]]]), offsets[:, None], dense)[0, 0, :2]
    assert 0 <= after[1] < 1e-6 and abs(after[0]) < 1e-6  # halted, not pushed back
    after = forward + correct(forward, block)[:2]
    assert 0 <= after[1] < 1e-6 and abs(after[0]) < 1e-6  # never reversed: halted


def box_room(half: float = 0.3) -> SceneVolumes:
    """Solid everywhere but ``|x|, |y| < half`` (and a floor)."""
    return scene(lambda x, y, z: (np.abs(x) > half) | (np.abs(y) > half) | (z < 0))


def test_regulate_moves_the_next_pose_rigidly_and_respects_the_mask():
    gen = torch.Generator().manual_seed(1)
    y = torch.randn(2, TARGET_LAYOUT.width, generator=gen) * 0.1
    y[:, TARGET_LAYOUT["next_state"].start:TARGET_LAYOUT["next_state"].start + 3] = torch.tensor([0.0, 0.12, 0.9])
    regulated, out = regulate(y, state(b=2), frame(2), box_room(), torch.zeros(2, dtype=torch.int64),
                              occupancy_mask=torch.tensor([True, False]))  # row 1 masked
    dv = out.correction
    assert dv[0, 1] < 0 and torch.equal(dv[1], torch.zeros(3))  # masked occupancy: no field
    assert torch.equal(regulated[1], y[1]) and out.cells[0] > 0 and out.cells[1] == 0
    torch.testing.assert_close(out.displacement[0], torch.tensor([0.0, 0.12, 0.0]))
    change = regulated[0] - y[0]
    torch.testing.assert_close(change, shift_basis() @ dv[0, :2], atol=1e-6, rtol=0)
    s = TARGET_LAYOUT["next_state"].start
    pos = change[s + STATE_LAYOUT["joint_positions"].start: s + STATE_LAYOUT["joint_positions"].stop].reshape(21, 3)
    vel = change[s + STATE_LAYOUT["joint_velocities"].start: s + STATE_LAYOUT["joint_velocities"].stop].reshape(22, 3)
    torch.testing.assert_close(pos[:, 1], dv[0, 1].expand(21), atol=1e-6, rtol=0)
    torch.testing.assert_close(vel[:, 1], (dv[0, 1] / 0.1).expand(22), atol=1e-5, rtol=0)
    assert int((change != 0).sum()) <= 2 * (1 + 21 + 22)  # nothing but horizontal positions/velocities


def test_field_is_differentiable_and_finite_at_rest():
    y = torch.cat([moving([0.0, 0.1]), moving([0.0, 0.0])]).requires_grad_(True)
    _, out = regulate(y, state(b=2), frame(2), box_room(), torch.zeros(2, dtype=torch.int64))
    (out.displacement + out.correction).pow(2).sum().backward()
    s = TARGET_LAYOUT["next_state"].start
    assert torch.isfinite(y.grad).all() and y.grad[0, s + 1] != 0


def test_regulate_batch_of_256_mixed_volumes_and_units():
    """Rows in different volumes (and units) give what each gives alone; B = 256 is fast."""
    gen = torch.Generator().manual_seed(2)
    rng = np.random.default_rng(2)
    fine = [rng.random((60, 60, 40)) < 0.3, rng.random((50, 70, 40)) < 0.1]
    coarse = rng.random((30, 30, 20)) < 0.2
    volumes = SceneVolumes.from_dense(fine + [coarse], [(-1.2, -1.2, -0.04), (-1.0, -1.4, -0.04),
                                                         (-1.2, -1.2, -0.08)], [0.04, 0.04, 0.08])
    b = 256
    index = torch.randint(0, 3, (b,), generator=gen)
    fr = torch.cat([torch.rand(b, 2, generator=gen) * 0.4 - 0.2, torch.rand(b, 1, generator=gen) * 6 - 3,
                    torch.full((b, 1), ROOT_HEIGHT)], -1)
    y = torch.randn(b, TARGET_LAYOUT.width, generator=gen) * 0.1
    x = state(b=b)
    for field_unit in (0.0, 0.08):
        regulated, out = regulate(y, x, fr, volumes, index, field_unit=field_unit)
        assert regulated.shape == (b, 284) and torch.isfinite(regulated).all()
        assert (out.correction.abs().sum(-1) > 0).float().mean() > (0.5 if field_unit == 0 else 0.1)
        for row in (0, 1, 2, 100):
            _, alone = regulate(y[row:row + 1], x[row:row + 1], fr[row:row + 1], volumes, index[row:row + 1],
                                field_unit=field_unit)
            torch.testing.assert_close(alone.correction[0], out.correction[row], rtol=1e-5, atol=1e-8)
        scene_volumes = SceneVolumes.of(volumes, field_unit)
        runs = []
        for _ in range(5):
            start = time.perf_counter()
            regulate(y, x, fr, scene_volumes, index, field_unit=field_unit)
            runs.append(time.perf_counter() - start)
        print(f"\nregulate B=256 at field_unit {field_unit}: {1000 * min(runs):.1f} ms")


def test_coarsening_frees_a_block_with_any_free_voxel():
    """8 cm voxels of a 4 cm scene: solid only where all 2^3 voxels are; origin kept, tail blocks partial."""
    volume = np.ones((5, 4, 3), dtype=bool)  # coarse shape (3, 2, 2): x and z end in partial blocks
    volume[1, 0, 1] = False  # one free voxel of block (0, 0, 0)
    volume[4, 2, 0] = False  # the tail block (2, 1, 0) along x (voxels 4 x 2..3 x 0..1) has one free voxel
    volume[3, 3, 2] = False  # the tail block (1, 1, 1) along z (voxels 2..3 x 2..3 x 2) has one free voxel
    origin = (0.3, -0.2, -0.04)
    packed = SceneVolumes.from_dense([volume, np.zeros((2, 2, 2), dtype=bool)], [origin, (0.0, 0.0, 0.0)],
                                      [0.04, 0.08])
    coarse = SceneVolumes.of(packed, 0.08)
    assert coarse.shapes.tolist() == [[3, 2, 2], [2, 2, 2]]  # the 8 cm volume is left as it is
    assert coarse.units.tolist() == pytest.approx([0.08, 0.08]) and torch.equal(coarse.origins, packed.origins)
    expected = np.ones((3, 2, 2), dtype=bool)
    expected[0, 0, 0] = expected[2, 1, 0] = expected[1, 1, 1] = False
    ijk = torch.as_tensor(np.argwhere(np.ones((5, 4, 4), dtype=bool)) - 1)  # with a ring outside: solid
    inside = ((ijk >= 0) & (ijk < torch.tensor([3, 2, 2]))).all(-1)
    want = torch.ones(len(ijk), dtype=torch.bool)
    want[inside] = torch.as_tensor(expected)[tuple(ijk[inside].T)]
    assert torch.equal(coarse.solid_voxels(torch.zeros(1, dtype=torch.int64), ijk[None])[0], want)
    assert not coarse.solid_voxels(torch.ones(1, dtype=torch.int64), torch.tensor([[[1, 1, 1]]])).any()
    # a point in the free 4 cm voxel (1, 0, 1) is free at 8 cm, and so is the rest of its block
    point = torch.tensor(origin) + torch.tensor([[[0.02, 0.02, 0.02], [0.06, 0.02, 0.06], [0.02, 0.06, 0.02]]]).double()
    assert not coarse.solid_at(torch.zeros(1, dtype=torch.int64), point).any()
    assert SceneVolumes.of(packed).solid_at(torch.zeros(1, dtype=torch.int64), point).tolist() == [[True, False, True]]
    # prepared once per (volumes, factors); from prepared fine volumes alike; other factors round
    assert SceneVolumes.of(packed, 0.08) is coarse and SceneVolumes.of(packed, 0.0) is SceneVolumes.of(packed)
    assert torch.equal(SceneVolumes.of(SceneVolumes.of(packed), 0.08).solid, coarse.solid)
    assert coarsening_factors(packed.units, 0.0) == (1, 1) and coarsening_factors(packed.units, 0.05) == (1, 1)
    assert coarsening_factors(packed.units, 0.12) == (3, 2) and coarsening_factors(packed.units, 0.2) == (5, 3)
    rng = np.random.default_rng(5)
    shapes = [(7, 8, 9), (10, 10, 10), (5, 3, 1), (1, 1, 1), (13, 11, 6)]
    volumes = [rng.random(s) < 0.8 for s in shapes]
    dense = SceneVolumes.from_dense(volumes, [(0.1 * i, 0, 0) for i in range(5)], [0.04] * 5)
    for f in (2, 3, 4):
        got = coarsen_volumes(dense, [f, f, f, 1, f])
        for v, volume in enumerate(volumes):
            want = coarsened(volume, f if v != 3 else 1)
            padded = got.solid[int(got.starts[v]):].narrow(0, 0, int(np.prod(np.array(want.shape) + 2)))
            assert torch.equal(padded.view(*(n + 2 for n in want.shape)),
                               torch.as_tensor(np.pad(want, 1, constant_values=True))), (f, v)


def test_field_unit_zero_is_the_fine_scene():
    """field_unit 0 (or a factor that rounds to 1) reads the volumes as they are, as before coarsening."""
    rng = np.random.default_rng(6)
    volumes = SceneVolumes.from_dense([rng.random((60, 60, 40)) < 0.3, rng.random((30, 30, 20)) < 0.2],
                                       [(-1.2, -1.2, -0.04), (-1.2, -1.2, -0.08)], [0.04, 0.08])
    gen = torch.Generator().manual_seed(6)
    b = 64
    index = torch.arange(b) % 2
    fr = torch.cat([torch.rand(b, 2, generator=gen) * 0.4 - 0.2, torch.rand(b, 1, generator=gen) * 6 - 3,
                    torch.full((b, 1), ROOT_HEIGHT)], -1)
    y, x = torch.randn(b, TARGET_LAYOUT.width, generator=gen) * 0.1, state(b=b)
    fine = SceneVolumes.of(volumes)
    reference = regulate(y, x, fr, fine, index, field_unit=0.0)  # prepared fine volumes, as they are
    for field_unit in (0.0, 0.05):
        regulated, out = regulate(y, x, fr, volumes, index, field_unit=field_unit)
        assert torch.equal(regulated, reference[0]) and torch.equal(out.correction, reference[1].correction)
    assert SceneVolumes.of(fine, 0.05) is fine and SceneVolumes.of(volumes, 0.05) is fine
    # at 8 cm the 8 cm volume is unchanged, the 4 cm one is not
    _, coarse = regulate(y, x, fr, volumes, index, field_unit=0.08)
    odd = index == 1
    assert torch.equal(coarse.correction[odd], reference[1].correction[odd])
    assert not torch.equal(coarse.correction[~odd], reference[1].correction[~odd])


# --- losses -----------------------------------------------------------------------------------


def test_reconstruction_uses_l1_on_rotations_and_l2_elsewhere():
    rot = rotation_mask()
    assert int(rot.sum()) == 6 + 126
    s = TARGET_LAYOUT["next_state"].start
    assert rot[s + STATE_LAYOUT["root_rotation"].start] and not rot[s + STATE_LAYOUT["root_position"].start]
    y_true = torch.zeros(2, TARGET_LAYOUT.width)
    y_pred = torch.where(rot, torch.tensor(-0.5), torch.tensor(2.0)).expand(2, -1)
    terms = reconstruction_terms(y_pred, y_true)
    assert terms["rotation"].item() == pytest.approx(0.5)  # |-0.5| (L2 would give 0.25)
    assert terms["other"].item() == pytest.approx(4.0)  # 2^2 (L1 would give 2)


def test_nearest_free_voxels_match_brute_force():
    rng = np.random.default_rng(3)
    shape = (24, 22, 20)
    solid = rng.random(shape) < 0.9
    solid[5:19, 5:17, 4:16] |= rng.random((14, 12, 12)) < 0.97  # a nearly solid core: deep points
    origin, unit = np.array([0.2, -0.4, 0.0]), 0.04
    volumes = SceneVolumes.of(SceneVolumes.from_dense([solid], [origin], [unit]))
    points = torch.as_tensor(origin + rng.uniform(-0.1, np.array(shape) * unit + 0.1, size=(400, 3)))
    ref, found = nearest_free_voxels(volumes, torch.zeros(400, dtype=torch.int64), points)
    free = torch.as_tensor(origin + (np.argwhere(~solid) + 0.5) * unit)  # [F, 3]
    distance = torch.cdist(points, free).min(dim=1).values  # the true nearest free centre
    own = torch.linalg.vector_norm(ref - points, dim=-1)
    near = distance <= 5.5 * unit
    assert near.sum() > 300 and (~near).sum() >= 0
    assert found[near].all()
    torch.testing.assert_close(own[near], distance[near], rtol=0, atol=1e-9)  # exact within the window
    assert not volumes.solid_at(torch.zeros(int(found.sum()), dtype=torch.int64), ref[found]).any()  # free voxels
    assert (own[found] >= distance[found] - 1e-9).all()


def test_penetration_zero_in_free_space_positive_inside_and_pulls_out():
    slab = scene(lambda x, y, z: x > 0.02)  # voxel centres are multiples of 4 cm: free up to x = 0.0
    index, fr = torch.zeros(1, dtype=torch.int64), frame()
    free_joint = torch.tensor([[[-0.3, 0.5, 0.9]]])
    assert penetration_per_sample(free_joint, fr, slab, index).item() == 0
    assert penetration_per_sample(free_joint, fr, scene(), index).item() == 0
    joint = torch.tensor([[[0.11, 0.51, 0.9]]], requires_grad=True)  # 9 cm into the solid
    loss = penetration_per_sample(joint, fr, slab, index)
    assert loss.item() == pytest.approx(math.hypot(0.11, 0.01), abs=1e-6)  # nearest free centre (0, 0.52, 0.9)
    loss.sum().backward()
    torch.testing.assert_close(-joint.grad[0, 0], torch.tensor([-0.11, 0.01, 0.0]) / math.hypot(0.11, 0.01))
    assert penetration_per_sample(joint.detach(), fr, slab, index, active=torch.tensor([False])).item() == 0
    # a rotated frame: canonical points are taken to the world before the lookup
    turned = torch.tensor([[0.0, 0.0, 0.0, ROOT_HEIGHT]])  # heading 0: canonical +y = world +x
    assert penetration_per_sample(torch.tensor([[[0.0, 0.10, 0.9]]]), turned, slab, index).item() > 0.09
    assert penetration_per_sample(torch.tensor([[[0.0, -0.10, 0.9]]]), turned, slab, index).item() == 0


def test_penetration_deeper_than_the_window_pulls_toward_the_root():
    slab = scene(lambda x, y, z: x > 0.02)
    index, fr = torch.zeros(1, dtype=torch.int64), frame()  # root at (0, 0, 0.9), in the slab's face
    deep = torch.tensor([[[0.6, 0.0, 0.9]]], requires_grad=True)  # 0.6 m in: no free voxel within 0.2 m
    loss = penetration_per_sample(deep, fr, slab, index)
    assert loss.item() == pytest.approx(5.5 * UNIT, abs=1e-6)  # the window's lower bound
    loss.sum().backward()
    torch.testing.assert_close(-deep.grad[0, 0], torch.tensor([-1.0, 0.0, 0.0]))  # toward the root
    outside = torch.tensor([[[5.0, 0.0, 0.9]]])  # far outside the volume: solid, still bounded
    assert penetration_per_sample(outside, fr, slab, index).item() == pytest.approx(5.5 * UNIT, abs=1e-6)


def test_field_loss_matches_its_formula():
    out = FieldOutput(displacement=torch.tensor([[0.3, 0.4, 0.0], [0.0005, 0.0, 0.0]]),
                      correction=torch.tensor([[0.0, -0.1, 0.0], [-0.0001, 0.0, 0.0]]))
    terms = field_loss_terms(out)
    assert terms["field_ratio"].item() == pytest.approx(((0.1 / 0.5) ** 2 + 0.0) / 2)  # ratio 0 below 1 mm
    assert terms["field_speed"].item() == pytest.approx((0.5**2 + 0.0005**2) / 2)


def _loss_inputs(requires_grad=True):
    gen = torch.Generator().manual_seed(4)
    b = 4
    y_true = torch.randn(b, TARGET_LAYOUT.width, generator=gen) * 0.1
    y_pred = (y_true + 0.05 * torch.randn(b, TARGET_LAYOUT.width, generator=gen)).requires_grad_(requires_grad)
    # solid from x = 0.5 m (free centres up to x = 0.48); room below the floor for the random joints
    slab = scene(lambda x, y, z: x > 0.5, origin=(-1.5, -1.5, -1.0), shape=(75, 75, 80))
    with torch.no_grad():  # put the first sample's right wrist inside the slab
        s = TARGET_LAYOUT["next_state"].start + STATE_LAYOUT["joint_positions"].start + 20 * 3
        y_pred[0, s:s + 3] = torch.tensor([0.7, 0.5, 0.9])  # voxel centre (0.72, 0.52, 0.9): ref (0.48, 0.52, 0.9)
    field = FieldOutput(torch.tensor([[0.0, 0.1, 0.0]] * b), torch.tensor([[0.0, -0.02, 0.0]] * b))
    return y_pred, y_true, frame(b), slab, torch.zeros(b, dtype=torch.int64), field


def test_controller_loss_terms_weights_and_gradients():
    y_pred, y_true, fr, slab, index, field = _loss_inputs()
    norm = Normalizer()
    terms = controller_loss(y_pred, y_true, fr, slab, index, None, norm, LossConfig(), field)
    assert set(terms) == {"rotation", "other", "penetration", "field", "field_ratio", "field_speed", "total"}
    assert terms["penetration"].item() == pytest.approx(math.hypot(0.22, 0.02) / 4, abs=1e-5)  # one joint of 4
    assert terms["field"].item() == pytest.approx(0.2**2 + 0.1**2, rel=1e-5)
    expected = terms["rotation"] + terms["other"] + 2 * terms["penetration"] + terms["field"]
    torch.testing.assert_close(terms["total"], expected)
    terms["total"].backward()
    s = TARGET_LAYOUT["next_state"].start + STATE_LAYOUT["joint_positions"].start + 20 * 3
    assert y_pred.grad[0, s] > 0  # descent moves the wrist toward -x, out of the slab
    visible = controller_loss(y_pred, y_true, fr, slab, index, torch.tensor([False, True, True, True]), norm,
                              LossConfig(), field)
    assert visible["penetration"].item() == 0  # the penetrating sample had its occupancy masked
    none = controller_loss(y_pred, y_true, None, None, None, None, norm, LossConfig(), None)
    assert none["penetration"].item() == 0 and none["field"].item() == 0


def test_ablation_switches_keep_terms_reported_but_untrained():
    y_pred, y_true, fr, slab, index, field = _loss_inputs()
    config = LossConfig(use_penetration=False, use_field=False)
    terms = controller_loss(y_pred, y_true, fr, slab, index, None, Normalizer(), config, field)
    assert terms["penetration"].item() > 0 and terms["field"].item() > 0
    assert not terms["penetration"].requires_grad and not terms["field"].requires_grad
    torch.testing.assert_close(terms["total"], terms["rotation"] + terms["other"])


def test_predicted_joints_layout():
    y = torch.zeros(1, TARGET_LAYOUT.width)
    s = TARGET_LAYOUT["next_state"].start
    y[0, s:s + 3] = torch.tensor([1.0, 2.0, 3.0])
    y[0, s + STATE_LAYOUT["joint_positions"].start + 3 * 20: s + STATE_LAYOUT["joint_positions"].start + 63] = 7.0
    joints = predicted_joints(y)
    assert joints.shape == (1, 22, 3)
    assert torch.equal(joints[0, 0], torch.tensor([1.0, 2.0, 3.0])) and (joints[0, 21] == 7).all()


# --- ground-truth windows of a real store -----------------------------------------------------


@pytest.fixture(scope="module")
def gt_batch(tmp_path_factory):
    """Every window of two 2 s walks (and their mirrored copies) as one batch (step 0 of each)."""
    from hoi_controller.data import WindowDataset
    from tests.factories import walk_store

    out = walk_store(tmp_path_factory, 2, 60, walk=lambda i: 0.8 + 0.2 * i, mirror=True)
    batch = next(iter(WindowDataset(str(out), batch_size=4096, buffer_size=4096, rollout=0, split="all")))
    assert 100 < batch["x"].shape[0] < 4096 and batch["mirrored"].any()
    return {"x": batch["x"][:, 0], "y": batch["y"][:, 0], "frame": batch["frame"][:, 0],
            "frame_index": batch["frame_index"][:, 0], "volumes": batch["volumes"],
            "volume_index": batch["volume_index"]}


def test_ground_truth_motion_does_not_penetrate_but_a_shifted_one_does(gt_batch):
    b = gt_batch
    joints = predicted_joints(b["y"])  # [N, 22, 3] next pose, frame of t
    start = time.perf_counter()
    gt = penetration_per_sample(joints, b["frame"], b["volumes"], b["volume_index"])
    elapsed = time.perf_counter() - start
    sideways = joints.clone()
    sideways[..., 0] += 0.3  # 0.3 m to the right: into the corridor's wall
    shifted = penetration_per_sample(sideways, b["frame"], b["volumes"], b["volume_index"])
    print(f"\nGT penetration {1000 * gt.mean():.3f} mm/sample over {len(gt)} steps ({1000 * elapsed:.1f} ms); "
          f"shifted 0.3 m sideways: {shifted.mean():.3f} m/sample")
    assert gt.mean() < 1e-3  # < 1 mm per sample
    assert shifted.mean() > 0.5 and (shifted > 0).float().mean() > 0.95


def test_field_removes_a_bounded_part_of_ground_truth_root_motion(gt_batch):
    """On ground truth the field brakes some, motion across the corridor more; less at 8 cm.

    MOB scenes are the complement of the swept body: at 4 cm the corridor of a walk is free
    only about 0.15-0.3 m either side of the feet, inside the field's reach (0.15-0.725 m),
    so the authors' constants brake even ground-truth walking: about 20 % in the first half
    of these clips, and up to all of it over the last half metre, where the motion ends
    against solid (the body never went further). Across the corridor the same steps lose
    more than twice as much. At the authors' 8 cm (default ``field_unit``; a cell free if
    any of its 4 cm voxels is) the corridor is wider and the field removes less.
    """
    b = gt_batch
    removed = {}
    for field_unit in (0.0, 0.08):
        _, out = regulate(b["y"], b["x"], b["frame"], b["volumes"], b["volume_index"], field_unit=field_unit)
        speed = torch.linalg.vector_norm(out.displacement, dim=-1)
        size = torch.linalg.vector_norm(out.correction, dim=-1)
        first = b["frame_index"] < 30  # the first second of the 2 s clips
        overall, in_first = float(size.sum() / speed.sum()), float(size[first].sum() / speed[first].sum())
        y = b["y"].clone()
        s = TARGET_LAYOUT["next_state"].start
        y[:, s] = speed  # the same step length, to the right (across the walk)
        y[:, s + 1] = 0.0
        _, across = regulate(y, b["x"], b["frame"], b["volumes"], b["volume_index"], field_unit=field_unit)
        size = torch.linalg.vector_norm(across.correction, dim=-1)
        removed_across = float(size[first].sum() / speed[first].sum())
        print(f"\nfield_unit {field_unit}: field on GT removes {100 * overall:.1f} % of the root motion "
              f"({100 * in_first:.1f} % in the first half of the clips); turned across the corridor "
              f"{100 * removed_across:.1f} %")
        assert overall < 0.5 and in_first < 0.3
        assert removed_across > 2 * in_first
        removed[field_unit] = overall, in_first
    # 4 cm: about 41 % (20 % in the first half); 8 cm: about 32 % (12 %). These 2 s clips are
    # short, so the last half metre (braked at any unit: the motion ends against solid) weighs
    # much; the 24-clip demo corpus goes from 37 % to 17 %.
    (fine, fine_first), (coarse, coarse_first) = removed[0.0], removed[0.08]
    assert coarse < 0.35 and coarse < 0.85 * fine and coarse_first < 0.15 and coarse_first < 0.75 * fine_first
