"""Canonical frame, features, canonical occupancy and windows (issue: training windows)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mob_builder.canonical.features import (
    HISTORY_LAYOUT,
    STATE_LAYOUT,
    TARGET_LAYOUT,
    feature_table,
    frame_of,
    heading_of,
    mirror_history,
    mirror_state,
    mirror_target,
    run_features,
    run_features_np,
)
from mob_builder.canonical.occupancy import (
    CELL_SIZE,
    CELLS,
    canonical_occupancy,
    cell_centres,
    pack_occupancy,
    unpack_occupancy,
)
from mob_builder.canonical.volumes import SceneVolumes
from mob_builder.canonical.windows import sequence_windows
from mob_builder.corpora import get_corpus
from mob_builder.mirror import mirror_record
from mob_builder.process import process_sequence
from mob_builder.record import VoxelSpec
from mob_builder.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    rotation_about_z,
)
from tests.factories import amass_npz


@pytest.fixture(scope="module")
def walk_record(walk_path, mannequin):
    seq = get_corpus("amass").read(walk_path, walk_path.parent)[0]
    record = process_sequence(seq, mannequin, VoxelSpec())
    record.info["sequence_id"] = "amass/walk#0"
    return record, mannequin.rest_pelvis(seq)


@pytest.fixture(scope="module")
def synthetic_record(tmp_path_factory, mannequin):
    root = tmp_path_factory.mktemp("f")
    path = amass_npz(root / "w_poses.npz", num_frames=150, fps=60.0, seed=3, walk=1.6)
    seq = get_corpus("amass").read(path, root)[0]
    record = process_sequence(seq, mannequin, VoxelSpec())
    record.info["sequence_id"] = "amass/w#0"
    return record, mannequin.rest_pelvis(seq)


def windows_of(record):
    volume = SceneVolumes.from_dense([record.scene], [record.grid.origin], [record.grid.unit])
    return sequence_windows(record.joints, record.motion.poses, np.asarray(record.info["foot_rest_height"]), volume)


def test_layouts_widths_and_table():
    assert (STATE_LAYOUT.width, HISTORY_LAYOUT.width, TARGET_LAYOUT.width) == (269, 37, 284)
    table = feature_table()
    assert "| x [269] | 0:3 | root_position | m | canonical |" in table
    assert "foot_contacts" in table and "future_positions" in table


def test_heading_follows_the_paper_definition():
    # facing +y: right hip at +x... no: a body facing world +y has its right side toward +x
    joints = np.zeros((22, 3))
    joints[2, 0], joints[1, 0] = 0.1, -0.1  # right hip at +x, left hip at -x
    joints[17, 0], joints[16, 0] = 0.2, -0.2
    assert float(heading_of(torch.as_tensor(joints))) == pytest.approx(np.pi / 2)
    origin, _ = frame_of(torch.as_tensor(joints + [1.0, 2.0, 0.9]))
    np.testing.assert_allclose(origin.numpy(), [1.0, 2.0, 0.0])


def test_features_are_invariant_to_yaw_and_translation(synthetic_record):
    record, _ = synthetic_record
    joints, poses = record.joints[0::3], record.motion.poses[0::3]
    rest = np.asarray(record.info["foot_rest_height"])
    base = run_features_np(joints, poses, rest)
    rng = np.random.default_rng(0)
    for _ in range(3):
        rot = rotation_about_z(rng.uniform(-np.pi, np.pi))
        shift = np.array([*rng.uniform(-10, 10, 2), 0.0])
        moved_poses = poses.copy()
        moved_poses[:, 0] = matrix_to_axis_angle(rot @ axis_angle_to_matrix(poses[:, 0].astype(np.float64)))
        moved = run_features_np(joints @ rot.T + shift, moved_poses, rest)
        for key in ("x", "h", "y"):
            np.testing.assert_allclose(moved[key], base[key], atol=1e-5, err_msg=key)


def test_torch_batch_agrees_with_numpy_per_run(synthetic_record):
    record, _ = synthetic_record
    rest = np.asarray(record.info["foot_rest_height"])
    runs = [(record.joints[p::3][:40], record.motion.poses[p::3][:40]) for p in range(3)]
    batched = run_features(torch.as_tensor(np.stack([j for j, _ in runs]), dtype=torch.float64),
                           torch.as_tensor(np.stack([p for _, p in runs]), dtype=torch.float64), rest)
    for b, (j, p) in enumerate(runs):
        single = run_features_np(j, p, rest)
        for key in ("x", "h", "y", "goal_world", "frame"):
            np.testing.assert_allclose(batched[key][b].numpy(), single[key], atol=1e-5)


def test_targets_are_the_next_state_seen_from_this_step(synthetic_record):
    record, _ = synthetic_record
    f = run_features_np(record.joints[0::3], record.motion.poses[0::3], np.asarray(record.info["foot_rest_height"]))
    nxt = f["y"][:-1, TARGET_LAYOUT["next_state"]]
    # the next step's own state has its root at the canonical origin; seen from this step it has moved forward
    assert np.abs(f["x"][1:, :2]).max() < 1e-6
    assert np.median(nxt[:, 1]) > 0.05  # walking forward (+y) about 0.1 m per 0.1 s step
    # joint rotations are frame independent: identical in x[n+1] and in y[n]
    rot = STATE_LAYOUT["joint_rotations"]
    np.testing.assert_allclose(nxt[:, rot], f["x"][1:, rot], atol=1e-6)


def test_mirrored_windows_equal_the_mirror_of_windows(synthetic_record):
    record, pelvis = synthetic_record
    original, mirrored = windows_of(record), windows_of(mirror_record(record, pelvis))
    for key, mirror in (("x", mirror_state), ("h", mirror_history), ("y", mirror_target)):
        np.testing.assert_allclose(mirror(torch.as_tensor(original[key])).numpy(), mirrored[key], atol=1e-4)
    occ = unpack_occupancy(torch.as_tensor(original["occupancy"])).view(-1, CELLS, CELLS, CELLS)
    occ_m = unpack_occupancy(torch.as_tensor(mirrored["occupancy"])).view(-1, CELLS, CELLS, CELLS)
    assert torch.equal(occ.flip(1), occ_m)  # cell i along canonical x -> 24 - i
    np.testing.assert_allclose(mirror_state(mirror_state(torch.as_tensor(original["x"]))).numpy(), original["x"])


def test_contacts_are_on_for_the_stance_foot_on_the_real_walk(walk_record):
    record, _ = walk_record
    rest = np.asarray(record.info["foot_rest_height"])
    # The paper's rule is on heights alone. In this fit the stance foot often floats 3-5 cm above
    # the sequence's floor (the floor is its lowest vertex over all frames), so the binary 5 cm rule
    # catches about 2/3 of stance steps and the soft band (authors' code) about 6/7.
    for soft, needed in ((False, 0.6), (True, 0.8)):
        stance_on, swing_on, stance_value, swing_value = [], [], [], []
        for phase in range(3):
            x = run_features_np(record.joints[phase::3], record.motion.poses[phase::3], rest, soft)["x"]
            velocity = x[:, STATE_LAYOUT["joint_velocities"]].reshape(-1, 22, 3)
            height = x[:, STATE_LAYOUT["joint_positions"]].reshape(-1, 21, 3)[:, [9, 10], 2]  # left/right foot
            contact = x[:, STATE_LAYOUT["foot_contacts"]]
            for side in (0, 1):
                speed = np.linalg.norm(velocity[:, 10 + side], axis=1)
                value = np.maximum(contact[:, side], contact[:, 2 + side])
                stance = (speed < 0.3) & (height[:, side] < height[:, 1 - side])
                stance_on += list(value[stance] > 0)
                swing_on += list(value[speed > 1.0] > 0)
                stance_value += list(value[stance])
                swing_value += list(value[speed > 1.0])
        assert len(stance_on) > 40 and np.mean(stance_on) >= needed, (soft, np.mean(stance_on))
        assert np.mean(swing_value) < 0.5 * np.mean(stance_value), soft
        if not soft:
            assert np.mean(swing_on) <= 0.1, np.mean(swing_on)


# ---- canonical occupancy against an exact reference ---------------------------------------

def exact_occupancy(volume, origin, unit, root, heading):
    """Brute-force reference: a cell is occupied iff its rotated cube intersects (closed) a solid
    voxel cube (separating-axis test), or it reaches outside the volume."""
    centres = cell_centres(dtype=torch.float64).numpy()
    c, s = np.cos(heading - np.pi / 2), np.sin(heading - np.pi / 2)
    rot = np.array([[c, -s], [s, c]])
    world = np.concatenate([centres[:, :2] @ rot.T, centres[:, 2:]], axis=1) + root  # [C, 3]
    half_cell, half_voxel = CELL_SIZE / 2, unit / 2
    reach = half_cell * np.sqrt(2) + half_voxel
    lo = np.floor((world - reach - origin) / unit).astype(int)
    span = int(np.ceil(2 * reach / unit)) + 1
    offsets = np.stack(np.meshgrid(*[np.arange(span)] * 3, indexing="ij"), -1).reshape(-1, 3)
    index = lo[:, None, :] + offsets[None]  # [C, K, 3]
    inside = ((index >= 0) & (index < volume.shape)).all(-1)
    solid = np.zeros(index.shape[:2], bool)
    clipped = np.clip(index, 0, np.array(volume.shape) - 1)
    solid[inside] = volume[tuple(clipped[inside].T)]
    voxel_centre = origin + (index + 0.5) * unit
    d = voxel_centre - world[:, None, :]
    axes = [np.array([1.0, 0]), np.array([0, 1.0]), rot[:, 0], rot[:, 1]]
    r_cell = [half_cell * (abs(a @ rot[:, 0]) + abs(a @ rot[:, 1])) for a in axes]
    r_vox = [half_voxel * (abs(a[0]) + abs(a[1])) for a in axes]
    overlap = np.abs(d[..., 2]) <= half_cell + half_voxel
    for a, rc, rv in zip(axes, r_cell, r_vox):
        overlap &= np.abs(d[..., :2] @ a) <= rc + rv
    occupied = (overlap & solid).any(axis=1)
    # cells reaching outside the volume count as occupied
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half_cell
    pts = world[:, None, :] + np.concatenate([corners[:, :2] @ rot.T, corners[:, 2:]], 1)[None]
    cidx = np.floor((pts - origin) / unit).astype(int)
    outside = ~((cidx >= 0) & (cidx < volume.shape)).all(-1).all(-1)
    return occupied | outside


@pytest.mark.parametrize("quarter_turns", [True, False])
def test_canonical_occupancy_matches_exact_cell_voxel_intersection(quarter_turns):
    rng = np.random.default_rng(1 if quarter_turns else 2)
    unit = 0.04
    volume = rng.random((110, 110, 64)) < 0.02
    origin = np.array([-2.2, -2.2, -0.3])
    packed = SceneVolumes.from_dense([volume], [origin], [unit])
    for _ in range(3):
        heading = rng.integers(0, 4) * np.pi / 2 if quarter_turns else rng.uniform(-np.pi, np.pi)
        root = np.array([*rng.uniform(-0.2, 0.2, 2), rng.uniform(0.8, 1.1)])
        ours = canonical_occupancy(packed, torch.zeros(1, dtype=torch.int64), torch.tensor(root[None]),
                                   torch.tensor([heading]))[0].numpy()
        exact = exact_occupancy(volume, origin, unit, root, heading)
        assert not (ours & ~exact).any()  # never marks a cell that touches no solid voxel
        if quarter_turns:
            np.testing.assert_array_equal(ours, exact)
        else:  # isolated single voxels touching rotated cells only in corner slivers are missed
            assert (ours == exact).mean() > 0.9


def test_canonical_occupancy_on_a_real_scene_volume(walk_record):
    """On a MOB volume (large solid regions) at the body's real headings, >= 99 % of cells agree
    with the exact intersection and none is marked without touching solid."""
    record, _ = walk_record
    packed = SceneVolumes.from_dense([record.scene], [record.grid.origin], [record.grid.unit])
    for frame in (10, 50, 90):
        heading = float(heading_of(torch.as_tensor(record.joints[frame])))
        root = record.joints[frame, 0].astype(np.float64)
        ours = canonical_occupancy(packed, torch.zeros(1, dtype=torch.int64), torch.tensor(root[None]),
                                   torch.tensor([heading]))[0].numpy()
        exact = exact_occupancy(record.scene, np.asarray(record.grid.origin), record.grid.unit, root, heading)
        assert not (ours & ~exact).any()
        assert (ours == exact).mean() > 0.99


def test_canonical_occupancy_counts_outside_as_occupied_and_is_device_dtype_stable():
    free = np.zeros((30, 30, 30), bool)  # a 1.2 m cube of free space: the 2 m grid pokes out
    packed = SceneVolumes.from_dense([free], [[-0.6, -0.6, 0.0]], [0.04])
    occ = canonical_occupancy(packed, torch.zeros(1, dtype=torch.int64), torch.tensor([[0.0, 0.0, 0.6]]),
                              torch.tensor([0.3]))[0].view(CELLS, CELLS, CELLS)
    assert occ[0].all() and occ[-1].all()  # the sides of the grid are outside: occupied
    assert not occ[12, 6, 12]  # the root's own cell is free
    args = (torch.zeros(2, dtype=torch.int64), torch.tensor([[0.0, 0.0, 0.6], [0.1, 0.0, 0.5]]), torch.tensor([0.3, -1.0]))
    packed_bits = pack_occupancy(canonical_occupancy(packed, *args))
    assert packed_bits.shape == (2, 1954)
    assert torch.equal(unpack_occupancy(torch.as_tensor(packed_bits)), canonical_occupancy(packed, *args))
    with pytest.raises(ValueError, match="share a unit"):
        two = SceneVolumes.from_dense([free, free], [[0, 0, 0], [0, 0, 0]], [0.04, 0.05])
        canonical_occupancy(two, torch.tensor([0, 1]), torch.zeros(2, 3), torch.zeros(2))


def test_sequence_windows_cover_every_step_of_every_phase(synthetic_record):
    record, _ = synthetic_record
    w = windows_of(record)
    frames = record.motion.num_frames
    expected = sum(max(0, len(range(p, frames, 3)) - 4) for p in range(3))
    assert w["x"].shape == (expected, 269) and w["occupancy"].shape == (expected, 1954)
    assert [r[0] for r in w["runs"]] == [0, 1, 2]
    assert sorted(w["frame_index"]) == sorted(set(w["frame_index"]))  # each 30 FPS frame at most once
    # the body stands in free space: its own canonical cell (root) is free in the ground truth
    occ = unpack_occupancy(torch.as_tensor(w["occupancy"])).view(-1, CELLS, CELLS, CELLS)
    assert (~occ[:, 12, 6, 12]).float().mean() > 0.95


def test_advancing_with_ground_truth_targets_reproduces_the_next_window(synthetic_record):
    from mob_builder.canonical.features import advance, goal_targets

    record, _ = synthetic_record
    w = windows_of(record)
    run = slice(w["runs"][0][1], w["runs"][0][1] + w["runs"][0][2])
    x, h, y, frame = (torch.as_tensor(w[k][run], dtype=torch.float64) for k in ("x", "h", "y", "frame"))
    out = advance(x[:-1], y[:-1], frame[:-1])
    np.testing.assert_allclose(out["x"].numpy(), x[1:].numpy(), atol=1e-4)
    np.testing.assert_allclose(out["h"].numpy(), h[1:].numpy(), atol=1e-4)
    np.testing.assert_allclose(out["frame"].numpy(), frame[1:].numpy(), atol=1e-5)
    np.testing.assert_allclose(out["root"].numpy(), record.joints[w["frame_index"][run][1:], 0], atol=1e-5)
    # the goal joints of a later step, seen from the advanced frame, match the stored future positions
    future = goal_targets(torch.as_tensor(w["goal_world"][run][2:], dtype=torch.float64), out["frame"][:-1])
    np.testing.assert_allclose(future.numpy(), y[:-2, TARGET_LAYOUT["future_positions"]].numpy(), atol=1e-4)


# ---- the rollout step's rules (issue 13): heading integration, contacts fed back, occupancy rules --

@pytest.fixture(scope="module")
def synthetic_windows(synthetic_record):
    return windows_of(synthetic_record[0])


def test_ground_truth_rollouts_integrate_the_heading_and_recompute_the_windows_contacts(synthetic_record,
                                                                                        synthetic_windows):
    """Chained over each whole run as a rollout chains it (the frame carried from step to step),
    advancing with ground-truth targets integrates the heading from the angular velocity to the
    ground-truth heading within 1e-5 rad, and recomputes the windows' foot contacts exactly from
    the targets' foot heights (the targets' own contact values are overwritten with 0.5 first)."""
    from mob_builder.canonical.features import advance, frame_heading

    record, _ = synthetic_record
    w = synthetic_windows
    rest = torch.as_tensor(record.info["foot_rest_height"], dtype=torch.float64)
    contacts = STATE_LAYOUT["foot_contacts"]
    for _, start, length in w["runs"]:
        x, y, frame = (torch.as_tensor(w[k][start:start + length], dtype=torch.float64) for k in ("x", "y", "frame"))
        y[:, TARGET_LAYOUT["next_state"].start + contacts.start: TARGET_LAYOUT["next_state"].start + contacts.stop] = 0.5
        current = frame[0]
        for n in range(length - 1):
            out = advance(x[n], y[n], current, foot_rest=rest)
            error = torch.remainder(frame_heading(out["frame"]) - frame_heading(frame[n + 1]) + np.pi, 2 * np.pi) - np.pi
            assert abs(float(error)) < 1e-5, (n, float(error))
            assert torch.equal(out["x"][contacts], x[n + 1, contacts]), n
            current = out["frame"]
        assert length > 10 and 0 < x[:, contacts].mean() < 1  # long runs, both contact values met


def test_the_heading_follows_the_predicted_angular_velocity_not_the_joints(synthetic_windows):
    from mob_builder.canonical.features import advance, frame_heading

    w = synthetic_windows
    x, y, frame = (torch.as_tensor(w[k][:8], dtype=torch.float64) for k in ("x", "y", "frame"))
    turned = y.clone()
    turned[:, TARGET_LAYOUT["next_state"].start + STATE_LAYOUT["root_angular_velocity"].start] += 0.5  # rad/s
    integrated = frame_heading(advance(x, turned, frame)["frame"]) - frame_heading(advance(x, y, frame)["frame"])
    np.testing.assert_allclose(integrated.numpy(), 0.05, atol=1e-9)  # 0.5 rad/s for 0.1 s
    by_joints = frame_heading(advance(x, turned, frame, heading="joints")["frame"])
    np.testing.assert_allclose(by_joints.numpy(), frame_heading(advance(x, y, frame)["frame"]).numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="heading must be one of"):
        advance(x, y, frame, heading="nearest")


def coarse_reference(volume: np.ndarray, origin, root, heading: float) -> np.ndarray:
    """The authors' lookup written out: the 4 cm volume coarsened 2x (a coarse voxel solid only where
    its 8 fine voxels all are), one lookup per cell centre of a 25^3 grid of 8 cm shifted 6 cells
    forward, outside = solid."""
    x, y, z = (n // 2 for n in volume.shape)
    coarse = volume.reshape(x, 2, y, 2, z, 2).all(axis=(1, 3, 5))
    ticks = (np.arange(25) - 12) * 0.08
    cx, cy, cz = np.meshgrid(ticks, ticks + 6 * 0.08, ticks, indexing="ij")
    c, s = np.cos(heading - np.pi / 2), np.sin(heading - np.pi / 2)
    world = np.stack([c * cx - s * cy, s * cx + c * cy, cz], -1).reshape(-1, 3) + root
    index = np.floor((world - origin) / 0.08).astype(int)
    inside = ((index >= 0) & (index < coarse.shape)).all(-1)
    out = np.ones(len(index), bool)
    out[inside] = coarse[tuple(index[inside].T)]
    return out


def test_centre_rule_is_the_authors_cell_centre_lookup_in_an_8cm_scene():
    rng = np.random.default_rng(5)
    volume = np.zeros((60, 64, 50), bool)  # 4 cm: 2.4 x 2.56 x 2 m
    for _ in range(40):  # solid boxes of random sizes
        lo = rng.integers(0, [55, 59, 45])
        volume[tuple(slice(a, a + rng.integers(1, 9)) for a in lo)] = True
    origin = np.array([-1.2, -1.3, -0.04])
    packed = SceneVolumes.from_dense([volume], [origin], [0.04])
    roots = np.array([[0.1, -0.2, 0.9], [-0.3, 0.25, 0.85], [0.0, 0.0, 1.0]])
    headings = np.array([0.3, 2.2, -1.9])
    ours = canonical_occupancy(packed, torch.zeros(3, dtype=torch.int64), torch.tensor(roots), torch.tensor(headings),
                               rule="centre")
    for row in range(3):
        reference = coarse_reference(volume, origin, roots[row], headings[row])
        assert 0.05 < reference.mean() < 0.95
        assert torch.equal(ours[row], torch.as_tensor(reference)), (row, (ours[row].numpy() != reference).sum())
    intersect = canonical_occupancy(packed, torch.zeros(3, dtype=torch.int64), torch.tensor(roots),
                                    torch.tensor(headings))
    assert not torch.equal(intersect, ours)
    with pytest.raises(ValueError, match="occupancy rule must be one of"):
        canonical_occupancy(packed, torch.zeros(1, dtype=torch.int64), torch.zeros(1, 3), torch.zeros(1), rule="any")


def test_height_dropout_clears_the_cells_above_a_height_between_the_higher_foot_and_the_top_joint():
    from mob_builder.canonical.occupancy import height_dropout

    joints = torch.zeros(2, 22, 3)
    joints[:, :, 2] = torch.linspace(0.2, 1.5, 22)  # joint heights; the top joint at 1.5 m
    joints[:, 0, 2] = 0.9  # root
    joints[:, 10, 2], joints[:, 11, 2] = 0.1, 0.3  # left / right foot: the higher at 0.3 m
    occupancy = torch.ones(2, CELLS**3, dtype=torch.bool)
    out = height_dropout(occupancy, joints, torch.tensor([0.0, 0.5]))
    cell_z = 0.9 + (torch.arange(CELLS**3) % 25 - 12) * 0.08  # k is the fastest index
    for row, bound in enumerate((0.3, 0.3 + 0.5 * 1.2)):
        assert torch.equal(out[row], cell_z <= bound + 1e-6), row
