"""Motion occupancy against a brute-force reference, a real binvox file, and rigid motions."""

import numpy as np
import pytest
import trimesh

from mob_builder.corpora import get_corpus
from mob_builder.grid import VolumeTooLarge, VoxelGrid
from mob_builder.process import process_sequence
from mob_builder.record import VoxelSpec
from mob_builder.rotations import rotation_about_z
from mob_builder.voxelize import MotionVoxelizer, subdivide_to_unit, voxelize_frames
from tests.factories import amass_npz, box_mesh, winding_number


def brute_force(frames, faces, grid):
    """Paper rule by definition: a voxel is occupied if it holds a vertex of any frame, or its
    centre has positive winding number in any frame (O(voxels x faces) per frame)."""
    occupied = np.zeros(grid.shape, bool)
    centres = grid.centres().reshape(-1, 3)
    for verts in frames:
        index = np.floor((verts - grid.origin) / grid.unit).astype(int)
        occupied[tuple(index.T)] = True
        occupied |= (winding_number(verts, faces, centres) > 0.5).reshape(grid.shape)
    return occupied


def test_matches_brute_force_on_overlapping_closed_parts():
    # two overlapping boxes (like the mannequin's parts) plus a sphere, moving over 3 frames
    a = box_mesh((0.0, 0.0, 0.0), (0.5, 0.3, 0.4))
    b = box_mesh((0.3, 0.1, 0.1), (0.7, 0.5, 0.6))
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    s.apply_translation((0.2, 0.5, 0.3))
    mesh = trimesh.util.concatenate([a, b, s])
    # offset off the 0.05 m lattice: a vertex exactly on a voxel face may fall either side
    # depending on float rounding, in both implementations
    frames = np.stack([mesh.vertices + [0.1 * k + 0.0123, 0.05 * k + 0.0123, 0.0123] for k in range(3)])
    frames = frames.astype(np.float32)
    grid = VoxelGrid.around(frames.reshape(-1, 3).min(0), frames.reshape(-1, 3).max(0), 0.05, 0.1)
    ours = voxelize_frames([frames], mesh.faces, grid)
    reference = brute_force(frames, mesh.faces, grid)
    assert ours.sum() > 100
    np.testing.assert_array_equal(ours, reference)


def test_grid_aligned_box_edges_are_counted_once():
    # column centres lying exactly on the diagonals of a box's faces (top-left rule)
    box = box_mesh((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    grid = VoxelGrid((-0.05, -0.05, -0.05), 0.1, (12, 12, 12))  # centres at 0.0, 0.1, ..., on edges
    vox = MotionVoxelizer(grid, box.faces)
    vox.add(box.vertices[None])
    assert vox.unbalanced_columns == 0
    centres = grid.centres()
    strictly_inside = np.all((centres > 0.01) & (centres < 0.99), axis=-1)
    assert vox.result()[strictly_inside].all()


def test_parity_would_hollow_overlaps_but_signed_crossings_do_not():
    a = box_mesh((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    b = box_mesh((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))  # the same box twice: parity gives nothing
    mesh = trimesh.util.concatenate([a, b])
    grid = VoxelGrid((-0.2, -0.2, -0.2), 0.1, (14, 14, 14))
    inside = voxelize_frames([mesh.vertices[None]], mesh.faces, grid)
    centres = grid.centres()
    expected = np.all((centres > 0) & (centres < 1.0), axis=-1)
    assert (inside & ~expected).sum() <= 8 * 8  # only voxels holding box corners lie outside
    assert inside[expected].all()


def test_batches_of_frames_give_the_same_union():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    frames = np.stack([mesh.vertices + [0.13 * k, 0, 0.02 * k] for k in range(9)]).astype(np.float32)
    grid = VoxelGrid.around(frames.reshape(-1, 3).min(0), frames.reshape(-1, 3).max(0), 0.04, 0.08)
    once = voxelize_frames([frames], mesh.faces, grid)
    pieces = voxelize_frames([frames[:2], frames[2:7], frames[7:]], mesh.faces, grid)
    np.testing.assert_array_equal(once, pieces)


def test_open_mesh_is_not_filled_wrongly():
    box = box_mesh((0, 0, 0), (1, 1, 1))
    keep = np.ones(len(box.faces), bool)
    keep[np.argmax(box.triangles_center[:, 2])] = False  # remove one top triangle: a hole
    faces = box.faces[keep]
    grid = VoxelGrid((-0.25, -0.25, -0.25), 0.1, (15, 15, 15))
    vox = MotionVoxelizer(grid, faces)
    vox.add(box.vertices[None])
    human = vox.result()
    assert vox.unbalanced_columns > 0
    centres = grid.centres()
    outside = np.any((centres < -0.05) | (centres > 1.05), axis=-1)
    assert not (human & outside).any()  # a hole never floods the space outside


def test_grid_snaps_to_lattice_and_refuses_absurd_sizes():
    grid = VoxelGrid.around(np.array([0.013, -0.5, 0.0]), np.array([1.0, 0.5, 1.8]), 0.04, 0.08)
    np.testing.assert_allclose(np.array(grid.origin) / 0.04, np.round(np.array(grid.origin) / 0.04), atol=1e-9)
    assert (grid.upper >= np.array([1.08, 0.58, 1.88]) - 1e-9).all()
    with pytest.raises(VolumeTooLarge, match="wrong units"):
        VoxelGrid.around(np.zeros(3), np.array([1000.0, 1000.0, 1.8]), 0.04, 0.08)


def test_rigid_yaw_and_translation_keep_the_occupied_volume(tmp_path, mannequin):
    path = amass_npz(tmp_path / "walk_poses.npz", num_frames=60, fps=60.0, walk=1.2)
    seq = get_corpus("amass").read(path, tmp_path)[0]
    base = process_sequence(seq, mannequin, VoxelSpec())
    rng = np.random.default_rng(7)
    for _ in range(3):
        yaw = rng.uniform(-np.pi, np.pi)
        moved = seq.rotate_world(rotation_about_z(yaw), rng.uniform(-5, 5, size=3))
        other = process_sequence(moved, mannequin, VoxelSpec())
        ratio = (~other.scene).sum() / (~base.scene).sum()
        assert abs(ratio - 1.0) < 0.02, (yaw, ratio)


def test_subdivision_marks_every_voxel_a_big_triangle_crosses():
    vertices = np.array([[0.0, 0.0, 0.5], [2.0, 0.0, 0.5], [0.0, 2.0, 0.5]])
    faces = np.array([[0, 1, 2]])
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (21, 21, 10))
    coarse = voxelize_frames([vertices[None]], faces, grid, fill=False)
    v2, f2 = subdivide_to_unit(vertices, faces, grid.unit)
    fine = voxelize_frames([v2[None]], f2, grid, fill=False)
    assert coarse.sum() == 3
    assert fine[:, :, 5].sum() >= 0.5 * 20 * 20 * 0.9  # the triangle covers half the layer


def test_mannequin_frame_inside_matches_winding_number(mannequin):
    """On the real body mesh (29 overlapping parts), rule (2) equals libigl's winding number."""
    import igl

    from mob_builder.motion import MotionSequence, from_flat_poses
    from tests.factories import standing_poses

    rng = np.random.default_rng(5)
    poses = standing_poses(3)
    poses[:, 3:66] += rng.normal(scale=0.3, size=(3, 63))
    seq = MotionSequence(poses=from_flat_poses(poses, "smplh", "t"), trans=np.full((3, 3), 0.9), betas=np.zeros(0),
                         gender="neutral", fps=30, family="smplh", source="t")
    frames = mannequin.pose(seq, 0, 3).vertices
    faces = mannequin.faces(seq)
    for verts in frames:
        grid = VoxelGrid.around(verts.min(0), verts.max(0), 0.03, 0.03)
        vox = MotionVoxelizer(grid, faces)
        vox.add(verts[None])
        winding = igl.fast_winding_number(verts.astype(np.float64), faces, grid.centres().reshape(-1, 3))
        reference = (winding > 0.5).reshape(grid.shape)
        assert reference.sum() > 500
        assert vox.unbalanced_columns == 0
        np.testing.assert_array_equal(vox.inside(), reference)
